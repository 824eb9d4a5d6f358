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
    sequence_unroll: int = 1  # lax.scan's unroll where the update unrolls a carried state (dr, adr)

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
        state, imputation = self.imputer.step(params["imputer"], state, inp, noise_var, self.first_layer_fn(params))
        return state, self._heads(params, imputation)

    def first_layer_fn(self, params):
        """s ↦ the actor-critic's first layer at ``params``: what BI-PPO's transition network
        reads with ``share_first_layer`` (the paper's shared layer)."""

        def first_layer(s):
            return self.actor_critic.apply(params["actor_critic"], s, method=ActorCritic.first_layer)

        return first_layer

    def _heads(self, params, imputation: Imputation) -> AgentOutput:
        """π and V on the imputer's output."""

        def actor_critic(s):
            return self.actor_critic.apply(params["actor_critic"], s, imputation.extra)

        if imputation.state.ndim == 1:
            loc, log_std, value = actor_critic(imputation.state)
        else:  # K imputations (BMI): act on the average of the K action means (and values)
            locs, log_stds, values = jax.vmap(actor_critic)(imputation.state)
            loc, log_std, value = locs.mean(0), log_stds.mean(0), values.mean(0)
        return AgentOutput(loc, log_std, value, imputation)

    def act_on(self, params, policy_input: tuple[jax.Array, jax.Array]) -> AgentOutput:
        """π and V on a stored actor-critic input (state, extra), the imputer not run: the
        update's actor-critic phase with ``model_epochs`` > 0. Its imputation carries that
        input and no loss."""
        state, extra = policy_input
        return self._heads(params, Imputation(state=state, extra=extra, imputed=state, loss=jnp.zeros(())))

    def unroll(
        self, params, state, inputs: StepInput, noise_var: jax.Array, unroll: int | bool = 1
    ) -> tuple[Any, AgentOutput]:
        """``step`` over a time-major sequence (inputs [T, ...]): the imputer by ``lax.scan``
        (``unroll`` as in ``lax.scan``), then π and V at every step at once, as the heads read
        a step's imputation and nothing carried."""
        first_layer = self.first_layer_fn(params)

        def body(carry, inp):
            return self.imputer.step(params["imputer"], carry, inp, noise_var, first_layer)

        last, imputations = jax.lax.scan(body, state, inputs, unroll=unroll)
        return last, jax.vmap(lambda imputation: self._heads(params, imputation))(imputations)

    def replay(self, params, state, inputs: StepInput, noise_var: jax.Array) -> tuple[Any, AgentOutput]:
        """``unroll``'s values and gradients, with the time steps computed in parallel where
        the method allows it: the update's way of re-running a stored sequence.

        If the imputer carries its state under a stop-gradient (``trains_through_state`` is
        False: BI-PPO's belief, EI's prediction, FA's last values, or no state at all), the
        gradient of any loss on the outputs has no path along the sequence, so

          1. the states s_0 … s_{T−1} entering each step are computed forward only, by a
             ``lax.scan`` of the imputer under ``stop_gradient(params)`` (no residuals kept
             for a backward pass), and
          2. every step t = step(params, s_{t−1}, x_t) then runs at once, ``vmap``ped over T,

        which gives the same outputs, with the same gradient, as ``unroll`` (tested), but turns
        the sequential backward pass into one batched one. An imputer with a ``replay_step``
        (BI-PPO) is given, in step 2, the state each step leaves as well, from step 1: the
        same values, which it shows the policy under a stop-gradient anyway, so it only
        recomputes what has a gradient (BI: the prior and the model loss, not the Kalman
        update). The final state comes back as a value only (under the stop-gradient), as the
        update never differentiates it. An LSTM (``dr``, ``adr``) trains through its state
        (truncated BPTT), so it is unrolled: its cell alone in the sequential loop, the heads
        after it over every step at once (``unroll``).
        """
        if self.imputer.trains_through_state:
            return self.unroll(params, state, inputs, noise_var, unroll=self.sequence_unroll)
        with jax.named_scope("refilter_scan"):
            last, states_before = self.states_before(jax.lax.stop_gradient(params), state, inputs, noise_var)
        with jax.named_scope("replay_steps"):
            if not hasattr(self.imputer, "replay_step"):
                return last, self.parallel_steps(params, states_before, inputs, noise_var)
            states_after = jax.tree.map(lambda b, x: jnp.concatenate([b[1:], x[None]]), states_before, last)

            def replay_step(before, after, inp):
                imputation = self.imputer.replay_step(
                    params["imputer"], before, after, inp, noise_var, self.first_layer_fn(params)
                )
                return self._heads(params, imputation)

            return last, jax.vmap(replay_step)(states_before, states_after, inputs)

    def parallel_steps(self, params, states_before, inputs: StepInput, noise_var: jax.Array) -> AgentOutput:
        """``step`` at every time step at once, given the state entering each ([T, ...])."""
        return jax.vmap(self.step, in_axes=(None, 0, 0, None))(params, states_before, inputs, noise_var)[1]

    def states_before(self, params, state, inputs: StepInput, noise_var: jax.Array) -> tuple[Any, Any]:
        """(state after the last step, the states entering steps 0 … T−1 stacked [T, ...]):
        the imputer alone, scanned over a time-major sequence; nothing to scan for a
        stateless method."""
        if not jax.tree.leaves(state):  # () has nothing to stack: it serves every step as is
            return state, state
        first_layer = self.first_layer_fn(params)

        def body(carry, inp):
            new, _ = self.imputer.step(params["imputer"], carry, inp, noise_var, first_layer)
            return new, carry

        return jax.lax.scan(body, state, inputs)
