"""The methods, each an imputer plugged into the same trainer (see ``base.Imputer``)."""

from __future__ import annotations

from bippo_jax.methods.base import Imputation, Imputer, StepInput
from bippo_jax.methods.bi import BeliefImputer
from bippo_jax.methods.observation import ORACLE, ZERO_FILL


def make_imputer(config) -> Imputer:
    """The imputer named by ``config.method``."""
    if config.method == "bi":
        return BeliefImputer(
            hidden=config.hidden_size,
            min_std=config.min_std,
            belief_features=config.belief_features,
            share_first_layer=config.share_first_layer,
        )
    if config.method == "ppo":
        return ORACLE
    if config.method == "zero":
        return ZERO_FILL
    raise ValueError(f"unknown method {config.method!r}")


__all__ = ["Imputation", "Imputer", "StepInput", "make_imputer", "BeliefImputer"]
