"""The run configuration: one frozen dataclass, presets, ``key=value`` parsing, validation.

Every hyperparameter of a run lives in :class:`Config`. Sizes are static Python ints (they
fix array shapes); the corruption knobs η and σ are also passed to the jitted ``train_fn``
as array leaves, so ``jax.vmap`` over them trains several settings in one program.

Validation happens here, on the host, before anything is traced or compiled: a bad key or
value raises :class:`ConfigError` whose message names the key, the value and what is
allowed.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from typing import Any

from bippo_jax import domains
from bippo_jax import method_registry as registry
from bippo_jax.config_docs import MEANINGS, SECTIONS
from bippo_jax.domains import Domain

ENV_NAMES = (
    "ant",
    "halfcheetah",
    "hopper",
    "walker2d",
    "swimmer",
    "reacher",
    "inverted_pendulum",
    "inverted_double_pendulum",
    "humanoid",
)
# MuJoCo Playground's DM Control Suite (``registry.dm_control_suite.ALL_ENVS`` of playground
# 0.2.0; a test compares): its tasks that load offline. Its locomotion and manipulation tasks
# fetch their assets from the internet when created. Listed here so that config imports no JAX.
PLAYGROUND_PREFIX = "playground:"  # env=playground:<Task> (bippo_jax.envs reads it)
PLAYGROUND_TASKS = (
    "AcrobotSwingup",
    "AcrobotSwingupSparse",
    "BallInCup",
    "CartpoleBalance",
    "CartpoleBalanceSparse",
    "CartpoleSwingup",
    "CartpoleSwingupSparse",
    "CheetahRun",
    "FingerSpin",
    "FingerTurnEasy",
    "FingerTurnHard",
    "FishSwim",
    "HopperHop",
    "HopperStand",
    "HumanoidStand",
    "HumanoidWalk",
    "HumanoidRun",
    "PendulumSwingup",
    "PointMass",
    "ReacherEasy",
    "ReacherHard",
    "SwimmerSwimmer6",
    "WalkerRun",
    "WalkerStand",
    "WalkerWalk",
)
METHOD_NAMES = registry.names()  # the built-in methods; registry.names() has any registered since
MECHANISMS = ("mcar", "mar", "burst", "dead")  # bippo_jax.corruption.MECHANISMS
BELIEF_FEATURES = ("mean", "diag", "cholesky")
BACKENDS = ("auto", "mjx", "generalized", "positional", "spring")
PRESETS = ("auto", "cpu", "paper", "gpu", "brax")
POLICIES = ("gaussian", "tanh_gaussian")  # bippo_jax.policy.POLICIES (config imports no JAX)
ACTIVATIONS = ("tanh", "swish")  # bippo_jax.networks.ACTIVATIONS
REFILTER = ("minibatch", "epoch", "rollout")
OPTIMIZERS = ("adam", "kfac")
LR_SCHEDULES = ("constant", "linear")
ACTOR_CRITIC_INITS = ("orthogonal", "lecun_uniform")  # bippo_jax.networks.INITS
ADVANTAGE_ESTIMATORS = ("gae", "brax")  # bippo_jax.losses.gae's estimator=
ADVANTAGE_RECOMPUTE = ("never", "epoch", "minibatch")
PREDICT_COVARIANCE = ("model", "linearized")
KALMAN_UPDATE = ("whitened", "joseph", "sequential")  # bippo_jax.belief.KALMAN_FORMS (config imports no JAX)


class ConfigError(ValueError):
    """A configuration key or value that is not allowed; the message says what is."""


@dataclasses.dataclass(frozen=True)
class Config:
    """All settings of one training run (the defaults are the ``cpu`` preset).

    Each field is a ``key=value`` of the command line and of ``make_config``. What each key
    means is written once, in ``config_docs.MEANINGS``; what it admits in ``DOMAINS``; its
    section in ``config_docs.SECTIONS`` (``Config.section``). ``docs/configuration.md`` and
    ``python -m bippo_jax.train help`` are generated from them.
    """

    env: str = "inverted_pendulum"
    backend: str = "auto"
    episode_length: int = 200
    action_repeat: int = 1
    kinematic_reset: bool = True

    mechanism: str = "mcar"
    eta: float = 0.1
    sigma: float = 1.0
    burst_length: float = 1.0

    method: str = "bi"
    belief_features: str = "diag"
    predict_covariance: str = "model"
    kalman_update: str = "whitened"
    min_std: float = 1e-3
    noise_floor: float = 0.0
    min_variance: float = 1e-6  # = min_std²: without it exact (σ = 0) observations break the filter
    num_imputations: int = 5
    lstm_size: int = 64
    lstm_unroll: int = 1

    hidden_size: int = 64
    share_first_layer: bool = True
    init_log_std: float = -0.5
    policy: str = "gaussian"
    policy_layers: int = 2
    value_layers: int = 2
    value_hidden_size: int = 0
    activation: str = "tanh"
    actor_critic_init: str = "orthogonal"
    model_hidden_size: int = 0

    learning_rate: float = 3e-4
    lr_schedule: str = "constant"
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    entropy_coef: float = 0.0
    value_coef: float = 1.0
    model_coef: float = 1.0
    reward_scaling: float = 1.0
    normalize_rewards: bool = True
    normalize_observations: bool = True
    recompute_advantages: str = "never"
    normalize_before_update: bool = False
    advantage_horizon: int = 0
    advantage_estimator: str = "gae"
    refilter: str = "minibatch"
    optimizer: str = "adam"
    kfac_kl_clip: float = 0.001
    kfac_damping: float = 0.01

    total_steps: int = 100_000
    num_envs: int = 32
    unroll_length: int = 64
    seq_len: int = 32
    num_minibatches: int = 4
    update_epochs: int = 4
    model_epochs: int = 0

    eval_every: int = 0
    num_eval_envs: int = 16
    deterministic_eval: bool = True

    num_devices: int = 0
    seed: int = 0
    num_seeds: int = 1
    log_every: int = 5
    out_dir: str = "runs"
    preset: str = "cpu"

    checkpoint_every: int = 10
    keep_checkpoints: int = 3
    tensorboard: bool = True
    wandb: str = ""

    def section(self, name: str) -> dict[str, Any]:
        """The values of one section of keys (``config_docs.SECTIONS``: env, corruption,
        method, networks, ppo, schedule, evaluation, run)."""
        if name not in SECTIONS:
            raise KeyError(f"no config section {name!r}; sections: {', '.join(SECTIONS)}")
        return {key: getattr(self, key) for key in SECTIONS[name]}

    # ---- derived sizes -------------------------------------------------------------
    @property
    def steps_per_update(self) -> int:
        """Env steps collected per update and per seed."""
        return self.num_envs * self.unroll_length * self.action_repeat

    @property
    def num_updates(self) -> int:
        return max(1, self.total_steps // self.steps_per_update)

    @property
    def num_sequences(self) -> int:
        return self.num_envs * (self.unroll_length // self.seq_len)

    @property
    def model_hidden(self) -> int:
        """Units of the learned dynamics models (BI's transition network, EI's predictor)."""
        return self.model_hidden_size or self.hidden_size

    @property
    def resolved_backend(self) -> str:
        if self.backend != "auto":
            return self.backend
        return "generalized" if self.env == "swimmer" else "mjx"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


# Preset overrides on top of the dataclass defaults (which are the `cpu` preset).
_PRESET_VALUES: dict[str, dict[str, Any]] = {
    "cpu": {},
    # The paper (OpenAI Baselines ppo2 on MuJoCo): 2048 steps per update, 32 minibatches
    # of 64 steps, 10 epochs, lr 3e-4 annealed linearly to 0, eps 1e-5, γ 0.99, λ 0.95,
    # clip 0.2, no entropy bonus, λv = λp = 1, gradient norm clipped at 0.5, 2M steps,
    # 1000-step episodes.
    "paper": dict(
        episode_length=1000,
        lr_schedule="linear",
        mechanism="mar",
        total_steps=2_000_000,
        num_envs=8,
        unroll_length=256,
        seq_len=64,
        num_minibatches=32,
        update_epochs=10,
        eval_every=10,
        log_every=20,
        checkpoint_every=100,
    ),
    # The GPU default: Brax's published Ant sample layout (4096 envs, 327,680 env steps
    # per update in 32 minibatches of 10,240 steps, 4 epochs), with the discount, reward
    # scaling (instead of reward normalization) and unclipped gradients of Brax's tuned Ant
    # settings, but no entropy bonus: Brax's 1e-2 is tuned for its tanh-squashed policy;
    # on our clipped Gaussian it rewards wide noise, and on Ant (2026-12-14, H100, BI-PPO,
    # 7.9M steps, experiments/results/ant_bi_mcar_ppo_settings) dropping it raised the
    # evaluation reward from 54 to 82 with either network shape. Two departures from the
    # paper besides the network shapes below, after the 2026-12-13 Ant runs
    # (the journal `git show 13fe55e:experiments/results/NOTES.md`) learned ~2x slower than Brax:
    # separate first layers (a value loss on 10x-scaled rewards would dominate a shared
    # one) and 16-step sequences, so a minibatch draws from 640 envs' sequences, not 128.
    # GAE within 5-step windows, as Brax computes it within each 5-step unroll: on a
    # 128-env CPU Ant layout (2026-12-15, experiments/results/cpu_ant_reference) the
    # oracle's evaluation at 0.82M steps rose from 102/70 to 656/476 (seeds 0/1; Brax's
    # PPO: 343), and at 512 envs from 79 to 323 at 2M (Brax: 434): GAE over the whole
    # 80-step rollout was most of the gap to Brax.
    # An Ant setting, as γ and the reward scale are: on CPU Hopper (64 envs, 300k steps)
    # 10-step windows lowered the oracle from 309 to ~200 (the journal `git show 13fe55e:experiments/results/NOTES.md`).
    "gpu": dict(
        episode_length=1000,
        total_steps=50_000_000,
        num_envs=4096,
        unroll_length=80,
        seq_len=16,
        share_first_layer=False,
        num_minibatches=32,
        update_epochs=4,
        gamma=0.97,
        reward_scaling=10.0,
        normalize_rewards=False,
        max_grad_norm=float("inf"),
        entropy_coef=0.0,
        advantage_horizon=5,
        # σ₀ = e^−1 = 0.37, not 0.61: Ant pays 0.5 Σ a² for control, so the agent's first
        # job is to quieten its noise, and a state-independent log σ moves ~lr per Adam
        # step, which takes millions of env steps at 4096 envs. On the 512-env CPU layout
        # the oracle rose from 323/336 to 652/710 at 2M steps (seeds 0/1; Brax's PPO 434):
        # experiments/results/cpu_ant_reference, the 2026-12-15 run.
        init_log_std=-1.0,
        # Brax's Ant network shapes (policy 4x32, value 5x256, swish) instead of the
        # paper's 2x64 tanh: with 2x64 the oracle and BI-PPO learned to stand still (the
        # ~800 floor, experiments/results/floor) and stayed there, 796 and 827 at 25M
        # steps while Brax's PPO reached 2,003 (H100, experiments/results/ant_reference_v4).
        # With these shapes the oracle walks: 1,756 / 2,281 at 40M steps (seeds 0/1),
        # Brax 2,576 at 35M and BI-PPO under 30% MAR 1,089 at 26M, tracking the oracle
        # (H100, experiments/results/ant_reference_v5). BI's transition network and EI's
        # predictor keep 64 units: a 32-unit model would halve the paper's.
        hidden_size=32,
        policy_layers=4,
        value_layers=5,
        value_hidden_size=256,
        activation="swish",
        model_hidden_size=64,
        eval_every=5,
        num_eval_envs=128,
        log_every=5,
    ),
}
# Brax's PPO as its trainer runs Ant (brax.training.agents.ppo.train with the published Ant
# settings, benchmarks/brax_ppo.py's PUBLISHED_ANT): the gpu preset's layout and networks
# with Brax's loss and policy choices. 65,536 sequences of 5 steps per update, GAE inside
# each from its own bootstrap V, recomputed in every minibatch with the current V
# (Brax computes them inside its loss); Brax's advantage; the normalizer updated before the
# update; tanh-squashed Gaussian with σ(s) from the policy network; entropy bonus 1e-2;
# clip 0.3; Adam ε 1e-8; lecun-uniform kernels. Brax's value loss is ½·½ E[(V − v)²]
# (compute_ppo_loss with vf_coefficient=0.5), ours λv·½ E[(V − v)²]: λv = 0.5.
# tests/test_brax_reference.py holds the loss to Brax's own compute_ppo_loss under it.
_PRESET_VALUES["brax"] = _PRESET_VALUES["gpu"] | dict(
    seq_len=5,
    policy="tanh_gaussian",
    entropy_coef=0.01,
    clip_eps=0.3,
    adam_eps=1e-8,
    advantage_estimator="brax",
    recompute_advantages="minibatch",
    actor_critic_init="lecun_uniform",
    normalize_before_update=True,
    value_coef=0.5,
)

# A preset's values for one method, applied over the preset's own and under the user's keys.
# gpu, bi: the update in two phases (model_epochs=1) instead of Algorithm 1's joint update
# (model_epochs=0, the paper preset's). The joint update re-filters every minibatch of every
# epoch (4 x 32 sequential re-filterings per update against 32), and on an H100 (2026-12-22,
# benchmarks/results/headline-h100-2026-12-22) it ran at 0.45x Brax's PPO against 0.74x.
# Neither a Cholesky-free filter nor CUDA graphs over its loops moved it (0.53x and 0.44x its
# speed). In reward no task's seeds separate the two: Ant to 20M steps 797 against 688 (H200,
# one seed each, experiments/results/ant_reference_v10); CPU inverted_double_pendulum, 4 seeds,
# η > 0, 901 against 875 (experiments/results/cpu_model_epochs); CPU Hopper, 4 seeds, 819k
# steps, 827 against 995, joint ahead in 4 of 8 pairs (experiments/results/
# cpu_model_epochs_hopper). Its belief's ±2σ coverage is higher in all 16 corrupted pairs of
# the two CPU tasks (0.95 against 0.85, 0.86 against 0.77); its imputation MSE is half the
# joint update's on IDP and 1.6x on Hopper. The sweep's layouts, on the paper preset, keep
# the joint update.
_PRESET_METHOD_VALUES: dict[str, dict[str, dict[str, Any]]] = {
    "gpu": {"bi": dict(model_epochs=1)},
    "brax": {"bi": dict(model_epochs=1)},
}


def _field_types() -> dict[str, type]:
    return {f.name: f.type for f in dataclasses.fields(Config)}


def _parse_value(key: str, text: str, kind: str) -> Any:
    if kind == "bool":
        lowered = text.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}={text!r}: expected a boolean (true/false)")
    if kind == "int":
        try:
            value = float(text)  # accept 2e6 and 2_000_000
        except ValueError:
            raise ConfigError(f"{key}={text!r}: expected an integer") from None
        if not value.is_integer():
            raise ConfigError(f"{key}={text!r}: expected an integer")
        return int(value)
    if kind == "float":
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{key}={text!r}: expected a number") from None
    return text


# Values an option took before it grew more choices, as saved configs and old commands
# spell them: recompute_advantages was a switch (true = once per epoch).
_LEGACY_VALUES: dict[str, dict[Any, Any]] = {
    "recompute_advantages": {True: "epoch", False: "never", "true": "epoch", "false": "never"},
}


def _legacy_key(value: Any) -> Any:
    """A lookup key for ``_LEGACY_VALUES``: bools as themselves (1 == True must not match), text lowered."""
    return value.lower() if isinstance(value, str) else value if isinstance(value, bool) else None


def _resolve_preset(name: str) -> str:
    if name != "auto":
        return name
    import jax  # imported lazily: parsing must not need a backend otherwise

    return "gpu" if jax.default_backend() == "gpu" else "cpu"


def make_config(overrides: dict[str, Any] | None = None) -> Config:
    """Builds and validates a Config from a preset and explicit overrides.

    ``overrides`` may hold strings (from the command line) or typed values. The preset
    (``preset=`` key, default ``cpu``) is applied first, then its values for the method
    (``_PRESET_METHOD_VALUES``: the ``gpu`` preset's ``model_epochs=1`` for ``bi``), then
    the other overrides.
    """
    overrides = dict(overrides or {})
    types = _field_types()
    unknown = sorted(set(overrides) - set(types))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(unknown)}; allowed keys: {', '.join(types)}")
    typed: dict[str, Any] = {}
    for key, value in overrides.items():
        kind = types[key] if isinstance(types[key], str) else types[key].__name__
        typed[key] = _parse_value(key, value, kind) if isinstance(value, str) else value
        typed[key] = _LEGACY_VALUES.get(key, {}).get(_legacy_key(typed[key]), typed[key])
    preset = typed.pop("preset", "cpu")
    if preset not in PRESETS:
        raise ConfigError(f"preset={preset!r} is unknown; allowed: {', '.join(PRESETS)}")
    preset = _resolve_preset(preset)
    method = typed.get("method", _PRESET_VALUES[preset].get("method", Config.method))
    for_method = {k: v for k, v in _PRESET_METHOD_VALUES.get(preset, {}).get(method, {}).items() if k not in typed}
    values = {**_PRESET_VALUES[preset], **for_method, **typed, "preset": preset}
    config = Config(**values)
    try:
        validate(config)
    except ConfigError as e:
        named = [f"{k}={v!r}" for k, v in for_method.items() if f"{k}=" in str(e)]
        if named:  # the user did not set it: say where it came from
            origin = f"{', '.join(named)} is the {preset} preset's value for method={method!r}"
            raise ConfigError(f"{e} ({origin})") from None
        raise
    return config


# Keys a resumed run may change: they decide how long to train and what the host writes,
# never what the updates up to the checkpoint computed.
RESUMABLE_KEYS = (
    "total_steps",
    "log_every",
    "out_dir",
    "checkpoint_every",
    "keep_checkpoints",
    "tensorboard",
    "wandb",
)


# Keys added after runs were saved, with the value that reproduces what such a run computed
# (a preset may since set another: the paper preset anneals the learning rate since 2026-12-23).
ADDED_KEYS: dict[str, Any] = {"lr_schedule": "constant"}


def saved_config(saved: dict[str, Any]) -> Config:
    """The Config of a saved run (a checkpoint's ``config``): keys it predates take their
    ``ADDED_KEYS`` value, not the preset's current one, so it restores as it trained; a key
    this version does not know (a run of a newer version) is a ConfigError that says so."""
    unknown = sorted(set(saved) - set(_field_types()))
    if unknown:
        raise ConfigError(
            f"the saved config has key(s) {', '.join(unknown)} that this version of bippo_jax does not know: "
            "the run was written by a newer version; resume or load it with that version"
        )
    return make_config({**{k: v for k, v in ADDED_KEYS.items() if k not in saved}, **saved})


def resume_config(saved: dict[str, Any], overrides: dict[str, Any]) -> Config:
    """The config of a resumed run: the checkpoint's ``saved`` one with ``overrides`` applied.

    Overrides may change only ``RESUMABLE_KEYS`` (e.g. ``total_steps`` to train longer);
    any other key given with a different value raises ConfigError naming every such key.
    """
    original = saved_config(saved)
    resumed = saved_config({**saved, **overrides})
    differing = [
        f"{f.name} (checkpoint {getattr(original, f.name)!r}, given {getattr(resumed, f.name)!r})"
        for f in dataclasses.fields(Config)
        if f.name not in RESUMABLE_KEYS and getattr(original, f.name) != getattr(resumed, f.name)
    ]
    if differing:
        raise ConfigError(
            "resume: the config differs from the checkpoint's in "
            + ", ".join(differing)
            + f"; only {', '.join(RESUMABLE_KEYS)} may change when resuming"
        )
    return resumed


def parse_overrides(args: list[str]) -> dict[str, str]:
    """Parses ``key=value`` command-line words into a dict; ConfigError on a word that is not
    ``key=value``, an empty value, or a key given twice (no silent "the last one wins")."""
    out: dict[str, str] = {}
    for word in args:
        key, sep, value = word.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key:
            raise ConfigError(f"argument {word!r} is not of the form key=value")
        if not value:
            raise ConfigError(f"{key}= has no value; give one (e.g. {key}=<value>) or leave the key out")
        if key in out:
            raise ConfigError(f"{key} given twice ({key}={out[key]} and {key}={value}); give it once")
        out[key] = value
    return out


def _domains() -> dict[str, Domain]:
    """Every Config field's domain (``bippo_jax.domains``): what ``validate`` checks first."""
    d = domains
    return {
        "env": d.choice(ENV_NAMES + tuple(PLAYGROUND_PREFIX + t for t in PLAYGROUND_TASKS)),
        "backend": d.choice(BACKENDS),
        "episode_length": d.positive_int(),
        "action_repeat": d.positive_int(),
        "kinematic_reset": d.BOOL,
        "mechanism": d.choice(MECHANISMS),
        "eta": Domain("float", low=0.0, high=1.0, open_high=True, noun="the missing ratio"),
        "sigma": Domain("float", low=0.0, noun="the noise factor"),
        "burst_length": Domain("float", low=1.0, note="1 = a fresh mask every step"),
        "method": d.choice(registry.names()),
        "belief_features": d.choice(BELIEF_FEATURES),
        "predict_covariance": d.choice(PREDICT_COVARIANCE),
        "kalman_update": d.choice(KALMAN_UPDATE),
        "min_std": Domain("float", low=0.0, open_low=True),
        "noise_floor": Domain("float", low=0.0),
        "min_variance": Domain("float", low=0.0),
        "num_imputations": d.positive_int(),
        "lstm_size": d.positive_int(),
        "lstm_unroll": d.positive_int(),
        "hidden_size": d.positive_int(),
        "share_first_layer": d.BOOL,
        "init_log_std": Domain("float"),
        "policy": d.choice(POLICIES),
        "policy_layers": d.positive_int(),
        "value_layers": d.positive_int(),
        "value_hidden_size": d.count("0 = hidden_size"),
        "activation": d.choice(ACTIVATIONS),
        "actor_critic_init": d.choice(ACTOR_CRITIC_INITS),
        "model_hidden_size": d.count("0 = hidden_size"),
        "learning_rate": Domain("float", low=0.0, open_low=True),
        "lr_schedule": d.choice(LR_SCHEDULES),
        "adam_eps": Domain("float", low=0.0, open_low=True),
        "max_grad_norm": Domain("float", low=0.0, open_low=True, infinite=True, note="inf = no clipping"),
        "gamma": Domain("float", low=0.0, high=1.0),
        "gae_lambda": Domain("float", low=0.0, high=1.0),
        "clip_eps": Domain("float", low=0.0),
        "entropy_coef": Domain("float", low=0.0),
        "value_coef": Domain("float", low=0.0),
        "model_coef": Domain("float", low=0.0),
        "reward_scaling": Domain("float", low=0.0, open_low=True),
        "normalize_rewards": d.BOOL,
        "normalize_observations": d.BOOL,
        "recompute_advantages": d.choice(ADVANTAGE_RECOMPUTE),
        "normalize_before_update": d.BOOL,
        "advantage_horizon": d.count("0 = the whole rollout"),
        "advantage_estimator": d.choice(ADVANTAGE_ESTIMATORS),
        "refilter": d.choice(REFILTER),
        "optimizer": d.choice(OPTIMIZERS),
        "kfac_kl_clip": Domain("float", low=0.0, open_low=True, noun="the trust region δ"),
        "kfac_damping": Domain("float", low=0.0, open_low=True),
        "total_steps": d.positive_int(),
        "num_envs": d.positive_int(),
        "unroll_length": d.positive_int(),
        "seq_len": d.positive_int(),
        "num_minibatches": d.positive_int(),
        "update_epochs": d.positive_int(),
        "model_epochs": d.count("0 = J jointly, Algorithm 1"),
        "eval_every": d.count("0 = no evaluation"),
        "num_eval_envs": d.positive_int(),
        "deterministic_eval": d.BOOL,
        "num_devices": d.count("0 = all devices"),
        "seed": d.count(),
        "num_seeds": d.positive_int(),
        "log_every": d.positive_int(),
        "out_dir": d.TEXT,
        "preset": d.choice(PRESETS),
        "checkpoint_every": d.count("0 = only the final"),
        "keep_checkpoints": d.positive_int(),
        "tensorboard": d.BOOL,
        "wandb": Domain("optional_text", note="'' = off"),
    }


DOMAINS: dict[str, Domain] = _domains()


def installed(module: str) -> bool:
    """An optional dependency is importable (checked before compiling, without importing it)."""
    return importlib.util.find_spec(module) is not None


def install_line(extra: str, package: str) -> str:
    return f"pip install '.[{extra}]' (or {package})"


def check_kfac(c: Config) -> None:
    """``optimizer=kfac`` (ACKTR): one natural-gradient step per batch of a method whose only
    parameters are the actor-critic's, with kfac-jax installed."""
    method = registry.get(c.method)
    needs = [
        (c.update_epochs == 1, f"update_epochs={c.update_epochs}: ACKTR takes one step per batch; set update_epochs=1"),
        (
            c.num_minibatches == 1,
            f"num_minibatches={c.num_minibatches}: one step on the whole batch; set num_minibatches=1",
        ),
        (c.model_epochs == 0, f"model_epochs={c.model_epochs}: set model_epochs=0"),
        (
            not method.learns_model,
            f"method={c.method!r} has parameters of its own, outside K-FAC's Fisher of the policy and value; "
            "use a method without (ppo, zero, fa)",
        ),
        (installed("kfac_jax"), "the kfac-jax package is not installed: " + install_line("kfac", "kfac-jax")),
    ]
    for holds, what in needs:
        if not holds:
            raise ConfigError(f"optimizer='kfac' (ACKTR) cannot run with {what}")


def check_env(c: Config) -> None:
    """A Playground task: one of the DM Control Suite's (named with the ones there are, or why
    a known other one cannot load), the package installed, and no Brax-only key set."""
    if not (isinstance(c.env, str) and c.env.startswith(PLAYGROUND_PREFIX)):
        return
    task = c.env.removeprefix(PLAYGROUND_PREFIX)
    if task not in PLAYGROUND_TASKS:
        raise ConfigError(
            f"env={c.env!r} is not one of MuJoCo Playground's DM Control Suite tasks, the ones that load "
            "offline (its locomotion and manipulation tasks download their assets when created); allowed: "
            + ", ".join(PLAYGROUND_PREFIX + t for t in PLAYGROUND_TASKS)
        )
    brax_only = [("backend", c.backend != "auto"), ("kinematic_reset", not c.kinematic_reset)]
    for key, given in brax_only:
        if given:
            raise ConfigError(
                f"{key}={getattr(c, key)!r} applies to Brax's tasks only; env={c.env!r} runs Playground's own "
                f"MJX environment: leave {key} out"
            )
    if not installed("mujoco_playground"):
        raise ConfigError(f"env={c.env!r} needs MuJoCo Playground: {install_line('playground', 'playground')}")


def admit_methods(names: tuple[str, ...]) -> None:
    """``method=`` admits ``names`` (``registry.register`` calls it)."""
    DOMAINS["method"] = domains.choice(names)


_FIELDS = {f.name for f in dataclasses.fields(Config)}
if not set(DOMAINS) == set(MEANINGS) == _FIELDS:  # a new key needs its domain and its meaning
    raise AssertionError(
        f"config.DOMAINS, config_docs.MEANINGS and Config differ in {sorted((set(DOMAINS) | set(MEANINGS)) ^ _FIELDS)}"
    )
_IN_SECTIONS = [key for keys in SECTIONS.values() for key in keys]
if sorted(_IN_SECTIONS) != sorted(_FIELDS):  # ... and its one section
    twice = sorted({key for key in _IN_SECTIONS if _IN_SECTIONS.count(key) > 1})
    raise AssertionError(
        f"config_docs.SECTIONS must hold every Config key once: missing {sorted(_FIELDS - set(_IN_SECTIONS))}, "
        f"unknown {sorted(set(_IN_SECTIONS) - _FIELDS)}, twice {twice}"
    )


def check_value(key: str, value: Any) -> None:
    """ConfigError (one line: key, value, what is allowed) unless ``DOMAINS[key]`` admits ``value``."""
    problem = DOMAINS[key].problem(key, value)
    if problem:
        raise ConfigError(problem)


def check_corruption(etas, sigmas) -> None:
    """ConfigError naming the first η outside [0, 1) (NaN included) or σ that is not a finite number >= 0."""
    for eta in etas:
        check_value("eta", eta)
    for sigma in sigmas:
        check_value("sigma", sigma)


def check_burst_length(mechanism: str, burst_length: float) -> None:
    """ConfigError unless L is a finite number >= 1, given (≠ 1) only with mechanism=burst."""
    check_value("burst_length", burst_length)
    if burst_length != 1.0 and mechanism != "burst":
        raise ConfigError(
            f"burst_length={burst_length:g} with mechanism={mechanism!r}: the burst length belongs to "
            "mechanism=burst; set mechanism=burst or drop burst_length"
        )


def validate(config: Config) -> None:
    """Raises ConfigError naming the first bad key: each value against its ``DOMAINS`` entry
    (in field order), then the rules between keys (sizes that must divide, combinations)."""
    c = config
    check_env(c)  # before the domain's list of every name: a Playground name gets its own message
    for f in dataclasses.fields(Config):
        check_value(f.name, getattr(c, f.name))
    check_burst_length(c.mechanism, c.burst_length)
    if c.optimizer == "kfac":
        check_kfac(c)
    if c.wandb and not installed("wandb"):
        raise ConfigError(
            f"wandb={c.wandb!r} logs to Weights & Biases, whose package is not installed: "
            f"{install_line('wandb', 'wandb')}, or leave wandb out"
        )
    if c.env == "swimmer" and c.resolved_backend == "mjx":
        raise ConfigError("backend='mjx' has no swimmer in Brax; use backend=generalized")
    if c.share_first_layer and c.model_hidden_size not in (0, c.hidden_size):
        raise ConfigError(
            f"model_hidden_size={c.model_hidden_size} with share_first_layer=True: the transition network "
            f"shares the policy's first layer of hidden_size={c.hidden_size} units; set share_first_layer=false "
            "or model_hidden_size=0"
        )
    if c.unroll_length % c.seq_len:
        raise ConfigError(
            f"seq_len={c.seq_len} does not divide unroll_length={c.unroll_length}; choose a seq_len that divides it"
        )
    if c.advantage_horizon and c.unroll_length % c.advantage_horizon:
        raise ConfigError(
            f"advantage_horizon={c.advantage_horizon} does not divide unroll_length={c.unroll_length}; "
            "choose one that divides it, or 0 for the whole rollout"
        )
    gae_window = c.advantage_horizon or c.unroll_length
    if c.recompute_advantages == "minibatch" and c.seq_len % gae_window:
        raise ConfigError(
            f"recompute_advantages='minibatch' computes GAE inside each sequence, but its window "
            f"(advantage_horizon={c.advantage_horizon}, i.e. {gae_window} steps) does not divide "
            f"seq_len={c.seq_len}; choose a seq_len that is a multiple of the window (Brax's Ant: "
            "seq_len=advantage_horizon=5), or recompute_advantages=epoch"
        )
    if c.refilter == "rollout" and c.normalize_before_update:
        raise ConfigError(
            "refilter='rollout' reads the states the rollout carried, in the rollout's normalizer units, but "
            "normalize_before_update=true moves the update to new units; set normalize_before_update=false "
            "or refilter=epoch"
        )
    if c.model_epochs:
        # Each conflict named with the value that removes it.
        conflicts = [
            (
                c.share_first_layer,
                "share_first_layer=true (a layer both phases train): set share_first_layer=false",
            ),
            (
                registry.get(c.method).trains_through_state,
                f"method={c.method!r}, whose policy loss trains its carried state",
            ),
        ]
        for conflict, what in conflicts:
            if conflict:
                raise ConfigError(
                    f"model_epochs={c.model_epochs} trains the model apart from the actor-critic and cannot be "
                    f"combined with {what}; or set model_epochs=0"
                )
    if c.num_sequences % c.num_minibatches:
        raise ConfigError(
            f"num_minibatches={c.num_minibatches} does not divide the "
            f"{c.num_sequences} sequences per update (num_envs·unroll_length/seq_len = "
            f"{c.num_envs}·{c.unroll_length}/{c.seq_len}); change num_envs, "
            "unroll_length, seq_len or num_minibatches"
        )
