"""Our oracle's update against the same update assembled from Brax's own PPO functions.

    python -m benchmarks.brax_parity --env inverted_pendulum --num-envs 4 --unroll-length 10 \
        --num-minibatches 2 --update-epochs 2        # CPU, seconds (tests/test_brax_reference.py)
    python -m benchmarks.brax_parity --env ant --out parity.json   # GPU: Brax's Ant layout

Both sides start from the same parameters and learn from the same rollout, in one program:
our trainer's update (``preset=brax``; its phases from ``bippo_jax.update``), and Brax's
``training_step`` rebuilt from Brax's functions — ``running_statistics.update`` on the
batch's observations, then ``update_epochs`` passes of ``num_minibatches`` Adam steps
(``optax.adam``, unclipped) on ``compute_ppo_loss`` — fed the very arrays our trainer's
``collect`` made (not a second rollout, which a GPU need not round alike) and each epoch's
permutation of our trainer. The entropy bonus is off: its one-draw estimate lays its noise
out differently in the two programs (tests/test_brax_reference.py checks it on its own).
After every update the parameters of both are compared leaf by leaf as steps from the
start, in units of the leaf's largest step. Brax's networks hold our weights: our torso and
head layers are Brax's MLP layers ``hidden_0 … hidden_n`` in order (``to_brax``).

Not part of the library: Brax's trainer stays out of ``bippo_jax`` (the library's design choice).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bippo_jax.config import Config, make_config


def brax_mlp(first_layer, head):
    """Our torso + head layers as Brax's MLP variables: hidden_0 … hidden_n in order."""
    layers = [first_layer["Dense_0"]] + [head[f"Dense_{i}"] for i in range(len(head))]
    return {"params": {f"hidden_{i}": layer for i, layer in enumerate(layers)}}


def to_brax(params):
    """Our actor-critic's parameters (separate first layers) as Brax's ``PPONetworkParams``."""
    from brax.training.agents.ppo import losses as brax_losses

    p = params["actor_critic"]["params"]
    return brax_losses.PPONetworkParams(
        policy=brax_mlp(p["torso"], p["policy_head"]), value=brax_mlp(p["value_torso"], p["value_head"])
    )


def from_brax(tree, like):
    """A tree in Brax's layout (parameters or gradients) back into our actor-critic's names."""
    p = like["actor_critic"]["params"]

    def unpack(net, n_head):
        layers = [net["params"][f"hidden_{i}"] for i in range(n_head + 1)]
        return {"Dense_0": layers[0]}, {f"Dense_{i}": layers[i + 1] for i in range(n_head)}

    torso, policy_head = unpack(tree.policy, len(p["policy_head"]))
    value_torso, value_head = unpack(tree.value, len(p["value_head"]))
    return {"torso": torso, "policy_head": policy_head, "value_torso": value_torso, "value_head": value_head}


def brax_network(config: Config, obs_dim: int, action_dim: int):
    """Brax's PPO networks as its trainer builds them (``make_ppo_networks``), at our shapes."""
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as brax_networks

    return brax_networks.make_ppo_networks(
        obs_dim,
        action_dim,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(config.hidden_size,) * config.policy_layers,
        value_hidden_layer_sizes=(config.value_hidden_size,) * config.value_layers,
        activation=jax.nn.swish,
    )


def brax_loss(config: Config, brax_net, params, norm, data, key, entropy_cost: float = 0.0):
    """Brax's ``compute_ppo_loss`` with our config's γ, λ, ε and reward scale."""
    from brax.training.agents.ppo import losses as brax_losses

    return brax_losses.compute_ppo_loss(
        params,
        norm,
        data,
        key,
        ppo_network=brax_net,
        entropy_cost=entropy_cost,
        discounting=config.gamma,
        reward_scaling=config.reward_scaling,
        gae_lambda=config.gae_lambda,
        clipping_epsilon=config.clip_eps,
        normalize_advantage=True,
        vf_coefficient=0.5,  # Brax's train() default, which its Ant settings keep
    )


def collected_as_brax_data(config: Config, collected, brax_net, brax_params, brax_norm):
    """Our trainer's own rollout (``update.collect``'s arrays, the ones its update learns
    from) as Brax's ``Transition`` of [sequences, seq_len] with the behaviour
    log-probabilities of Brax's policy at ``brax_params`` and ``brax_norm`` (the rollout's
    normalizer); and the raw observations [T·B, D] the normalizer learns from."""
    num_chunks = config.unroll_length // config.seq_len
    t = collected.transitions

    def sequences(x):  # [T, B, ...] -> [C·B, L, ...], our trainer's order of sequences
        x = x.reshape((num_chunks, config.seq_len) + x.shape[1:])
        x = jnp.swapaxes(x, 1, 2)
        return x.reshape((-1, config.seq_len) + x.shape[3:])

    flat = lambda x: x.reshape((config.unroll_length,) + x.shape[2:])  # noqa: E731  [C, L, B] -> [T, B]
    obs = flat(t.raw_clean)
    following = jnp.concatenate([obs[1:], collected.env.raw_clean[None]])  # s_{t+1}: after an auto-reset, the start
    old_logits = brax_net.policy_network.apply(brax_norm, brax_params.policy, obs)
    u = flat(t.action)
    steps = brax_transition(
        brax_net, old_logits, obs, following, u, flat(t.env_reward), flat(t.termination), flat(t.truncation)
    )
    return jax.tree.map(sequences, steps), obs.reshape(-1, obs.shape[-1])


def brax_transition(brax_net, logits, obs, next_obs, raw_action, reward, termination, truncation):
    """Steps as Brax's ``Transition`` with the extras ``compute_ppo_loss`` reads; the
    behaviour log-probabilities are Brax's, of ``raw_action`` under the policy ``logits``."""
    from brax.training import types as brax_types

    return brax_types.Transition(
        observation=obs,
        action=jnp.tanh(raw_action),
        reward=reward,
        discount=1.0 - termination,
        next_observation=next_obs,
        extras={
            "state_extras": {"truncation": truncation},
            "policy_extras": {
                "raw_action": raw_action,
                "log_prob": brax_net.parametric_action_distribution.log_prob(logits, raw_action),
                "distribution_params": logits,
            },
        },
    )


def brax_update(config: Config, brax_net, optimizer, collected, k_epochs, brax_params, brax_opt, brax_norm):
    """One update as Brax's ``training_step`` makes it, on our trainer's rollout
    ``collected`` and with its permutations (from its epoch key ``k_epochs``); returns
    Brax's (params, Adam state, normalizer)."""
    from brax.training.acme import running_statistics

    data, observations = collected_as_brax_data(config, collected, brax_net, brax_params, brax_norm)
    brax_norm = running_statistics.update(brax_norm, observations)
    grad = jax.grad(lambda p, minibatch, k: brax_loss(config, brax_net, p, brax_norm, minibatch, k)[0])

    def minibatch_step(carry, inputs):  # Brax's minibatch_step: one Adam step on one minibatch
        params, opt_state = carry
        minibatch, key = inputs
        updates, opt_state = optimizer.update(grad(params, minibatch, key), opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    def sgd_step(carry, epoch_key):  # Brax's sgd_step, shuffled by our trainer's permutation
        k_permutation, k_minibatches = jax.random.split(epoch_key)
        permutation = jax.random.permutation(k_permutation, config.num_sequences)
        shuffled = jax.tree.map(lambda x: x[permutation].reshape((config.num_minibatches, -1) + x.shape[1:]), data)
        keys = jax.random.split(k_minibatches, config.num_minibatches)
        return jax.lax.scan(minibatch_step, carry, (shuffled, keys))[0], None

    epoch_keys = jax.random.split(k_epochs, config.update_epochs)
    (brax_params, brax_opt), _ = jax.lax.scan(sgd_step, (brax_params, brax_opt), epoch_keys)
    return brax_params, brax_opt, brax_norm


def step_disagreement(brax_params, ours, start) -> dict[str, dict[str, float]]:
    """Per leaf (Brax's names): |our step − Brax's step| in units of Brax's largest step on
    that leaf, its maximum and 99.9th percentile, and that largest step."""
    out = {}
    for (path, a), b, s0 in zip(
        jax.tree_util.tree_leaves_with_path(brax_params), jax.tree.leaves(ours), jax.tree.leaves(start), strict=True
    ):
        moved = float(jnp.abs(a - s0).max())
        off = np.abs(np.asarray(b - a)) / max(moved, np.finfo(np.float32).tiny)
        out[jax.tree_util.keystr(path)] = dict(max=float(off.max()), q999=float(np.quantile(off, 0.999)), step=moved)
    return out


class Parity:
    """Our trainer and the Brax-built update side by side, from one initial state."""

    def __init__(self, config: Config, seed: int = 0):
        from brax.training.acme import running_statistics, specs

        from bippo_jax.train import make_trainer

        self.config = config
        self.trainer = make_trainer(config)
        agent = self.trainer.agent
        brax_net = brax_network(config, agent.obs_dim, agent.action_dim)
        optimizer = optax.adam(config.learning_rate, eps=config.adam_eps)  # Brax's optimizer, unclipped
        self.state = self.trainer.init(jax.random.PRNGKey(seed))
        self.start = to_brax(self.state.params)
        norm = running_statistics.init_state(specs.Array((agent.obs_dim,), jnp.dtype("float32")))
        self.brax = (self.start, optimizer.init(self.start), norm)
        self._brax_update = functools.partial(brax_update, config, brax_net, optimizer)
        self._both = jax.jit(self.both_updates)

    def both_updates(self, state, brax):
        """One update on each side from our trainer's rollout, in one program: our trainer's
        phases (``bippo_jax.update``, as its ``run`` composes them) and Brax's update on the
        very arrays our update learns from. Returns (our next state, Brax's next triple)."""
        from bippo_jax import update

        setup = self.trainer.setup
        next_state, _, collected = update.step_with_rollout(setup, update.learner(setup), state)
        return next_state, self._brax_update(collected, update.update_keys(state.key).epochs, *brax)

    def brax_step(self, state):
        """Brax's update from ``state``'s rollout, not advancing either side."""
        return self._both(state, self.brax)[1]

    def our_step(self, state):
        """Our trainer's update from ``state``, not advancing either side."""
        return self._both(state, self.brax)[0]

    def step(self) -> None:
        """One update on both sides, from our trainer's current rollout."""
        self.state, self.brax = self._both(self.state, self.brax)

    def disagreement(self) -> dict[str, dict[str, float]]:
        return step_disagreement(self.brax[0], to_brax(self.state.params), self.start)

    def normalizer_disagreement(self) -> dict[str, float]:
        from bippo_jax import normalization

        brax_norm = self.brax[2]
        mean = np.abs(np.asarray(self.state.norm.mean - brax_norm.mean))
        std = np.abs(np.asarray(normalization.std(self.state.norm) / brax_norm.std - 1.0))
        return dict(mean_max_abs=float(mean.max()), std_max_rel=float(std.max()))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="ant")
    parser.add_argument("--updates", type=int, default=3)
    parser.add_argument("--num-envs", type=int, default=None, help="default: the brax preset's (4096)")
    parser.add_argument("--unroll-length", type=int, default=None, help="default: the brax preset's (80)")
    parser.add_argument("--num-minibatches", type=int, default=None)
    parser.add_argument("--update-epochs", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the per-update disagreements as JSON")
    args = parser.parse_args(argv)
    keys = dict(preset="brax", env=args.env, method="ppo", entropy_coef=0.0, eval_every=0)
    for key in ("num_envs", "unroll_length", "num_minibatches", "update_epochs"):
        if getattr(args, key) is not None:
            keys[key] = getattr(args, key)
    config = make_config(keys)
    parity = Parity(config, args.seed)
    updates = []
    for n in range(1, args.updates + 1):
        t0 = time.time()
        parity.step()
        leaves = parity.disagreement()
        worst = max(leaves, key=lambda k: leaves[k]["q999"])
        row = dict(update=n, seconds=time.time() - t0, leaves=leaves, normalizer=parity.normalizer_disagreement())
        updates.append(row)
        print(
            f"update {n}: worst leaf {worst}: 99.9% within {leaves[worst]['q999']:.2e}, max {leaves[worst]['max']:.2e} "
            f"of its largest step; normalizer {row['normalizer']}",
            flush=True,
        )
    if args.out:
        meta = dict(device=str(jax.devices()[0]), jax=jax.__version__, date=time.strftime("%F"))
        meta |= dict(git_commit=os.environ.get("GIT_COMMIT", "unknown"), config=config.to_dict())
        with open(args.out, "w") as f:
            json.dump(meta | dict(updates=updates), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
