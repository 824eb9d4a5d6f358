"""Brax environments by the paper's task names, vmapped, with episode limits and auto-reset.

The latent state s_t of the paper is the clean Brax observation (Ant: D = 27). Every task
runs on the ``mjx`` backend unless asked otherwise; ``swimmer`` exists only on Brax's
``generalized`` backend. ``playground:<Name>`` is one of MuJoCo Playground's DM Control
Suite tasks (the optional ``playground`` package), on MJX's JAX implementation, wrapped by
Playground's own training wrapper (Brax's vmap, episode and auto-reset wrappers): the same
batched ``reset``/``step``, ``obs``, ``reward``, ``done`` and ``info['truncation']``.
"""

from __future__ import annotations

import contextlib
import functools
import io
import types
import warnings

import jax
import jax.numpy as jnp

# mujoco-mjx prints "Failed to import warp: ..." to stdout when its optional Warp backend is
# not installed (it then runs without it). We never use Warp, and that line before every
# command's output reads like an error, so the import that triggers it is kept quiet.
with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx
from brax import base as brax_base
from brax import envs as brax_envs
from brax.envs.base import Env
from brax.mjx import pipeline as mjx_pipeline

from bippo_jax import mjx_linesearch
from bippo_jax.config import PLAYGROUND_PREFIX, install_line

# MJX's line search as a while loop that ends with the batch's last search: the same physics,
# 1.5-3x faster env steps on the CPU, as fast as MJX's scan on a GPU (``bippo_jax.mjx_linesearch``).
MJX_LINESEARCH = mjx_linesearch.install()

# Our names -> Brax registry names (identical today; kept explicit so a Brax rename
# breaks here, with a clear message, not deep in a trace).
BRAX_NAMES = {
    "ant": "ant",
    "halfcheetah": "halfcheetah",
    "hopper": "hopper",
    "walker2d": "walker2d",
    "swimmer": "swimmer",
    "reacher": "reacher",
    "inverted_pendulum": "inverted_pendulum",
    "inverted_double_pendulum": "inverted_double_pendulum",
    "humanoid": "humanoid",
}


def _patch_brax_fluid() -> None:
    """brax 0.14.2's fluid model (used by swimmer) calls ``jnp.clip(a_min=...)``.

    jax >= 0.10 removed the ``a_min``/``a_max`` spellings; give that one module a numpy
    namespace whose ``clip`` accepts both, leaving the global ``jax.numpy`` untouched.
    """
    from brax import fluid

    if getattr(fluid.jp, "_bippo_compat", False):
        return

    def clip(x, a_min=None, a_max=None, *, min=None, max=None):  # noqa: A002
        return jnp.clip(x, a_min if min is None else min, a_max if max is None else max)

    compat = types.SimpleNamespace(**{k: getattr(jnp, k) for k in dir(jnp) if not k[:2] == "__"})
    compat.clip = clip
    compat._bippo_compat = True
    fluid.jp = compat


def kinematic_init(sys, q, qd, act=None, ctrl=None, unused_debug=False) -> mjx_pipeline.State:
    """``brax.mjx.pipeline.init`` with kinematics in place of the whole forward dynamics.

    Brax's init runs ``mjx.forward`` (collision, constraints and the constraint solver's
    iterations: as large a program as a step) only to fill fields that no reset reads: every
    Brax task's reset observation and reward read q, qd and the link frames x = (xpos, xquat)
    and velocities xd (from cvel and subtree_com). This init computes just those:
    ``mjx.kinematics`` (x), ``mjx.com_pos`` (subtree_com, cdof) and ``mjx.com_vel`` (cvel).
    The first step is unchanged, because ``mjx.step`` begins with ``mjx.forward`` from
    (qpos, qvel, act, ctrl, qacc_warmstart), and ``mjx.forward`` leaves qacc_warmstart at
    ``make_data``'s zeros in both inits (only a step's ``_advance`` sets it). What it saves is
    compilation: every reset in a program (the trainer's init, each evaluation) compiles
    without a second copy of the solver.
    """
    data = mujoco.mjx.make_data(sys).replace(qpos=q, qvel=qd)
    if act is not None:
        data = data.replace(act=act)
    if ctrl is not None:
        data = data.replace(ctrl=ctrl)
    data = mujoco.mjx.com_vel(sys, mujoco.mjx.com_pos(sys, mujoco.mjx.kinematics(sys, data)))

    # From here on exactly brax.mjx.pipeline.init's conversion of Data to a Brax State.
    x = brax_base.Transform(pos=data.xpos[1:], rot=data.xquat[1:])
    cvel = brax_base.Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
    offset = data.xpos[1:, :] - data.subtree_com[sys.body_rootid[1:]]
    xd = brax_base.Transform.create(pos=offset).vmap().do(cvel)
    contact = data._impl.contact  # where mujoco-mjx 3.17 keeps it (``data.contact`` is deprecated)
    fields = {**data.__dict__, "contact": mjx_pipeline._reformat_contact(sys, contact)}
    return mjx_pipeline.State(q=data.qpos, qd=data.qvel, x=x, xd=xd, **fields)


# Brax's MJX pipeline with the kinematic init; its step unchanged.
KINEMATIC_RESET_PIPELINE = types.SimpleNamespace(init=kinematic_init, step=mjx_pipeline.step)


def is_playground(name: str) -> bool:
    return name.startswith(PLAYGROUND_PREFIX)


def playground_task(name: str):
    """Playground's DM Control Suite task ``playground:<Task>`` on MJX's JAX implementation,
    unwrapped (``_make_playground`` wraps it for our trainer, Brax's trainer wraps it itself)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # its Warp import notice, as above
            from mujoco_playground import registry
    except ImportError:
        raise ImportError(f"env={name!r} needs MuJoCo Playground: {install_line('playground', 'playground')}") from None
    task = name.removeprefix(PLAYGROUND_PREFIX)
    return registry.dm_control_suite.load(task, config_overrides={"impl": "jax"})  # MJX on JAX, not Warp


def _make_playground(name: str, episode_length: int, action_repeat: int) -> Env:
    """Playground's DM Control Suite task ``playground:<Task>``, wrapped for training."""
    from mujoco_playground import wrapper

    env = playground_task(name)
    return wrapper.wrap_for_brax_training(env, episode_length=episode_length, action_repeat=action_repeat)


def default_backend(name: str) -> str:
    return "generalized" if name == "swimmer" else "mjx"


@functools.cache
def make_env(
    name: str,
    backend: str = "auto",
    episode_length: int = 1000,
    action_repeat: int = 1,
    kinematic_reset: bool = True,
) -> Env:
    """Returns the Brax task ``name``, wrapped for training.

    The wrapped env is batched: ``reset(keys[B])`` and ``step(state[B], action[B, A])``
    (Brax's VmapWrapper), truncates episodes after ``episode_length`` agent steps with
    ``state.info['truncation'] = 1`` (EpisodeWrapper), and auto-resets finished episodes
    so that the returned observation of a done step is the next episode's first one.
    On the ``mjx`` backend a reset computes kinematics only (``kinematic_init``: the same
    observations and steps, a smaller program); ``kinematic_reset=False`` keeps Brax's full
    ``mjx.forward`` at reset, for code that reads contact or constraint fields of a reset state.
    Cached, so tests and benchmarks share one instance (and its compiled functions).
    """
    if is_playground(name):
        return _make_playground(name, episode_length, action_repeat)
    if name not in BRAX_NAMES:
        raise ValueError(f"unknown env {name!r}; allowed: {', '.join(BRAX_NAMES)}")
    backend = default_backend(name) if backend == "auto" else backend
    if backend == "generalized":
        _patch_brax_fluid()
    with warnings.catch_warnings():  # Brax's notice that its own pipelines are unmaintained
        warnings.filterwarnings("ignore", message="Brax System, piplines", category=UserWarning)
        env = brax_envs.get_environment(BRAX_NAMES[name], backend=backend)
    if backend == "mjx" and kinematic_reset:
        env._pipeline = KINEMATIC_RESET_PIPELINE  # PipelineEnv.pipeline_init calls _pipeline.init
    return brax_envs.training.wrap(env, episode_length=episode_length, action_repeat=action_repeat)


def env_from_config(config) -> Env:
    """``make_env`` with a ``Config``'s environment keys (env, backend, episode_length,
    action_repeat, kinematic_reset): the env its trainer and its evaluation both step."""
    return make_env(
        config.env, config.resolved_backend, config.episode_length, config.action_repeat, config.kinematic_reset
    )


def observation_size(env: Env) -> int:
    """D of a wrapped (batched) env, from the shape of its reset alone.

    Brax's own ``observation_size`` runs an eager reset, which costs ~40 s on the CPU for an
    MJX task; abstract evaluation costs a trace.
    """
    keys = jax.ShapeDtypeStruct((1, 2), jnp.uint32)
    return int(jax.eval_shape(env.reset, keys).obs.shape[-1])


def mj_model(env: Env):
    """The task's ``mujoco.MjModel`` (what MuJoCo's renderer draws), for Brax's and Playground's tasks."""
    return env.sys.mj_model if hasattr(env, "sys") else env.mj_model


def poses(env_state):
    """(body positions [..., bodies, 3], orientations [..., bodies, 4], generalized positions
    [..., nq]) of an env state, Brax's (``pipeline_state``) or Playground's (``data``); the
    world body is left out, as Brax's ``x`` leaves it out."""
    if hasattr(env_state, "pipeline_state"):
        pipeline = env_state.pipeline_state
        return pipeline.x.pos, pipeline.x.rot, pipeline.q
    data = env_state.data
    return data.xpos[..., 1:, :], data.xquat[..., 1:, :], data.qpos
