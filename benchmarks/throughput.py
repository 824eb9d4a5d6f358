"""Env steps per second of BI-PPO against the env ceiling and Brax's PPO, measured in one process.

    python -m benchmarks.throughput --suite headline            # GPU: Ant, 4096 envs (see README.md)
    python -m benchmarks.throughput --suite all --tiny          # CPU, tiny sizes

Every number is wall time on one device after compilation; compile_s is trace + lower +
XLA compile of that program (``jax.jit(f).lower(args).compile()``; ``benchmarks/measure.py``),
with JAX's persistent compilation cache in a fresh folder of this process unless
``--compile-cache``. Rows:

- ``ceiling``: the vmapped Brax env (episode limit, auto-reset) stepping with uniform random
  actions in [−1, 1] under ``lax.scan``: ``--steps`` steps × num_envs per call.
- ``ceiling+corruption``: the same plus our observation corruption every step (the
  rollout's ``draw_observation``: MAR mask on x_{t−1}, a_{t−1} with η = 0.3, and σ = 1 noise).
- ``brax_ppo``: ``brax.training.agents.ppo.train`` with its published Ant settings at the
  same num_envs and env steps per update, no evaluations; steps/s from Brax's training
  wall time of its third epoch (its pmapped epoch compiles on the first two calls),
  compile_s estimated from those two (``benchmarks/brax_ppo.py``).
- ``ppo``, ``zero``, ``fa``, ``ei``, ``dr``, ``bi``: our ``make_train(config)`` train_fn
  (gpu preset at the same sample layout as Brax: steps per update, minibatches, 4 epochs;
  MAR η = 0.3, σ = 1 for every method; no evaluation), compiled ahead of time and called
  once untimed (``first_call_s``); one call = initialization + ``--updates`` updates;
  steps/s = their env steps / the next call's wall time.
  With seeds > 1 the train_fn is vmapped over seeds and steps/s is the aggregate.
- ``bi_filter_rollout`` / ``bi_filter_update``: BI-PPO's imputer alone (transition network,
  learned b̃_1, masked Kalman update, log-likelihood, Σ features) on random inputs of the
  trainer's shapes: one rollout's filtering (num_envs × unroll_length steps, forward) and
  one update's re-filtering (update_epochs × num_minibatches gradients of the model loss
  over the trainer's minibatch of sequences). Steps/s = filtered steps / s. A BI row whose
  spec changes the filter (``bi:kalman_update=sequential``) brings rows of its own, named
  with the same overrides (``bi_filter_rollout:kalman_update=sequential``).
- BI's ``filter_share`` = (filter rollout time + filter update time) / BI's time per update
  (a ``bi:model_epochs=k`` row re-filters in k of the update_epochs epochs: its update time × k / update_epochs);
  ``filter_share_vs_ref`` = 1 − steps/s(bi) / steps/s(ref), ref = ``zero`` if measured
  (the same trainer and networks without the belief), else the oracle ``ppo``.

To spare the device the compile times (each trainer ~40-80 s on the host, the device idle),
``--compile-only`` processes started side by side compile a suite's programs into
``JAX_COMPILATION_CACHE_DIR`` and run none; a later run with ``--compile-cache`` then loads
them (its compile_s is the load time; the metadata's ``compile_cache`` says so).

ratio_to_ceiling divides by the clean ceiling at the same env and total env count;
ratio_to_brax by Brax PPO at the same env and num_envs (single-seed rows only). Each suite
writes ``<out>/<suite>-<device>-<date>.json`` (rewritten after every row, so a run cut
short keeps what it measured) and a PNG; the markdown tables are printed last.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable

# bippo_jax before any JAX computation: its import sizes XLA's CPU thread pool.
import bippo_jax  # noqa: F401  (import order)
from benchmarks import measure, report
from benchmarks.measure import (
    ETA,
    GPU_SIZES,
    SIGMA,
    TINY_SIZES,
    Sizes,
    env_dims,
    measure_brax,
    measure_ceiling,
    measure_filter,
    measure_trainer,
    parse_method,
    trainer_config,
    use_fresh_compilation_cache,
)
from bippo_jax.config import METHOD_NAMES

SUITES = ("headline", "envs", "dims", "seeds")
# Overrides that change when the update re-filters but not one re-filtering's work, which the
# filter rows time: a BI row with only these shares the plain ``bi`` filter rows (its share
# scales them by its re-filtered epochs); any other override gets filter rows of its own.
SCHEDULE_KEYS = ("model_epochs", "refilter")
DEFAULT_METHODS = "ppo,fa,ei,dr,bi"
DEFAULT_SWEEP_METHODS = "ppo,bi"


class Bench:
    """Measures rows once per process (later suites reuse them) within an optional time budget."""

    def __init__(
        self,
        sizes: Sizes,
        methods: list[str],
        brax: bool,
        time_budget: float | None,
        headline_ceiling: bool = True,
        sweep_methods: tuple[str, ...] = tuple(DEFAULT_SWEEP_METHODS.split(",")),
    ):
        self.sizes, self.methods, self.brax, self.time_budget = sizes, methods, brax, time_budget
        self.headline_ceiling, self.sweep_methods = headline_ceiling, sweep_methods
        self.memo: dict[tuple, list[dict]] = {}
        self.start = time.perf_counter()
        self.rows: list[dict] = []  # the running suite's rows, in order
        self.errors: list[str] = []
        self.on_rows: Callable[[], None] | None = None  # called whenever rows change

    def begin(self, on_rows: Callable[[], None]) -> None:
        self.rows, self.on_rows = [], on_rows

    def _get(self, key: tuple, measure: Callable[[], dict | list[dict] | None]) -> list[dict]:
        if key not in self.memo:
            self.memo[key] = self._measure(key, measure)
        self.rows += self.memo[key]
        if self.on_rows is not None:
            self.on_rows()
        return self.memo[key]

    def _measure(self, key: tuple, measure: Callable[[], dict | list[dict] | None]) -> list[dict]:
        elapsed = time.perf_counter() - self.start
        if self.time_budget is not None and elapsed > self.time_budget:
            print(f"[{elapsed:7.1f}s] skipped {key}: past the --time-budget of {self.time_budget:.0f} s", flush=True)
            self.errors.append(f"{key}: skipped, past the time budget")
            return []
        print(f"[{elapsed:7.1f}s] measuring {key}", flush=True)
        try:
            out = measure()
        except Exception as e:  # keep the other rows
            print(f"  FAILED {key}: {type(e).__name__}: {e}", flush=True)
            self.errors.append(f"{key}: {type(e).__name__}: {e}")
            out = None
        rows = [] if out is None else out if isinstance(out, list) else [out]
        for r in rows:
            print(f"  {r['name']}: {r['steps_per_s']:,.0f} steps/s, compile {r['compile_s']:.1f} s", flush=True)
        return rows

    def ceilings(self, env: str, num_envs: int) -> list[dict]:
        return self.ceiling(env, num_envs) + self._get(
            ("ceiling+corruption", env, num_envs), lambda: measure_ceiling(self.sizes, env, num_envs, True)
        )

    def ceiling(self, env: str, num_envs: int) -> list[dict]:
        return self._get(("ceiling", env, num_envs), lambda: measure_ceiling(self.sizes, env, num_envs, False))

    def trainer(self, method: str, env: str, num_envs: int, num_seeds: int = 1) -> list[dict]:
        key = ("trainer", method, env, num_envs, num_seeds)
        return self._get(key, lambda: measure_trainer(self.sizes, method, env, num_envs, num_seeds))

    def brax_ppo(self, env: str, num_envs: int) -> list[dict]:
        if not self.brax:
            return []
        return self._get(("brax_ppo", env, num_envs), lambda: measure_brax(self.sizes, env, num_envs))

    def bi_filter(self, env: str, num_envs: int, obs_dim: int | None = None, method: str = "bi") -> list[dict]:
        """BI's filter rows under ``method``'s filter settings (``filter_spec``), measured once each."""
        spec = filter_spec(method)

        def measure():
            config = trainer_config(self.sizes, spec, env, num_envs)
            task_dim, action_dim = env_dims(env, config.episode_length)
            label = env if obs_dim is None else "synthetic"
            rows = measure_filter(config, obs_dim or task_dim, action_dim, label)
            for r in rows:
                r["name"] = filter_row_name(r["name"], spec)
                r["filter_spec"] = spec
            return rows

        return self._get(("bi_filter", env, num_envs, obs_dim, spec), measure)

    def lookup(self, kind: str, **match) -> dict | None:
        for rows in self.memo.values():
            for r in rows:
                if r["name"] == kind and all(r[k] == v for k, v in match.items()):
                    return r
        return None

    # ---- suites: each measures (or reuses) its rows into self.rows ------------------
    def headline(self) -> None:
        env, n = self.sizes.env, self.sizes.num_envs
        if self.headline_ceiling:
            self.ceilings(env, n)
        self.brax_ppo(env, n)
        for method in self.methods:
            self.trainer(method, env, n)
            if parse_method(method)[0] == "bi":  # measured once per filter_spec, for BI rows' filter shares
                self.bi_filter(env, n, method=method)

    def envs(self) -> None:
        for n in self.sizes.num_envs_list:
            self.ceiling(self.sizes.env, n)
            for method in self.sweep_methods:
                self.trainer(method, self.sizes.env, n)

    def dims(self) -> None:
        n = self.sizes.dims_num_envs
        for dim in self.sizes.filter_dims:  # first: cheap, and the clearest view of the O(D³) cost
            self.bi_filter(self.sizes.env, n, dim)
        for task in self.sizes.tasks:
            self.ceiling(task, n)
            for method in self.sweep_methods:
                self.trainer(method, task, n)

    def seeds(self) -> None:
        # BI's aggregate throughput: the sweep methods other than the oracle (which has no filter)
        methods = [m for m in self.sweep_methods if parse_method(m)[0] != "ppo"] or ["bi"]
        n = self.sizes.seeds_num_envs
        for s in self.sizes.seeds:
            self.ceiling(self.sizes.env, n * s)
            for method in methods:
                self.trainer(method, self.sizes.env, n, s)

    def with_ratios(self, rows: list[dict]) -> list[dict]:
        """Copies of ``rows`` with ratios and BI's filter shares, from rows of this process."""
        out = []
        for r in rows:
            r = dict(r)
            if r["kind"] != "filter":
                ceiling = self.lookup("ceiling", env=r["env"], num_envs=r["num_envs"] * r["num_seeds"])
                brax = self.lookup("brax_ppo", env=r["env"], num_envs=r["num_envs"])
                r["ratio_to_ceiling"] = r["steps_per_s"] / ceiling["steps_per_s"] if ceiling else None
                r["ratio_to_brax"] = r["steps_per_s"] / brax["steps_per_s"] if brax and r["num_seeds"] == 1 else None
            if r["kind"] == "trainer" and r["config"]["method"] == "bi" and r["num_seeds"] == 1:
                r.update(self._filter_share(r))
            out.append(r)
        return out

    def _filter_share(self, bi: dict) -> dict:
        share = {}
        match = dict(env=bi["env"], num_envs=bi["num_envs"], obs_dim=bi["obs_dim"])
        rollout = self.lookup(filter_row_name("bi_filter_rollout", bi["name"]), **match)
        update = self.lookup(filter_row_name("bi_filter_update", bi["name"]), **match)
        # the isolated filter rows re-filter per minibatch (refilter=minibatch), in each of
        # update_epochs epochs; with model_epochs = k > 0 the update re-filters in k epochs
        if rollout and update and bi["config"]["refilter"] == "minibatch":
            per_update_s = bi["config"]["num_envs"] * bi["config"]["unroll_length"] / bi["steps_per_s"]
            epochs = bi["config"].get("model_epochs", 0) or bi["config"]["update_epochs"]
            update_s = update["run_s"] * epochs / update["config"]["update_epochs"]
            share["filter_share"] = (rollout["run_s"] + update_s) / per_update_s
        for ref_name in ("zero", "ppo"):
            ref = self.lookup(ref_name, env=bi["env"], num_envs=bi["num_envs"], num_seeds=1)
            if ref:
                share["filter_share_vs_ref"] = 1.0 - bi["steps_per_s"] / ref["steps_per_s"]
                share["filter_share_ref"] = ref_name
                break
        return share


def filter_spec(method: str) -> str:
    """``bi:model_epochs=1:kalman_update=sequential`` -> ``bi:kalman_update=sequential``: the
    part of a BI row's spec that its filter rows run under (all but ``SCHEDULE_KEYS``)."""
    name, overrides = parse_method(method)
    return ":".join([name, *(f"{k}={v}" for k, v in overrides.items() if k not in SCHEDULE_KEYS)])


def filter_row_name(kind: str, method: str) -> str:
    """The name of a filter row (``bi_filter_rollout``) timed under ``method``'s filter settings:
    ``bi_filter_rollout:kalman_update=sequential`` for ``bi:model_epochs=1:kalman_update=sequential``."""
    return kind + filter_spec(method)[len("bi") :]


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, Sizes]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="headline", help=f"comma-separated: {', '.join(SUITES)}, or all")
    parser.add_argument("--tiny", action="store_true", help="CPU test sizes (inverted_pendulum, 16 envs, ...)")
    parser.add_argument(
        "--methods",
        default=DEFAULT_METHODS,
        help="our methods in the headline suite; a method may carry config overrides, "
        "e.g. bi:refilter=epoch (the row is named by the whole spec)",
    )
    parser.add_argument(
        "--sweep-methods",
        default=DEFAULT_SWEEP_METHODS,
        help="our methods in the envs and dims suites (specs as in --methods); the seeds suite "
        "vmaps those other than ppo",
    )
    parser.add_argument("--no-brax", action="store_true", help="skip Brax's PPO (the headline's reference row)")
    parser.add_argument(
        "--no-ceiling", action="store_true", help="headline: skip both ceiling rows (no ceiling ratios)"
    )
    parser.add_argument("--env", help="task of the headline, envs and seeds suites")
    parser.add_argument("--num-envs", type=int, help="envs of the headline suite")
    parser.add_argument("--num-envs-list", help="envs suite: comma-separated env counts")
    parser.add_argument("--tasks", help="dims suite: comma-separated tasks")
    parser.add_argument("--dims-num-envs", type=int, help="dims suite: envs per task")
    parser.add_argument("--filter-dims", help="dims suite: comma-separated D for the filter alone")
    parser.add_argument("--seeds", help="seeds suite: comma-separated seed counts")
    parser.add_argument("--seeds-num-envs", type=int, help="seeds suite: envs per seed")
    parser.add_argument("--steps", type=int, help="ceiling: steps per env per measured call")
    parser.add_argument("--updates", type=int, help="our trainer: updates per measured call (Brax: per epoch)")
    parser.add_argument("--steps-per-update", type=int, help="env steps per update, ours and Brax's")
    parser.add_argument("--num-minibatches", type=int, help="minibatches per epoch, ours and Brax's")
    parser.add_argument("--brax-batch-size", type=int, help="Brax's batch_size (its unroll = steps/(batch·mb))")
    parser.add_argument("--time-budget", type=float, help="seconds after which no new measurement starts")
    parser.add_argument("--compile-cache", action="store_true", help="allow JAX's persistent compilation cache")
    parser.add_argument(
        "--compile-only",
        action="store_true",
        help="compile the suites' programs into JAX_COMPILATION_CACHE_DIR and run none (no Brax row): "
        "several such processes fill the cache side by side for a later --compile-cache run",
    )
    parser.add_argument("--out", default="benchmarks/results", help="folder for the JSON and PNG files")
    args = parser.parse_args(argv)
    suites = list(SUITES) if args.suite == "all" else args.suite.split(",")
    for suite in suites:
        if suite not in SUITES:
            parser.error(f"--suite {suite!r} is unknown; allowed: {', '.join(SUITES)}, all")
    args.suites = suites
    if args.compile_only:
        if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
            parser.error("--compile-only fills the persistent compilation cache: set JAX_COMPILATION_CACHE_DIR")
        args.compile_cache, args.no_brax = True, True  # Brax's train compiles inside its own run

    def ints(text):
        return tuple(int(x) for x in text.split(","))

    changes = dict(
        env=args.env,
        num_envs=args.num_envs,
        num_envs_list=args.num_envs_list and ints(args.num_envs_list),
        tasks=args.tasks and tuple(args.tasks.split(",")),
        dims_num_envs=args.dims_num_envs,
        filter_dims=args.filter_dims and ints(args.filter_dims),
        seeds=args.seeds and ints(args.seeds),
        seeds_num_envs=args.seeds_num_envs,
        steps=args.steps,
        updates=args.updates,
        steps_per_update=args.steps_per_update,
        num_minibatches=args.num_minibatches,
        brax_batch_size=args.brax_batch_size,
    )
    sizes = dataclasses.replace(
        TINY_SIZES if args.tiny else GPU_SIZES, **{k: v for k, v in changes.items() if v is not None}
    )
    return args, sizes


def known_methods(specs: str) -> list[str]:
    """The comma-separated method specs whose method is one of ours; the others are skipped, by name."""
    methods = []
    for method in specs.split(","):
        if parse_method(method)[0] in METHOD_NAMES:
            methods.append(method)
        else:
            print(f"skipping method {method!r}: not in bippo_jax.config.METHOD_NAMES {METHOD_NAMES}")
    return methods


def main(argv: list[str] | None = None) -> int:
    args, sizes = parse_args(argv)
    measure.COMPILE_ONLY = args.compile_only
    if not args.compile_cache:
        # compile_s must measure compilation, not a hit from an earlier run: a cache of this
        # process only (it still serves Brax's second, identical compile: brax_ppo.py).
        use_fresh_compilation_cache("throughput-jax-cache-")
    methods, sweep_methods = known_methods(args.methods), known_methods(args.sweep_methods)
    bench = Bench(sizes, methods, not args.no_brax, args.time_budget, not args.no_ceiling, tuple(sweep_methods))
    config = {
        **dataclasses.asdict(sizes),
        "methods": methods,
        "sweep_methods": sweep_methods,
        "brax": bench.brax,
        "eta": ETA,
        "sigma": SIGMA,
        # with the cache allowed, compile_s of a program compiled before (e.g. by --compile-only
        # processes) is the time to load it
        "compile_cache": args.compile_cache,
        "compile_only": args.compile_only,
    }
    meta = report.metadata(config)
    os.makedirs(args.out, exist_ok=True)
    tables = []
    for suite in args.suites:
        json_path = report.result_path(args.out, suite, meta, "json")

        def write(suite=suite, json_path=json_path):
            report.write_json(json_path, meta, suite, bench.with_ratios(bench.rows), bench.errors)

        bench.begin(write)
        getattr(bench, suite)()
        write()
        rows = bench.with_ratios(bench.rows)
        if rows and not args.compile_only:
            report.plot(suite, meta, rows, json_path[: -len(".json")] + ".png")
        print(f"wrote {json_path}", flush=True)
        tables.append(report.markdown_table(suite, meta, rows))
    print("\n" + "\n\n".join(tables), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
