"""What each configuration key means: a line of text per key, the one home of that fact.

``docs/configuration.md`` is generated from these, ``config.DOMAINS`` (what a key admits) and
the presets (``python -m bippo_jax.config_docs > docs/configuration.md``); a test fails when
the file is stale, and ``config`` refuses to import when a key has no meaning here.
"""

from __future__ import annotations

import sys
import textwrap

MEANINGS: dict[str, str] = {
    "env": (
        "task: ant, halfcheetah, hopper, walker2d, swimmer, reacher, inverted_pendulum, "
        "inverted_double_pendulum, humanoid (Brax's), or `playground:<Task>`, a MuJoCo Playground DM "
        "Control Suite task (CartpoleBalance, CheetahRun, HopperHop, WalkerWalk, ...: "
        "`pip install '.[playground]'`)"
    ),
    "backend": "Brax backend; `auto` = mjx (generalized for swimmer)",
    "episode_length": "agent steps before truncation",
    "action_repeat": "physics steps per agent step",
    "kinematic_reset": (
        "on mjx, a reset computes kinematics only (the same observations and steps as Brax's full "
        "`mjx.forward`, a smaller program); false keeps Brax's reset"
    ),
    "mechanism": (
        "`mcar`, `mar` (the paper's mechanism, conditioned on x_{t−1}, a_{t−1}), `burst` (each sensor a "
        "working/failed Markov chain, redrawn with probability 1/L each step: failures last L/(1 − η) "
        "steps on average, L = 1 is `mcar`) or `dead` (each sensor fails with probability η for a whole "
        "episode); equations in `bippo_jax/corruption.py`"
    ),
    "eta": "missing ratio η ∈ [0, 1) (for `mar`: the maximum missing probability)",
    "sigma": "noise factor σ ≥ 0; noise std = σ·0.01",
    "burst_length": (
        "L ≥ 1 of `burst`: the mean number of steps between redraws of a sensor's state; only with `mechanism=burst`"
    ),
    "method": (
        "`bi` (BI-PPO), `ppo` (oracle on clean s_t), `zero` (zero-filled x_t), and the paper's baselines "
        "`fa`, `bmi`, `ei`, `dr`, `adr` (see Methods)"
    ),
    "belief_features": "how Σ_t enters π and V: `mean`, `diag` (√diag Σ), `cholesky`",
    "predict_covariance": (
        "BI's predicted covariance: `model`, f^Σ(μ_t, a_t) as in the paper (Σ_t is not carried forward), "
        "or `linearized`, J Σ_t Jᵀ + f^Σ with J = ∂f^μ/∂μ (an extended Kalman filter's predict; beyond "
        "the paper)"
    ),
    "kalman_update": (
        "how BI's belief update is computed (same result in exact arithmetic): `whitened`, one Cholesky "
        "factor L of the observed block of Σ̃ + Σε and one triangular solve (W = L⁻¹MΣ̃, z = L⁻¹M(x − "
        "μ̃); μ = μ̃ + Wᵀz, Σ = Σ̃ − WᵀW); `joseph`, the explicit gain and the Joseph-form covariance "
        "(less sensitive to rounding in the gain; two more solves and three more D×D products); "
        "`sequential`, the observed components absorbed one at a time (D scalar updates, no "
        "factorization; exact since Σε is diagonal)"
    ),
    "min_std": "floor of the transition Cholesky diagonal (normalized units)",
    "noise_floor": (
        "floor of the observation-noise std BI-PPO's filter assumes (normalized units): Σε = "
        "diag(max(σᵢ², floor²)); 0 = the paper's Σε, under which σ = 0 observations are exact and "
        "the likelihood unbounded"
    ),
    "min_variance": (
        "floor on every eigenvalue of BI-PPO's predicted covariance (normalized units): f^Σ = GGᵀ + "
        "min_variance · I. The default 10⁻⁶ (= `min_std`²) keeps clean (σ = 0) runs from learning a Σ̃ "
        "float32 cannot condition on; 0 = only G's diagonal floored (`min_std`), which bounds no eigenvalue"
    ),
    "num_imputations": "K, imputations `bmi` draws per step (the action means are averaged)",
    "lstm_size": "LSTM units of `dr` and `adr`",
    "lstm_unroll": (
        "time steps per iteration of `dr`/`adr`'s LSTM loop in the update (`lax.scan`'s `unroll`): "
        "the same values and gradients, fewer sequential loop iterations (each one a device "
        "round trip on a GPU); 1 = a loop iteration a step"
    ),
    "hidden_size": "units of the hidden layers (of the policy's, when `value_hidden_size` is set)",
    "share_first_layer": "policy, value and transition share the first layer (paper)",
    "init_log_std": "initial log std of the `gaussian` policy",
    "policy": (
        "`gaussian`: state-independent std, actions clipped to [−1, 1] (the paper's Baselines PPO); "
        "`tanh_gaussian`: state-dependent std, tanh-squashed actions (Brax's PPO)"
    ),
    "policy_layers": "hidden layers from the state to the policy output, the first included (Brax's Ant: 4)",
    "value_layers": "hidden layers from the state to the value output (Brax's Ant: 5)",
    "value_hidden_size": "units of the value network's own layers (0 = `hidden_size`; Brax's Ant: 256)",
    "activation": "hidden-layer nonlinearity: `tanh` (paper) or `swish` (Brax)",
    "actor_critic_init": (
        "the policy's and value's kernel initializer: `orthogonal` (Baselines' PPO: gain √2, 0.01 on the "
        "policy's output, 1 on the value's) or `lecun_uniform` (Brax's networks, every layer alike); "
        "biases start at 0"
    ),
    "model_hidden_size": (
        "units of BI's transition network and EI's predictor (0 = `hidden_size`; must equal it when the "
        "first layer is shared)"
    ),
    "learning_rate": "Adam learning rate",
    "lr_schedule": (
        "`constant`, or `linear`: α = lr · (1 − u / num_updates) in update u (Baselines' ppo2 anneal on MuJoCo)"
    ),
    "adam_eps": "Adam ε",
    "max_grad_norm": (
        "gradient-norm clip, applied to J's actor-critic part and its model part separately (`inf` = "
        "none): a joint clip let the model likelihood's gradient, unbounded as σ → 0, starve the policy"
    ),
    "gamma": "discount γ",
    "gae_lambda": "GAE λ",
    "clip_eps": "PPO clip ε",
    "entropy_coef": (
        "entropy bonus c_H (Brax's Ant uses 0.01 with its tanh policy; on our clipped Gaussian it slowed "
        "Ant by a third)"
    ),
    "value_coef": "λv",
    "model_coef": "λp (weight of the model log-likelihood)",
    "reward_scaling": "rewards are multiplied by this for learning",
    "normalize_rewards": "divide rewards by the running std of the discounted return (Baselines' VecNormalize)",
    "normalize_observations": "running mean/std over observed entries only",
    "recompute_advantages": (
        "when V is recomputed with the current parameters and GAE redone: `never` (once per update on the"
        " rollout's values: Baselines, the paper), `epoch` (over the whole batch before every epoch), "
        "`minibatch` (inside each minibatch from its own forward pass, each sequence bootstrapped from "
        "the step after it, as Brax's PPO; the GAE window must divide `seq_len`); `true`/`false` read as "
        "`epoch`/`never`"
    ),
    "normalize_before_update": (
        "update the observation normalizer with the rollout before the update and re-run the batch in the"
        " new units (Brax's PPO); default: after it. On CPU Hopper it stalled the oracle at ~200 (against"
        " ~360)"
    ),
    "advantage_horizon": (
        "GAE restarts every this many rollout steps, each window bootstrapped from V of the next step, as"
        " Brax's PPO computes GAE within each 5-step unroll; 0 = one segment over the whole rollout "
        "(Baselines, the paper); must divide `unroll_length`"
    ),
    "advantage_estimator": (
        "the policy's advantage: `gae`, Â_t = δ_t + γλ(1 − done_t)Â_{t+1} (the paper); `brax`, Brax's "
        "PPO's r_t + γ(1 − term_t)v_{t+1} − V_t with v = Â + V, i.e. δ_t + γ(1 − done_t)Â_{t+1} (the "
        "first link unweighted by λ); the value targets are GAE's either way"
    ),
    "refilter": (
        "when the update recomputes the carried imputer states (BI's beliefs) with the current model: "
        "`minibatch`, each minibatch re-filters its own sequences from their stored starts; `epoch`, the "
        "whole batch once per epoch, and its minibatches read the state entering each step from that pass"
        " (ψ' of the local approximation = the epoch's starting parameters). Same filtering work, one "
        "batched pass instead of `num_minibatches` sequential ones; `rollout`, none: the update reads the "
        "states the rollout carried into each step (ψ' = the rollout's parameters; needs "
        "normalize_before_update=false); `dr`/`adr` always unroll"
    ),
    "optimizer": (
        "`adam` (PPO's), or `kfac`: ACKTR's natural-gradient step under a Kronecker-factored Fisher of the "
        "policy and value (kfac-jax; one step per batch, so update_epochs=1 and num_minibatches=1; "
        "`pip install '.[kfac]'`; see `bippo_jax/kfac.py`)"
    ),
    "kfac_kl_clip": "ACKTR's trust region δ: the step is scaled so that α²·gᵀF̂⁻¹g ≤ δ (Baselines' kfac_clip)",
    "kfac_damping": "damping added to K-FAC's curvature factors before inverting them",
    "total_steps": "env steps per seed (whole updates, at least one)",
    "num_envs": "parallel environments per seed",
    "unroll_length": "steps per env per update",
    "seq_len": "length of re-run sequences (divides unroll_length)",
    "num_minibatches": "minibatches per epoch (divides the number of sequences)",
    "update_epochs": "epochs per update",
    "model_epochs": (
        "0: every gradient step minimizes the whole J (Algorithm 1). k ≥ 1: two phases, each with its own"
        " Adam state: the actor-critic's `update_epochs` on the policy inputs the rollout computed, the "
        "model held fixed (so no re-filtering), then k epochs of the model's likelihood alone, "
        "re-filtered as `refilter` says. BI re-filters k instead of `update_epochs` times per update. "
        "Needs `share_first_layer=false` and not `dr`/`adr`. With `recompute_advantages=minibatch` the "
        "actor-critic phase bootstraps from the policy input stored after each sequence; with "
        "`normalize_before_update=true` the batch is re-filtered once, forward only, for policy inputs in"
        " the new units"
    ),
    "eval_every": (
        "updates between evaluations (0 = none): one full episode in each of num_eval_envs fresh envs, "
        "metric `eval_return`"
    ),
    "num_eval_envs": "environments per evaluation",
    "deterministic_eval": "evaluate with the policy mean (false: sample, as Brax's default)",
    "num_devices": (
        "devices the env batch is split over (data parallel; 0 = all devices JAX sees, on every host); "
        "num_envs must divide by it"
    ),
    "seed": "base PRNG seed",
    "num_seeds": "seeds trained at once with vmap",
    "log_every": "updates between progress lines",
    "out_dir": "folder for run folders",
    "preset": (
        "`auto` (gpu on a GPU, else cpu), `cpu`, `paper`, `gpu`, "
        "`brax` (the `gpu` layout with Brax's PPO loss and policy choices)"
    ),
    "checkpoint_every": (
        "updates between full-state checkpoints; the CLI runs chunks of this many updates (0 = only the "
        "final checkpoint)"
    ),
    "keep_checkpoints": "latest checkpoints kept (the best by evaluation return is kept as well)",
    "tensorboard": "also write TensorBoard event files into the run folder",
    "wandb": (
        "a Weights & Biases project to log the same scalars as TensorBoard to ('' = off; needs "
        "`pip install .[wandb]`; `WANDB_MODE=offline` logs into the run folder without a network)"
    ),
}


# The config's sections, in the order help and the docs list them: each key in exactly one
# (``config`` refuses to import otherwise). ``Config.section(name)`` gives a section's values.
SECTIONS: dict[str, tuple[str, ...]] = {
    "env": ("env", "backend", "episode_length", "action_repeat", "kinematic_reset"),
    "corruption": ("mechanism", "eta", "sigma", "burst_length"),
    "method": (
        "method",
        "belief_features",
        "predict_covariance",
        "kalman_update",
        "min_std",
        "noise_floor",
        "min_variance",
        "num_imputations",
        "lstm_size",
        "lstm_unroll",
        "model_hidden_size",
    ),
    "networks": (
        "hidden_size",
        "share_first_layer",
        "init_log_std",
        "policy",
        "policy_layers",
        "value_layers",
        "value_hidden_size",
        "activation",
        "actor_critic_init",
    ),
    "ppo": (
        "learning_rate",
        "lr_schedule",
        "adam_eps",
        "max_grad_norm",
        "gamma",
        "gae_lambda",
        "clip_eps",
        "entropy_coef",
        "value_coef",
        "model_coef",
        "reward_scaling",
        "normalize_rewards",
        "normalize_observations",
        "recompute_advantages",
        "normalize_before_update",
        "advantage_horizon",
        "advantage_estimator",
        "refilter",
        "optimizer",
        "kfac_kl_clip",
        "kfac_damping",
    ),
    "schedule": (
        "total_steps",
        "num_envs",
        "unroll_length",
        "seq_len",
        "num_minibatches",
        "update_epochs",
        "model_epochs",
    ),
    "evaluation": ("eval_every", "num_eval_envs", "deterministic_eval"),
    "run": (
        "num_devices",
        "seed",
        "num_seeds",
        "log_every",
        "out_dir",
        "preset",
        "checkpoint_every",
        "keep_checkpoints",
        "tensorboard",
        "wandb",
    ),
}
SECTION_TITLES = {
    "env": "Environment",
    "corruption": "Corruption (x = (s + ε) ⊙ w, √Σε = σ·0.01·I)",
    "method": "Method and its options",
    "networks": "Networks (policy and value)",
    "ppo": "PPO objective and update",
    "schedule": "Layout and schedule",
    "evaluation": "Evaluation during training",
    "run": "Run, devices, checkpoints and logs",
}


INTRO = """# Configuration

Every field of `bippo_jax.config.Config` is a `key=value` on the command line (and a key of
`make_config`). The dataclass defaults are the `cpu` preset; `paper` is the paper's PPO
setup (Baselines ppo2: 2048 steps per update, 32 minibatches, 10 epochs, lr annealed
linearly to 0, 2M steps, reward normalization, gradient clipping at 0.5, the MAR mechanism);
`gpu` mirrors Brax's published Ant sample layout (4096 envs, 327,680 steps per update, 32
minibatches, 4 epochs, γ = 0.97, reward scaling 10, GAE within 5-step windows, no gradient
clipping) and Brax's Ant network shapes (policy 4×32, value 5×256, swish), with no entropy
bonus and a quieter initial policy (σ₀ = e⁻¹). `preset=auto` (the command line's default)
is `gpu` on a GPU and `cpu` elsewhere. `brax` is the `gpu` layout with the rest of Brax's
PPO (its loss, advantage, tanh policy, normalizer order, initializer): its column shows
only where it differs from `gpu`; under it our loss equals Brax's own `compute_ppo_loss`
(`tests/test_brax_reference.py`). Empty cells keep the default. The `gpu` preset was
tuned on Ant only: on another task it is a starting point, not a tuned setting.

"Admits" is the key's declared domain (`config.DOMAINS`): any other value is refused before
compiling, with a message naming the key. `resume=RUN_DIR` (command line only, not a config
key) continues a run from its latest checkpoint.

This page is generated: `python -m bippo_jax.config_docs > docs/configuration.md`.
"""


def _cell(value) -> str:
    return str(value).replace("|", "\\|")


def preset_cell(preset: str, key: str) -> str:
    """The preset's value where it differs from the dataclass default ('' otherwise), with
    the values it sets for one method only."""
    from bippo_jax.config import _PRESET_METHOD_VALUES, _PRESET_VALUES, Config

    parts = []
    value = _PRESET_VALUES[preset].get(key, getattr(Config, key))
    if value != getattr(Config, key):
        parts.append(_cell(value))
    for method, values in _PRESET_METHOD_VALUES.get(preset, {}).items():
        if key in values:
            parts.append(f"{_cell(values[key])} for `{method}`")
    return ", ".join(parts)


def _differs_from_gpu(preset: str, key: str) -> bool:
    """True where ``preset`` (built on ``gpu``) sets ``key`` otherwise than ``gpu`` does."""
    from bippo_jax.config import _PRESET_VALUES, Config

    default = getattr(Config, key)
    return _PRESET_VALUES[preset].get(key, default) != _PRESET_VALUES["gpu"].get(key, default)


def markdown() -> str:
    """docs/configuration.md: the intro, then per section a table with one row per key."""
    from bippo_jax.config import DOMAINS, Config

    lines = [INTRO]
    for section, keys in SECTIONS.items():
        lines += [
            f"## {SECTION_TITLES[section]}",
            "",
            "| key | default (`cpu`) | `paper` | `gpu` | `brax` | admits | meaning |",
            "|---|---|---|---|---|---|---|",
        ]
        for key in keys:
            brax = preset_cell("brax", key) if _differs_from_gpu("brax", key) else ""
            cells = [f"`{key}`", _cell(getattr(Config, key)), preset_cell("paper", key), preset_cell("gpu", key), brax]
            cells += [_cell(DOMAINS[key].describe()), MEANINGS[key]]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def help_text() -> str:
    """The command line's key listing: per section, each key with its default and meaning."""
    from bippo_jax.config import Config

    lines = ["keys (default = the cpu preset; docs/configuration.md has each preset's values):"]
    for section, keys in SECTIONS.items():
        lines.append(f"\n{SECTION_TITLES[section]}:")
        for key in keys:
            lines.append(f"  {key}={getattr(Config, key)}")
            lines += textwrap.wrap(MEANINGS[key], width=96, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)


if __name__ == "__main__":
    sys.stdout.write(markdown())
