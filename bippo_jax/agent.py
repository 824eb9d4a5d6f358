"""The agent: an imputer (the method) feeding the actor-critic, one step at a time."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bippo_jax.methods.base import Imputation, Imputer, StepInput
from bippo_jax.networks import ActorCritic


class AgentOutput(NamedTuple):
    loc: jax.Array  # [A] policy mean
    log_std: jax.Array  # [A] of the Gaussian over the pre-squash action u (see bippo_jax.policy)
    value: jax.Array  # []
    imputation: Imputation


@dataclasses.dataclass(frozen=True)
class Agent:
    imputer: Imputer
    actor_critic: ActorCritic
    obs_dim: int
    action_dim: int

    def init(self, key: jax.Array) -> dict[str, Any]:
        """Parameters {'actor_critic': ..., 'imputer': ...}; head sizes follow the imputer's output."""
        k_imputer, k_actor_critic = jax.random.split(key)
        imputer_params = self.imputer.init(k_imputer, self.obs_dim, self.action_dim)
        state = self.imputer.initial_state(imputer_params, self.obs_dim, self.action_dim)
        dummy = StepInput(
            obs=jnp.zeros((self.obs_dim,)),
            mask=jnp.ones((self.obs_dim,), bool),
            clean_obs=jnp.zeros((self.obs_dim,)),
            prev_action=jnp.zeros((self.action_dim,)),
            is_first=jnp.array(True),
            key=jax.random.PRNGKey(0),
        )
        zero_layer = lambda s: jnp.zeros((self.actor_critic.hidden,), s.dtype)  # noqa: E731
        shapes = jax.eval_shape(
            lambda p, s: self.imputer.step(p, s, dummy, jnp.ones((self.obs_dim,)), zero_layer)[1],
            imputer_params,
            state,
        )
        actor_critic_params = self.actor_critic.init(
            k_actor_critic, jnp.zeros(shapes.state.shape[-1:]), jnp.zeros(shapes.extra.shape)
        )
        return {"actor_critic": actor_critic_params, "imputer": imputer_params}

    def initial_state(self, params) -> Any:
        return self.imputer.initial_state(params["imputer"], self.obs_dim, self.action_dim)

    def step(self, params, state, inp: StepInput, noise_var: jax.Array) -> tuple[Any, AgentOutput]:
        """Imputer update, then π and V on its output (one environment, one step)."""

        def first_layer(s):
            return self.actor_critic.apply(params["actor_critic"], s, method=ActorCritic.first_layer)

        state, imputation = self.imputer.step(params["imputer"], state, inp, noise_var, first_layer)

        def actor_critic(s):
            return self.actor_critic.apply(params["actor_critic"], s, imputation.extra)

        if imputation.state.ndim == 1:
            loc, log_std, value = actor_critic(imputation.state)
        else:  # K imputations (BMI): act on the average of the K action means (and values)
            locs, log_stds, values = jax.vmap(actor_critic)(imputation.state)
            loc, log_std, value = locs.mean(0), log_stds.mean(0), values.mean(0)
        return state, AgentOutput(loc, log_std, value, imputation)

    def unroll(self, params, state, inputs: StepInput, noise_var: jax.Array) -> tuple[Any, AgentOutput]:
        """``step`` over a time-major sequence (inputs [T, ...]) with ``lax.scan``."""

        def body(carry, inp):
            return self.step(params, carry, inp, noise_var)

        return jax.lax.scan(body, state, inputs)
