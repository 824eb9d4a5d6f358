"""The methods by name, without importing JAX: what the config needs to know of each, and
the module that builds its imputer.

A new method is one module with ``from_config(config) -> Imputer`` (``base.Imputer``) and
one ``register(Method(...))`` call, or one line in ``BUILT_IN`` for the library's own; the
config then admits ``method=<name>`` and the trainer runs it unchanged
(``tests/test_method_registry.py`` adds a toy method that way). ``bippo_jax.methods``
holds the imputers; this module imports none of them until ``build``.
"""

from __future__ import annotations

import importlib
from typing import NamedTuple


class Method(NamedTuple):
    name: str  # the value of ``method=``
    module: str  # the module whose ``from_config(config)`` builds the imputer
    summary: str
    # Its policy loss trains through its carried state (an LSTM): the update then unrolls
    # every sequence whole, and the two-phase update (model_epochs > 0) is refused. Must
    # equal the imputer's ``trains_through_state`` (tested for the built-in methods).
    trains_through_state: bool = False
    config_keys: tuple[str, ...] = ()  # the Config fields it reads besides the shared ones
    # It learns a model of its own (the imputer has parameters): must equal whether its
    # imputer's parameters are non-empty (tested for the built-in methods).
    learns_model: bool = False


LSTM_KEYS = ("lstm_size", "lstm_unroll")
BUILT_IN = (
    Method(
        "bi",
        "bippo_jax.methods.bi",
        "BI-PPO: the belief filter's mean and uncertainty",
        config_keys=(
            "model_hidden_size",
            "min_std",
            "noise_floor",
            "min_variance",
            "belief_features",
            "share_first_layer",
            "predict_covariance",
            "kalman_update",
        ),
        learns_model=True,
    ),
    Method("ppo", "bippo_jax.methods.observation", "the oracle: PPO on clean observations"),
    Method("zero", "bippo_jax.methods.observation", "PPO on corrupted observations, zeros where missing"),
    Method("fa", "bippo_jax.methods.fill_adjacent", "each missing entry filled with its last observed value"),
    Method(
        "bmi",
        "bippo_jax.methods.bayesian_imputation",
        "K draws of the missing part from a learned Gaussian",
        config_keys=("num_imputations",),
        learns_model=True,
    ),
    Method(
        "ei",
        "bippo_jax.methods.exception_imputation",
        "missing entries from a learned predictor f(ŝ, a)",
        config_keys=("model_hidden_size",),
        learns_model=True,
    ),
    Method("dr", "bippo_jax.methods.recurrent", "an LSTM over [x_t, w_t]", True, LSTM_KEYS, True),
    Method("adr", "bippo_jax.methods.recurrent", "an LSTM over [x_t, w_t, a_{t-1}]", True, LSTM_KEYS, True),
)
METHODS: dict[str, Method] = {m.name: m for m in BUILT_IN}


def names() -> tuple[str, ...]:
    return tuple(METHODS)


def get(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed: {', '.join(METHODS)}")
    return METHODS[name]


def register(method: Method) -> None:
    """Adds ``method`` (its name not taken); ``method=<name>`` is admitted from then on."""
    if method.name in METHODS:
        raise ValueError(f"method {method.name!r} is registered already ({METHODS[method.name].module})")
    METHODS[method.name] = method
    from bippo_jax import config  # the config imports this module, not the other way round

    config.admit_methods(names())


def build(config):
    """The imputer of ``config.method``: its module's ``from_config(config)``."""
    return importlib.import_module(get(config.method).module).from_config(config)
