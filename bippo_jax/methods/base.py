"""The imputer interface: how a method turns corrupted observations into the policy's input.

A method is an *imputer*: it keeps a per-environment state (a belief, the last observed
values, a recurrent hidden state, ...), updates it every step from (obs, mask, previous
action), and hands the actor-critic its input — a *state* part that feeds the shared
first layer and an *extra* part (e.g. the belief's uncertainty) that joins at the second
layer. It may add its own loss terms (e.g. the transition model's negative
log-likelihood), which the trainer weighs with λp. The trainer never looks inside.

Everything is unbatched: one environment, one step. The trainer vmaps over environments
and scans over time, in the rollout and again (with current parameters) in the update.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax

from bippo_jax.normalization import NormStats


class StepInput(NamedTuple):
    """What the agent receives at step t, in normalized units (one environment)."""

    obs: jax.Array  # x_t [D]: corrupted observation, zeros in missing slots
    mask: jax.Array  # w_t [D] bool: True = observed
    clean_obs: jax.Array  # s_t [D]: the clean state; only the oracle `ppo` may read it
    prev_action: jax.Array  # a_{t−1} [A]; zeros at an episode's first step
    is_first: jax.Array  # [] bool: x_t is the first observation of an episode
    # [2] uint32 PRNG key of this env and step, for methods that draw (BMI's imputations).
    # It is stored with the transition, so the update re-draws exactly what the rollout drew.
    key: jax.Array | None = None


class Imputation(NamedTuple):
    # [S] input of the shared first layer, or [K, S] for K imputations (BMI): the agent then
    # runs the actor-critic on each and acts on the average of the K action means and values.
    state: jax.Array
    extra: jax.Array  # [E] extra input of the policy and value heads (may be empty)
    imputed: jax.Array  # [D] the method's estimate of s_t (for the imputation MSE)
    loss: jax.Array  # [] this step's own loss term (0 for methods without one)
    # [] 1.0 where the step's state came out non-finite and the method kept a fallback
    # instead (BI-PPO: ``belief.finite_or``); None for methods that never fall back
    fallback: jax.Array | None = None


FirstLayer = Callable[[jax.Array], jax.Array]


class Imputer(Protocol):
    name: str
    observes_clean: bool  # True only for the oracle: the normalizer then sees clean s_t
    # True if a loss's gradient flows through the carried state (an LSTM: truncated BPTT);
    # False if the state is carried under a stop-gradient or holds no parameters, which lets
    # the update replay a stored sequence's steps in parallel (``Agent.replay``).
    trains_through_state: bool

    def init(self, key: jax.Array, obs_dim: int, action_dim: int) -> Any:
        """The method's own parameters (a pytree; may be empty)."""

    def initial_state(self, params: Any, obs_dim: int, action_dim: int) -> Any:
        """The per-environment state before any step (reset inside ``step`` on is_first)."""

    def step(
        self, params: Any, state: Any, inp: StepInput, noise_var: jax.Array, first_layer: FirstLayer
    ) -> tuple[Any, Imputation]:
        """One step. ``noise_var`` [D] is Σε's diagonal in normalized units;
        ``first_layer`` is the actor-critic's shared first layer (for methods that share it)."""

    # Optional: ``replay_step(params, state, new_state, inp, noise_var, first_layer) ->
    # Imputation``, the step's output when the state it leaves is already known from a
    # forward pass with the same parameter values (``Agent.replay``); BI-PPO's skips its
    # Kalman update there. Without it the replay calls ``step``.

    def renormalize(self, state: Any, old: NormStats, new: NormStats) -> Any:
        """Maps a carried state from the old normalizer's coordinates to the new one's."""
