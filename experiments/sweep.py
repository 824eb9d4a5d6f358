"""The paper's experiments: the robustness sweep (Fig. 2, Fig. B1), Table 1, execution time.

    python -m experiments.sweep --tasks ant,halfcheetah,hopper --seeds 5 --out /tmp/sweep --archive /tmp/sweep.tar.gz
    python -m experiments.sweep --tiny --out /tmp/sweep_tiny       # the CPU check: tiny sizes
    python -m experiments.sweep --out /tmp/sweep --report          # redraw figures and tables only

For every (task, method), **one compiled program** trains and evaluates all of its runs at
once: ``bippo_jax.evaluate.make_protocol`` vmapped over (η, σ, seed) — by default
η ∈ {0, .1, .2, .3} × σ ∈ {0.1, 1} × 3 seeds under the paper's MAR mechanism, 2M env steps
per run. Table 1's methods ``bi`` and ``ei`` also run the clean setting (η = 0, σ = 0) in
the same program; the oracle ``ppo`` sees clean observations whatever the setting, so it
runs the clean setting only. The paper's protocol is the default: evaluate every
``eval_every`` updates, keep the best parameters, execute them for 10 deterministic episodes.

Run layout (``--layout paper``, the default): the paper's sample efficiency. The ``paper``
preset's PPO (γ 0.99, λ 0.95, clip 0.2, Adam 3e-4 annealed linearly to 0 (``lr_schedule``),
ε 1e-5, no entropy bonus, observation and reward normalization, gradient clipping 0.5 (per
part of J), 2×64 tanh networks sharing the first layer, 1000-step episodes) with 2,048
samples per update in 32 minibatches of 64 steps and 10 epochs: 976 updates and 312,320
gradient steps in 2M env steps, as Baselines' ppo2 takes. The samples come from 64 envs ×
32 steps (Baselines: 1 × 2,048) so that a GPU takes 32 sequential env steps per update;
GAE is cut every 32 steps and bootstrapped from V (``results/paper_layout_cpu_hopper/``:
on the CPU the Hopper oracle peaked as at 8 × 256 in 4 of 5 seeds). Every method's
carried state is re-filtered once per epoch with that epoch's parameters
(``refilter=epoch``; DR and ADR unroll their LSTM per minibatch, with no loop inside a
32-step sequence on a GPU: ``lstm_unroll=32``, the same values, ``BACKEND_OVERRIDES``). An evaluation of 10
episodes every 61 updates (16 in a run).

``--layout gpu`` is the earlier layout that kept the grid's sequential steps few: 256 envs ×
32 steps = 8,192 steps per update, 8 minibatches of 64 sequences of 16 steps, 4 epochs,
constant lr (244 updates, 7,808 gradient steps in 2M env steps: 40× fewer than the paper's),
an evaluation of 16 episodes every 20 updates. Its results (``results/sweep_hopper_h100_v2/``
and the other ``sweep_*`` folders of 2026-12-15 to 12-22) are far from converged.
The layout is set by the sequential steps a run takes, which bound its wall time on a GPU
(below).

Each (task, method) is a worker process (``experiments.workers``): all compile at once
(CPU work) and then share the GPU. On an H200 (2026-12-15) these programs were bound by
the latency of their sequential steps, not by the GPU's throughput: the oracle's single
run of 1M Hopper steps took 205 s alone. So by default the programs run concurrently,
and their steps/s and execution times are those of a shared device; ``--exclusive`` runs
them one at a time (``--priority``, default ``bi``, first once compiled) for unshared
timings; ``--exclusive-timing`` trains them concurrently (steps/s of a shared device) and
times each one's execution alone, once no program is training any more. On an H100
(2026-12-16) a chunk of 27 BI runs took 2.5× the time of one of 3 oracle runs: more runs
in a program cost little extra wall time. Programs side by side take turns on the device
rather than overlap (H200, 2026-12-24, ``results/paper_layout_grid_hopper/``: Hopper's oracle
took 26.5 s a chunk alone and ~160 s beside four other programs), so without CUDA's
Multi-Process Service a grid costs about the sum of its programs' times alone; under it
(``experiments/gpu_call.sh`` starts it) three of Hopper's programs trained side by side at
~1.15x the time of one alone (``results/mps_h200_hopper/``).
MJX's line search computes all 50 of its iterations under ``vmap``; ``bippo_jax.mjx_linesearch``
stops it with the batch's last search, which is faster on the CPU (``results/mjx_linesearch_cpu/``)
but not on the GPU, where that latency lies elsewhere (``results/mjx_linesearch_h200/``).
A program's result is written as soon as its grid is done, before its timings.

A grid longer than one GPU job (10 minutes): ``--state DIR --pause-after S`` saves each
program's whole state after every chunk of ``eval_every`` updates (``experiments.resumable``)
and, after S seconds, starts no chunk it would not finish; the same command again resumes
the paused programs and takes the finished ones' results from DIR. On the device, DIR under
an ignored path of the checkout (or /tmp) survives between calls while the machine stays warm:

    python -m experiments.sweep --tasks hopper --methods bi --state /tmp/sweep_state --pause-after 480 \
        --timeout 560 --out /tmp/sweep --archive $OUT_DIR/sweep.tar.gz        # as often as it takes

``run_s`` is then the device time of all calls together; ``compile_s`` the last call's.
Writes into ``--out``: ``<task>_<method>.json`` per program (rows, curves, timings, config),
then ``runs.csv``, ``curves.csv.gz``, ``execution.csv``, ``summary.json`` and, through
``experiments.report``, the figures, ``table1.md`` and ``report.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable

import numpy as np

from experiments import workers

TASKS = (
    "halfcheetah",
    "hopper",
    "walker2d",
    "ant",
    "swimmer",
    "reacher",
    "inverted_double_pendulum",
    "inverted_pendulum",
)  # the paper's eight
FIGURE_METHODS = ("fa", "bmi", "ei", "dr", "adr", "bi")  # Fig. 2's methods, in its order
CLEAN_RUN_METHODS = ("bi", "ei", "ppo")  # the methods with a clean run, for Table 1 (ACKTR runs as ppo, optimizer=kfac)
CLEAN = (0.0, 0.0)  # η, σ of "complete and clean observations"
# Every this many updates a run's training episode return goes into ``train_curves``: the
# curve Baselines' logs give (Table 1's steps to the threshold at 16k-step resolution, not
# the evaluations' 125k).
TRAIN_CURVE_EVERY = 8
LAYOUTS = {
    # The paper's sample efficiency (Baselines' ppo2 on MuJoCo): 2,048 samples per update in
    # 32 minibatches of 64 steps, 10 epochs, lr 3e-4 annealed linearly to 0, so 976 updates and
    # 312,320 gradient steps in 2M env steps. The 2,048 samples come from 64 envs × 32 steps
    # (Baselines: 1 env × 2,048) so that a GPU takes 32 sequential env steps per update, not
    # 2,048; GAE is then truncated every 32 steps and bootstrapped from V there. Beliefs are
    # re-filtered once per epoch (Algorithm 1, lines 12-17, with the epoch's parameters).
    "paper": dict(
        preset="paper",
        total_steps=2_000_000,
        num_envs=64,
        unroll_length=32,
        seq_len=32,
        num_minibatches=32,
        update_epochs=10,
        lr_schedule="linear",
        refilter="epoch",
        eval_every=61,
        num_eval_envs=10,
    ),
    "gpu": dict(
        preset="paper",
        lr_schedule="constant",  # the preset's before 2026-12-23
        total_steps=2_000_000,
        num_envs=256,
        unroll_length=32,
        seq_len=16,
        num_minibatches=8,
        update_epochs=4,
        eval_every=20,
        num_eval_envs=16,
    ),
    # The CPU check: the same program at toy sizes (learns nothing; shows that it runs).
    "tiny": dict(
        preset="paper",
        total_steps=2_048,
        episode_length=50,
        num_envs=8,
        unroll_length=32,
        seq_len=16,
        num_minibatches=2,
        update_epochs=2,
        eval_every=3,
        num_eval_envs=4,
    ),
}


# Settings a layout takes on one backend only. They change a program's speed, never its
# values, so a program's identity (`--state`) leaves them out and a state saved on a GPU
# resumes on a CPU. DR/ADR's LSTM over each 32-step sequence without a loop (the same values
# and gradients, tests/test_replay.py): 0.863 instead of 1.224 s an update on an H200
# (results/dr_lstm_unroll_h200/), while on the CPU the unrolled program is the slower one
# (Hopper's DR: 3.32 s an update unrolled against 0.77 s looped, results/dr_heads_after_scan_cpu/;
# IDP's DR, 5 runs: 12.2 s unrolled beside another program, 1.96 s looped alone).
BACKEND_OVERRIDES = {"paper": {"gpu": dict(lstm_unroll=32)}}


def backend_overrides(layout: str, overrides: dict) -> dict:
    """{backend: {key: value}}: the layout's per-backend settings that ``overrides`` (with
    its ``--set``) leaves to it."""
    per_backend = BACKEND_OVERRIDES.get(layout, {})
    kept = {backend: {k: v for k, v in keys.items() if k not in overrides} for backend, keys in per_backend.items()}
    return {backend: keys for backend, keys in kept.items() if keys}


def on_backend(overrides: dict, per_backend: dict, backend: str) -> dict:
    """``overrides`` with ``backend``'s settings from ``per_backend`` (``backend_overrides``)."""
    return {**overrides, **per_backend.get(backend, {})}


# Per-task changes to a layout, each found on the CPU before the task's GPU grid and applied
# to every method alike (the orderings compare methods under one setup); ``--set`` overrides
# them. Swimmer: at the layout's lr 3e-4 every method's evaluations peaked at the first one
# and fell (the oracle 31.8 → −20.8 by 819,200 steps); at 1e-4 they rise steadily for BI, EI
# and the oracle alike (results/sweep_cpu_swimmer_lr1e-4/, 2026-12-21).
# Reacher: Gym's Reacher-v2, the paper's task, ends an episode after 50 steps (its
# TimeLimit), Brax's after episode_length; Table 1's −7 is a 50-step return, so the paper
# layout runs Reacher's 50-step episodes (the reward, −‖fingertip − target‖ − ‖a‖², is Gym's).
TASK_OVERRIDES = {
    "paper": {"reacher": dict(episode_length=50)},
    "gpu": {"swimmer": dict(learning_rate=1e-4)},
}


def settings_for(method: str, etas: list[float], sigmas: list[float], clean: bool) -> list[tuple[float, float]]:
    """The (η, σ) a method runs: the grid, plus the clean setting for Table 1's methods;
    the oracle only the clean setting (it never sees the corruption)."""
    if method == "ppo":
        return [CLEAN]
    grid = list(itertools.product(etas, sigmas))
    if clean and method in CLEAN_RUN_METHODS and CLEAN not in grid:
        grid.append(CLEAN)
    return grid


def program_overrides(
    layout: str, task: str, method: str, steps: int | None, extra: dict, mechanism: str = "mar"
) -> dict:
    """A program's config overrides: the layout, its task's changes, the training mechanism
    (the paper's MAR unless told), then ``--steps`` and ``--set``."""
    overrides = {**LAYOUTS[layout], **TASK_OVERRIDES.get(layout, {}).get(task, {})}
    overrides.update(env=task, method=method, mechanism=mechanism)
    if steps is not None:
        overrides["total_steps"] = steps
    return {**overrides, **extra}


def grid_inputs(base_seed: int, settings: list[tuple[float, float]], num_seeds: int):
    """A program's runs [(η, σ, seed)], setting-major, and its vmapped arguments (keys, etas, sigmas).

    Seeds run from ``base_seed`` (the config's ``seed``) to ``base_seed + num_seeds - 1``, and the
    rows carry those numbers: ``--set seed=5 --seeds 5`` adds seeds 5–9 to a program of 0–4
    without repeating one (``experiments.compare`` pools such programs).
    """
    import jax
    import jax.numpy as jnp

    grid = [(eta, sigma, base_seed + seed) for (eta, sigma) in settings for seed in range(num_seeds)]
    keys = jnp.stack([jax.random.PRNGKey(seed) for _, _, seed in grid])
    etas = jnp.asarray([g[0] for g in grid], jnp.float32)
    sigmas = jnp.asarray([g[1] for g in grid], jnp.float32)
    return grid, (keys, etas, sigmas)


def run_program(
    name: str,
    overrides: dict,
    settings: list[tuple[float, float]],
    num_seeds: int,
    num_episodes: int,
    save: Callable[[dict, dict | None], None],
    turn=contextlib.nullcontext,
    state_dir: str | None = None,
    deadline: float | None = None,
    timing_turn=None,
    trained: Callable[[], None] = lambda: None,
    sampled_episodes: int = 0,
    test_settings: tuple = (),
    select_by: str = "evaluation",
    per_backend: dict | None = None,
) -> bool:
    """Trains and evaluates one (task, method) grid, one chunk of ``eval_every`` updates at a
    time (``experiments.resumable``); ``turn()`` wraps the device work, ``timing_turn()``
    (default ``turn``) the execution-time measurement, and ``trained()`` is called once the
    training has finished or paused. ``save(result, trace)``
    is called as soon as the grid is done (the result without timings), then again with the
    execution time and the BI episode trace, so a time limit that cuts the second phase keeps
    the first. With ``state_dir`` the grid's state is saved after every chunk and resumed
    from; past ``deadline`` (a ``time.time()``) no chunk is started. With ``sampled_episodes``
    the best parameters are also executed that many episodes with sampled actions, and each
    row gains their summary as ``sampled_*`` columns. With ``test_settings``
    (``evaluate.TestSetting``s) they are also executed under each, one ``tests`` row per run
    and setting. ``per_backend`` (``backend_overrides``) adds the settings of the backend it
    runs on to ``overrides``; the grid's identity is ``overrides`` alone. Returns False if it
    paused before the end."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bippo_jax.config import make_config
    from bippo_jax.evaluate import make_protocol, record_episode, summarize, time_execution
    from experiments import resumable

    config = make_config(on_backend(overrides, per_backend or {}, jax.default_backend()))
    protocol = make_protocol(
        config, num_episodes, sampled_episodes=sampled_episodes, test_settings=test_settings, select_by=select_by
    )
    grid, (keys, etas, sigmas) = grid_inputs(config.seed, settings, num_seeds)
    identity = dict(name=name, overrides=overrides, settings=settings, num_seeds=num_seeds, num_episodes=num_episodes)
    if sampled_episodes:  # only then, so that states saved before the option still resume
        identity["sampled_episodes"] = sampled_episodes
    if test_settings:  # the same
        identity["tests"] = [list(t) for t in test_settings]
    if select_by != "evaluation":  # the same
        identity["select_by"] = select_by
    outcome = resumable.run_grid(
        protocol,
        keys,
        etas,
        sigmas,
        state_dir=state_dir,
        identity=identity,
        deadline=deadline,
        turn=turn,
        log=lambda message: print(f"[{name}] {message}", flush=True),
    )
    trained()
    if outcome.result is None:
        return False
    result, compile_s, run_s = outcome.result, outcome.compile_s, outcome.run_s
    steps_per_run = config.num_updates * config.steps_per_update
    print(f"[{name}] trained and evaluated in {run_s:.1f} s", flush=True)

    rows, curves, train_curves, tests = [], [], [], []
    train_returns, episodes_ended = (np.asarray(result.metrics[k]) for k in ("episode_return", "episodes"))
    for i, (eta, sigma, seed) in enumerate(grid):
        episodes = jax.tree.map(lambda x, i=i: x[i], result.episodes)
        row = dict(task=config.env, method=config.method, eta=eta, sigma=sigma, seed=seed)
        row.update(
            best_eval_reward=float(result.best.eval_return[i]),
            best_steps=int(result.best.update[i]) * config.steps_per_update,
            final_eval_reward=float(result.eval_returns[i, -1]),
            **summarize(episodes),
            steps_per_s_per_run=steps_per_run / run_s,
        )
        if result.sampled_episodes is not None:
            sampled = jax.tree.map(lambda x, i=i: x[i], result.sampled_episodes)
            row.update({f"sampled_{k}": v for k, v in summarize(sampled).items()})
        row["finite"] = run_is_finite(result.eval_returns[i], row)
        if not row["finite"]:
            print(f"[{name}] WARNING: η={eta:g} σ={sigma:g} seed {seed}: a non-finite result ({row})", flush=True)
        rows.append(row)
        for test, tested in zip(test_settings, result.tests, strict=True):
            tests.append(
                dict(task=config.env, method=config.method, eta=eta, sigma=sigma, seed=seed)
                | dict(train_mechanism=config.mechanism, test_mechanism=test.mechanism)
                | dict(train_burst_length=config.burst_length if config.mechanism == "burst" else None)
                | dict(test_eta=eta if test.eta is None else test.eta)
                | dict(test_sigma=sigma if test.sigma is None else test.sigma)
                | dict(test_burst_length=test.burst_length)
                | summarize(jax.tree.map(lambda x, i=i: x[i], tested))
            )
        for update, reward in zip(result.eval_updates[i], result.eval_returns[i], strict=True):
            curves.append(
                dict(task=config.env, method=config.method, eta=eta, sigma=sigma, seed=seed)
                | dict(env_steps=int(update) * config.steps_per_update, eval_reward=float(reward))
            )
        for env_steps, train_return in training_curve(train_returns[i], episodes_ended[i], config.steps_per_update):
            train_curves.append(
                dict(task=config.env, method=config.method, eta=eta, sigma=sigma, seed=seed)
                | dict(env_steps=env_steps, train_return=train_return)
            )
    # Execution time and the episode plot: the hardest setting's first seed, best parameters.
    shown = max(range(len(grid)), key=lambda i: (grid[i][0], grid[i][1], -grid[i][2]))
    out = dict(
        name=name,
        task=config.env,
        method=config.method,
        config=config.to_dict(),
        num_runs=len(grid),
        steps_per_run=steps_per_run,
        compile_s=compile_s,
        run_s=run_s,
        steps_per_s_total=len(grid) * steps_per_run / run_s,
        execution=dict(task=config.env, method=config.method, eta=grid[shown][0], sigma=grid[shown][1]),
        trace_setting=dict(eta=grid[shown][0], sigma=grid[shown][1], seed=grid[shown][2]),
        rows=rows,
        curves=curves,
        train_curves=train_curves,
        tests=tests,
    )
    save(out, None)

    best = jax.tree.map(lambda x: jnp.asarray(x[shown]), result.best)
    setting = jax.tree.map(lambda x: jnp.asarray(x[shown]), result.state.setting)
    key = jax.random.PRNGKey(config.seed)
    timing = time_execution(
        protocol.env,
        protocol.agent,
        best.params,
        best.norm,
        setting,
        key,
        config.episode_length,
        turn=timing_turn or turn,
    )
    out["execution"].update(timing)
    trace = record_episode(  # the episode time_execution ran: its program is compiled already
        protocol.env, protocol.agent, best.params, best.norm, setting, key, config.episode_length
    )
    save(out, {f: np.asarray(getattr(trace, f)) for f in trace._fields if f != "inputs"})
    return True


def training_curve(returns, episodes_ended, steps_per_update: int, every: int = TRAIN_CURVE_EVERY):
    """[(env_steps, return)] every ``every`` updates from one run's per-update training
    metrics: ``returns`` (the last finished episode's return, carried) and ``episodes_ended``
    (episodes finished in that update). Updates before any episode has ended carry the
    initial 0, not a return, and are left out."""
    finished = np.cumsum(np.asarray(episodes_ended)) > 0
    return [
        (update * steps_per_update, float(returns[update - 1]))
        for update in range(every, len(returns) + 1, every)
        if finished[update - 1]
    ]


def run_is_finite(eval_returns, row: dict) -> bool:
    """Whether a run's evaluations and executed episodes are all finite numbers: the reward
    and imputation MSE always, the belief's NLL (mean, median) where it has a belief. A
    method without one reports NaN calibration columns as "not measured", and its coverage
    is NaN too, while a belief's coverage (a fraction of components) is always a number.
    Steps whose belief has no density are left out of the NLL and counted in
    ``belief_nll_invalid``; the NLL is NaN, and the run not finite, only if no step had one.
    The same holds for the ``sampled_*`` columns of the sampled-action episodes, where the
    row has them."""
    import numpy as np

    keys = ["reward_mean", "imputation_mse_mean"]
    if not np.isnan(row["belief_coverage"]):
        keys += ["belief_nll", "belief_nll_median", "belief_coverage", "belief_nll_invalid"]
    keys += [f"sampled_{k}" for k in keys if f"sampled_{k}" in row]
    return bool(np.all(np.isfinite(eval_returns)) and all(np.isfinite(row[k]) for k in keys))


PAUSED = 3  # a worker's exit status when it paused before its deadline (its state is saved)
RESULT_FILES = ("{}.json", "{}_episode.npz")  # what a finished program leaves in --out


def worker(args: argparse.Namespace) -> None:
    import numpy as np

    from bippo_jax.evaluate import TestSetting

    spec = json.loads(args.spec)
    name = spec["name"]

    def save(result: dict, trace: dict | None) -> None:
        if trace is not None and not np.all(np.isnan(trace["belief_mean"])):  # the plot shows beliefs only
            np.savez_compressed(os.path.join(args.out, f"{name}_episode.npz"), **trace)
        path = os.path.join(args.out, f"{name}.json")
        with open(path + ".tmp", "w") as f:
            json.dump(result, f, indent=2)
        os.replace(path + ".tmp", path)

    timing_turn, trained = None, lambda: None
    if args.exclusive:
        priority = [p for p in args.priority.split(",") if p]
        turn = lambda: workers.device_turn(name, priority, args.scratch)  # noqa: E731
    else:
        turn = contextlib.nullcontext
        if args.exclusive_timing:
            timing_turn = lambda: workers.quiet_device(args.scratch)  # noqa: E731
            trained = lambda: workers.done_training(name, args.scratch)  # noqa: E731
    state_dir = os.path.join(args.state, name) if args.state else None
    try:
        finished = run_program(
            name,
            spec["overrides"],
            [tuple(s) for s in spec["settings"]],
            spec["num_seeds"],
            spec["num_episodes"],
            save,
            turn=turn,
            state_dir=state_dir,
            deadline=args.deadline,
            timing_turn=timing_turn,
            trained=trained,
            sampled_episodes=spec.get("sampled_episodes", 0),
            test_settings=tuple(TestSetting(*t) for t in spec.get("tests", [])),
            select_by=spec.get("select_by", "evaluation"),
            per_backend=spec.get("per_backend"),
        )
    finally:  # a worker that failed must not keep the others' timings waiting
        trained()
    if not finished:
        sys.exit(PAUSED)
    if state_dir:  # a later call of the same sweep takes these instead of running the program again
        copy_results(name, args.out, state_dir)
        with open(os.path.join(state_dir, "done.json"), "w") as f:
            json.dump(spec, f, indent=2)


def finished_earlier(state: str | None, spec: dict, out: str) -> bool:
    """With ``--state``: if an earlier call finished this very program, copy its results into
    ``out`` and say so."""
    if not state:
        return False
    folder = os.path.join(state, spec["name"])
    try:
        with open(os.path.join(folder, "done.json")) as f:
            done = json.load(f)
    except FileNotFoundError:
        return False
    if json.dumps(done, sort_keys=True) != json.dumps(spec, sort_keys=True):
        return False
    copy_results(spec["name"], folder, out)
    return True


def copy_results(name: str, source: str, target: str) -> None:
    """Copies the ``RESULT_FILES`` a finished program ``name`` left in ``source`` to ``target``."""
    for pattern in RESULT_FILES:
        path = os.path.join(source, pattern.format(name))
        if os.path.exists(path):
            shutil.copy(path, os.path.join(target, pattern.format(name)))


def parse_list(text: str, kind=float) -> list:
    return [kind(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="ant,halfcheetah,hopper", help=f"comma-separated, of {', '.join(TASKS)}")
    parser.add_argument("--methods", default=",".join(FIGURE_METHODS + ("ppo",)))
    parser.add_argument(
        "--only",
        help="comma-separated programs <task>_<method> of the --tasks × --methods grid to run, the rest left out "
        "(e.g. --tasks ant,halfcheetah --methods bmi,bi --only ant_bmi,halfcheetah_bi: one task's last method "
        "beside the next task's first, sharing the device)",
    )
    parser.add_argument("--etas", default="0,0.1,0.2,0.3")
    parser.add_argument("--sigmas", default="0.1,1")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=None, help="env steps per run (default: the layout's, 2M)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes the best parameters are executed for")
    parser.add_argument(
        "--select-by",
        choices=("evaluation", "training", "update"),
        default="evaluation",
        help="score each chunk's parameters by evaluation episodes (default) or by the mean of its updates' "
        "training returns, or keep every update's parameters that score the best training return so far "
        "(update: the paper's model selection by training performance, a model every 2,048 steps); with "
        "training or update no evaluation episodes run during training (curves.csv.gz then holds the chunks' scores)",
    )
    parser.add_argument(
        "--sampled-episodes",
        type=int,
        default=0,
        help="also execute the best parameters this many episodes with sampled actions (sampled_* columns, "
        "figB1_sampled_<task>.png): imputation on the states training visits (default 0: none)",
    )
    parser.add_argument(
        "--mechanism",
        default="mar",
        help="the training mechanism: mar (the paper's, default), mcar, burst (with --set burst_length=L) or dead",
    )
    parser.add_argument(
        "--test",
        action="append",
        default=[],
        metavar="MECHANISM:ETAS[:LENGTHS]",
        help="also execute the best parameters under these settings (each run's own σ), e.g. "
        "--test burst:0.3:1,5,20,100 --test dead:0.1,0.3 (mechanism × η × burst lengths); rows in tests.csv, "
        "figure mismatch_<task>.png",
    )
    parser.add_argument("--no-clean", action="store_true", help="skip the clean setting (Table 1)")
    parser.add_argument("--layout", choices=sorted(LAYOUTS), default="paper")
    parser.add_argument("--tiny", action="store_true", help="--layout tiny --tasks inverted_pendulum --seeds 1")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, all runs")
    parser.add_argument(
        "--exclusive",
        action="store_true",
        help="run the programs on the device one at a time (unshared timings; default: concurrently)",
    )
    parser.add_argument(
        "--exclusive-timing",
        action="store_true",
        help="train concurrently, but time each program's execution alone, once no program is training",
    )
    parser.add_argument("--priority", default="bi", help="with --exclusive: methods that go first once compiled")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds before unfinished workers are killed")
    parser.add_argument(
        "--state",
        help="folder for each program's state, saved after every chunk of eval_every updates; "
        "the same command with the same --state resumes unfinished programs and skips finished ones",
    )
    parser.add_argument(
        "--pause-after",
        type=float,
        help="with --state: seconds after which no program starts a chunk it would not finish (it pauses)",
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--archive", help="also write --out as this .tar.gz (the device returns at most 8 files)")
    parser.add_argument("--report", action="store_true", help="only redraw the report from --out's results")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--spec", help=argparse.SUPPRESS)
    parser.add_argument("--scratch", help=argparse.SUPPRESS)
    parser.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args)
        return
    from experiments import report

    if args.report:
        report.write_all(args.out)
        return
    if args.tiny:
        args.layout, args.tasks, args.seeds = "tiny", "inverted_pendulum", 1
    if args.exclusive and args.exclusive_timing:
        parser.error("--exclusive already times every program alone: drop --exclusive-timing")
    if args.pause_after is not None and (not args.state or args.pause_after <= 0):
        parser.error("--pause-after needs --state (where the paused programs' state goes) and a positive value")
    specs = plan(parser, args)
    os.makedirs(args.out, exist_ok=True)
    for spec in specs:  # an earlier call's result into the same folder must not pass for this one's
        for pattern in RESULT_FILES:
            path = os.path.join(args.out, pattern.format(spec["name"]))
            if os.path.exists(path):
                os.remove(path)
    pending = [s for s in specs if not finished_earlier(args.state, s, args.out)]
    for spec in specs:
        if spec not in pending:
            print(f"[{spec['name']}] finished in an earlier call: its results come from {args.state}", flush=True)
    deadline = None if args.pause_after is None else time.time() + args.pause_after
    # Workers share the GPU: none may take most of its memory up front.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    scratch = tempfile.mkdtemp(prefix="sweep-")
    if args.exclusive_timing:
        workers.mark_training([s["name"] for s in pending], scratch)
    pin_commit()
    started = time.perf_counter()
    commands = {
        s["name"]: ["experiments.sweep", "--out", args.out, "--worker", s["name"], "--spec", json.dumps(s)]
        + ["--priority", ",".join(f"{t}_{m}" for t in parse_list(args.tasks, str) for m in args.priority.split(","))]
        + ["--scratch", scratch]
        + (["--exclusive"] if args.exclusive else [])
        + (["--exclusive-timing"] if args.exclusive_timing else [])
        + (["--state", args.state] if args.state else [])
        + (["--deadline", repr(deadline)] if deadline is not None else [])
        for s in pending
    }
    status = workers.run_workers(commands, args.out, args.timeout)
    write_summary(args, specs, status, time.perf_counter() - started)
    try:
        report.write_all(args.out)
    finally:  # what the workers wrote comes back even if the report fails
        if args.archive:
            workers.archive(args.out, args.archive)
    with open(os.path.join(args.out, "table.txt")) as f:
        print("\n" + f.read())


def plan(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[dict]:
    """One spec per (task, method); every config is validated here, before any worker compiles."""
    from bippo_jax.config import METHOD_NAMES, ConfigError, make_config, parse_overrides

    tasks, methods = parse_list(args.tasks, str), parse_list(args.methods, str)
    for task in tasks:
        if task not in TASKS:
            parser.error(f"--tasks {task!r}: not one of the paper's tasks {', '.join(TASKS)}")
    for method in methods:
        if method not in METHOD_NAMES:
            parser.error(f"--methods {method!r}: allowed {', '.join(METHOD_NAMES)}")
    try:
        etas, sigmas = parse_list(args.etas), parse_list(args.sigmas)
    except ValueError as e:
        parser.error(f"--etas/--sigmas: {e}")
    if args.seeds <= 0 or args.episodes <= 0:
        parser.error("--seeds and --episodes must be positive")
    if args.sampled_episodes < 0:
        parser.error(f"--sampled-episodes {args.sampled_episodes}: must be >= 0 (0: none)")
    pairs = list(itertools.product(tasks, methods))
    if args.only is not None:
        only, names = parse_list(args.only, str), [f"{task}_{method}" for task, method in pairs]
        unknown = [name for name in only if name not in names]
        if unknown or not only:
            parser.error(f"--only {args.only!r}: {unknown or 'empty'} not in the grid's programs {', '.join(names)}")
        pairs = [pair for pair, name in zip(pairs, names, strict=True) if name in only]
    extra = parse_overrides(args.set)
    try:
        tests = parse_tests(args.test)
    except ConfigError as e:
        parser.error(f"--test: {e}")
    specs = []
    for task, method in pairs:
        overrides = program_overrides(args.layout, task, method, args.steps, extra, args.mechanism)
        settings = settings_for(method, etas, sigmas, clean=not args.no_clean)
        try:
            for eta, sigma in settings:
                make_config({**overrides, "eta": eta, "sigma": sigma})
        except ConfigError as e:
            parser.error(f"{task} {method}: {e}")
        specs.append(
            dict(
                name=f"{task}_{method}",
                overrides=overrides,
                settings=settings,
                num_seeds=args.seeds,
                num_episodes=args.episodes,
            )
            | ({"sampled_episodes": args.sampled_episodes} if args.sampled_episodes else {})
            | ({"tests": [list(t) for t in tests]} if tests else {})
            | ({"select_by": args.select_by} if args.select_by != "evaluation" else {})
            | ({"per_backend": per_backend} if (per_backend := backend_overrides(args.layout, overrides)) else {})
        )
    return specs


def parse_tests(specs: list[str]) -> list:
    """``--test MECHANISM:ETAS[:LENGTHS]`` → ``evaluate.TestSetting``s (σ: each run's own),
    checked; ConfigError naming the bad part."""
    from bippo_jax.config import ConfigError
    from bippo_jax.evaluate import TestSetting, check_test_setting

    tests = []
    for spec in specs:
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[1]:
            raise ConfigError(f"{spec!r}: expected MECHANISM:ETAS or burst:ETAS:LENGTHS, e.g. burst:0.3:1,5,20")
        try:
            etas = parse_list(parts[1])
            lengths = parse_list(parts[2]) if len(parts) == 3 else [None]
        except ValueError:
            raise ConfigError(f"{spec!r}: η and burst lengths must be comma-separated numbers") from None
        for eta, length in itertools.product(etas, lengths):
            test = TestSetting(parts[0], eta, None, length)
            check_test_setting(test)
            tests.append(test)
    return tests


def command_flags(args: argparse.Namespace) -> str:
    """The flags that reproduce ``args``: a switch as itself, a repeated flag once per value."""
    words = []
    for key, value in vars(args).items():
        if value in (None, False, [], ""):
            continue
        flag = f"--{key.replace('_', '-')}"
        if value is True:
            words.append(flag)
        elif isinstance(value, list):
            words += [f"{flag} {v}" for v in value]
        else:
            words.append(f"{flag} {value}")
    return " ".join(words)


def pin_commit() -> None:
    """Name the commit checked out now as the run's (``GIT_COMMIT``, which the summary and the
    workers read): a grid runs for hours, and HEAD read at its end may be a later commit than
    the tree its workers imported."""
    from benchmarks.report import git_commit

    commit = git_commit()
    if commit:
        os.environ["GIT_COMMIT"] = commit


def write_summary(args: argparse.Namespace, specs: list[dict], status: dict, wall_s: float) -> None:
    from benchmarks.report import run_header

    summary = {
        **run_header(),
        "command": "python -m experiments.sweep " + command_flags(args),
        "layout": args.layout,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "wall_s": wall_s,
        "programs": [],
    }
    for spec in specs:
        path = os.path.join(args.out, f"{spec['name']}.json")
        if os.path.exists(path):
            summary["programs"].append({"name": spec["name"], "result": f"{spec['name']}.json"})
        else:
            code = status.get(spec["name"])
            why = {None: "killed at the timeout", PAUSED: "paused: run the same command again to resume"}.get(
                code, f"exit {code}"
            )
            summary["programs"].append({"name": spec["name"], "error": f"no result ({why}; see {spec['name']}.log)"})
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
