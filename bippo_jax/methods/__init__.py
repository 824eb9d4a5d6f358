"""The methods, each an imputer plugged into the same trainer (see ``base.Imputer``)."""

from __future__ import annotations

from bippo_jax.methods.base import Imputation, Imputer, StepInput
from bippo_jax.methods.bayesian_imputation import BayesianImputer
from bippo_jax.methods.bi import BeliefImputer
from bippo_jax.methods.exception_imputation import ExceptionImputer
from bippo_jax.methods.fill_adjacent import FillAdjacentImputer
from bippo_jax.methods.observation import ORACLE, ZERO_FILL
from bippo_jax.methods.recurrent import RecurrentImputer


def make_imputer(config) -> Imputer:
    """The imputer named by ``config.method``."""
    if config.method == "bi":
        return BeliefImputer(
            hidden=config.model_hidden,
            min_std=config.min_std,
            belief_features=config.belief_features,
            share_first_layer=config.share_first_layer,
            predict_covariance=config.predict_covariance,
            kalman_update=config.kalman_update,
        )
    if config.method == "ppo":
        return ORACLE
    if config.method == "zero":
        return ZERO_FILL
    if config.method == "fa":
        return FillAdjacentImputer()
    if config.method == "bmi":
        return BayesianImputer(num_imputations=config.num_imputations)
    if config.method == "ei":
        return ExceptionImputer(hidden=config.model_hidden)
    if config.method in ("dr", "adr"):
        return RecurrentImputer(name=config.method, lstm_size=config.lstm_size)
    raise ValueError(f"unknown method {config.method!r}")


__all__ = [
    "BayesianImputer",
    "BeliefImputer",
    "ExceptionImputer",
    "FillAdjacentImputer",
    "Imputation",
    "Imputer",
    "RecurrentImputer",
    "StepInput",
    "make_imputer",
]
