"""Where one trainer call's device time goes, by the library's named scopes.

    python -m benchmarks.profile_trainer --method bi --out DIR        # GPU sizes (Ant, 4096 envs)
    python -m benchmarks.profile_trainer --method bi --tiny --out DIR # the CPU's sizes
    python -m benchmarks.profile_trainer --method brax --out DIR      # Brax's PPO, same layout

The trainer is built as the benchmark's trainer rows are (``measure.trainer_config``),
compiled ahead of time (compile_s), called once to warm up (run_s, steps/s), then once
more under ``jax.profiler.trace``. The device's events in the resulting Perfetto trace are
attributed to the scopes the library names its work with (``jax.named_scope``): the
rollout's ``env_step``, BI's ``transition`` and ``kalman_update``, and the update's
``minibatch_loss`` with the replay's forward ``refilter_scan`` and batched
``replay_steps``; ``[bwd]`` marks the gradient's transposed ops. An event's scope is read
from the ``op_name`` metadata of its HLO instruction in the compiled program's text (or
the trace's own ``tf_op`` where it has one).

``--method brax`` traces Brax's PPO at the same layout instead (``measure.brax_settings``):
one training epoch after the two that compile, read by kernel (Brax names no scopes). The
summary's ``device_us_per_env_step`` compares the two programs' device work step for step.

Prints the share of device time per scope path and the top kernels, and writes
``profile_summary.json`` (plus the trace itself, ``perfetto_trace.json.gz``, when under
``--max-trace-mb``) into ``--out``. Device time is the sum of event durations on the
device's compute streams, so concurrent kernels count twice; the wall time of the call is
printed next to it, and so is the device's idle time within the traced span (the gaps
between the union of those events: where wall time goes that no kernel accounts for).
"""

from __future__ import annotations

import argparse
import atexit
import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
import time

import jax

from benchmarks import brax_ppo, measure, report
from bippo_jax.train import make_train

# The library's scopes, outermost first (bippo_jax: rollout.py, train.py, agent.py, belief.py, methods/bi.py).
SCOPES = ("rollout", "minibatch_loss", "refilter_scan", "replay_steps", "env_step", "transition", "kalman_update")
_SCOPE_RE = {s: re.compile(rf"(?<![A-Za-z0-9_]){s}(?![A-Za-z0-9_])") for s in SCOPES}
_INSTRUCTION_RE = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"")


def scope_path(op_name: str | None) -> str:
    """'minibatch_loss/replay_steps/kalman_update [bwd]' from an op_name; 'other' if none."""
    if not op_name:
        return "unattributed"
    found = [s for s in SCOPES if _SCOPE_RE[s].search(op_name)]
    path = "/".join(found) or "other"
    return path + (" [bwd]" if "transpose(" in op_name else "")


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its op_name metadata, over every computation of the module."""
    names = {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION_RE.match(line)
        if match:
            names.setdefault(match.group(1), match.group(2))
    return names


def device_events(trace: dict | list) -> tuple[list[dict], dict[tuple, str]]:
    """The complete ('X') events of device processes, and every (pid, tid)'s thread name."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    process, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            process[e["pid"]] = e["args"]["name"]
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            thread[(e["pid"], e.get("tid"))] = e["args"]["name"]
    device_pids = {pid for pid, name in process.items() if "/device:" in name or "GPU" in name or "TPU" in name}
    if not device_pids:  # the CPU backend: its XLA client threads run the program
        device_pids = {pid for pid, name in process.items() if "/host:CPU" in name}
    out = [e for e in events if e.get("ph") == "X" and e.get("pid") in device_pids]
    return out, thread


def _lookup(names: dict[str, str], event: dict) -> str | None:
    """The event's op_name: the trace's own (``args.name``; ``tf_op`` is only "XlaModule:"
    under jax 0.11.2 on the H100), else the HLO text's for its ``hlo_op`` or kernel name.
    Kernels replayed inside a CUDA graph carry neither: their hlo_op is the graph's
    ``command_buffer_N`` (profile with ``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` to
    name them, at some cost in speed)."""
    args = event.get("args") or {}
    for key in ("name", "tf_op"):
        if "/" in str(args.get(key, "")):
            return str(args[key])
    if str(args.get("hlo_op", "")).startswith("command_buffer"):
        return None
    for candidate in (args.get("hlo_op"), event.get("name", "")):
        if not candidate:
            continue
        candidate = str(candidate)
        # GPU kernels of fusions are named after the HLO instruction with '_' for '.'.
        for name in (candidate, re.sub(r"_(\d+)$", r".\1", candidate)):
            if name in names:
                return names[name]
    return None


def idle_time(intervals: list[tuple[float, float]], long_gap_us: float = 100.0) -> dict:
    """How much of the traced span the device sat idle: the union of the events' [start, end)
    intervals (µs) is its busy time; span = last end − first start; idle = span − busy.

    Two programs whose device time is equal differ in wall time by these gaps: kernel
    launches, a while loop's trip to the host for its predicate, host-side work between
    programs. ``long_gaps`` counts the gaps of at least ``long_gap_us`` (host syncs, not
    launches) and ``long_gap_us_total`` sums them.
    """
    if not intervals:
        return {"span_us": 0.0, "busy_us": 0.0, "idle_us": 0.0, "gaps": 0, "long_gaps": 0, "long_gap_us_total": 0.0}
    busy, gaps, long_gaps, long_total = 0.0, 0, 0, 0.0
    ordered = sorted(intervals)
    start, end = ordered[0]
    for lo, hi in ordered[1:]:
        if lo > end:  # a gap: close the busy stretch
            busy += end - start
            gaps += 1
            if lo - end >= long_gap_us:
                long_gaps += 1
                long_total += lo - end
            start, end = lo, hi
        else:
            end = max(end, hi)
    busy += end - start
    span = end - ordered[0][0]  # sorted by start, the last stretch ends last
    return {
        "span_us": span,
        "busy_us": busy,
        "idle_us": span - busy,
        "gaps": gaps,
        "long_gaps": long_gaps,
        "long_gap_us_total": long_total,
    }


def summarize(events: list[dict], thread: dict[tuple, str], names: dict[str, str]) -> dict:
    """Device time per scope path and per kernel, over the finest lines of the trace.

    A GPU process lists kernels per stream ("Stream #N...") and, in summary lines ("XLA
    Ops", "XLA Modules", "Steps"), the same time again: the "XLA Ops" line (HLO ops, named
    as in the HLO text) is used when present, else the streams, else every line but the
    summaries (the CPU backend).
    """
    by_thread = collections.Counter(thread.get((e["pid"], e.get("tid")), "?") for e in events)
    if "XLA Ops" in by_thread:
        keep = {"XLA Ops"}
    elif any(t.lower().startswith("stream") for t in by_thread):
        keep = {t for t in by_thread if t.lower().startswith("stream")}
    else:
        keep = {t for t in by_thread if t not in ("XLA Modules", "Steps", "python")}
    scopes: collections.Counter = collections.Counter()
    kernels: collections.Counter = collections.Counter()
    kernel_scope = {}
    attributed = 0
    intervals = []
    for e in events:
        if thread.get((e["pid"], e.get("tid")), "?") not in keep:
            continue
        duration = float(e.get("dur", 0.0))
        begin = float(e.get("ts", 0.0))
        intervals.append((begin, begin + duration))
        op_name = _lookup(names, e)
        attributed += op_name is not None
        in_graph = str((e.get("args") or {}).get("hlo_op", "")).startswith("command_buffer")
        path = "CUDA graphs (unnamed)" if op_name is None and in_graph else scope_path(op_name)
        scopes[path] += duration
        kernels[e.get("name", "?")] += duration
        kernel_scope.setdefault(e.get("name", "?"), path)
    total = sum(scopes.values()) or 1.0
    return {
        "threads": dict(by_thread),
        "threads_counted": sorted(keep),
        "events_attributed": attributed,
        "device_us": total,
        **idle_time(intervals),
        "scopes": [{"scope": s, "us": us, "share": us / total} for s, us in scopes.most_common()],
        "kernels": [
            {"kernel": k, "us": us, "share": us / total, "scope": kernel_scope[k]} for k, us in kernels.most_common(40)
        ],
    }


def read_trace(trace_dir: str, out: str, max_trace_mb: float) -> tuple[list[dict], dict[tuple, str]]:
    """The device events of the Perfetto trace under ``trace_dir``, which is copied into
    ``out`` if it is no larger than ``max_trace_mb``."""
    path = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)[0]
    with gzip.open(path) as f:
        trace = json.load(f)
    if os.path.getsize(path) <= max_trace_mb * 2**20:
        shutil.copy(path, os.path.join(out, "perfetto_trace.json.gz"))
    return device_events(trace)


def profile_ours(config, trace_dir: str) -> tuple[dict, dict[str, str]]:
    """Our trainer: compiled ahead of time, called once to warm up, once more traced.
    Returns (timings, the compiled program's HLO op names)."""
    train_fn = make_train(config)
    key = jax.random.PRNGKey(config.seed)
    start = time.perf_counter()
    compiled = jax.jit(train_fn).lower(key).compile()
    compile_s = time.perf_counter() - start
    names = op_names(compiled.as_text())
    start = time.perf_counter()
    jax.block_until_ready(compiled(key))
    run_s = time.perf_counter() - start
    start = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        jax.block_until_ready(compiled(key))
    traced_s = time.perf_counter() - start
    steps = config.num_updates * config.steps_per_update
    return dict(compile_s=compile_s, run_s=run_s, traced_run_s=traced_s, env_steps=steps), names


def profile_brax(sizes, env: str, num_envs: int, trace_dir: str) -> tuple[dict, dict[str, str]]:
    """Brax's PPO at the benchmark's settings (``measure.brax_settings``): its epochs after
    the warm-up ones that compile are traced, from the callback that ends the last warm-up
    epoch to the end of training (one epoch of ``updates`` training steps). Brax's program
    has no named scopes and its HLO text is not at hand (no op names): its time is read by kernel."""
    settings = measure.brax_settings(sizes, env, num_envs)
    if settings is None:
        raise SystemExit(f"Brax's PPO does not fit {num_envs} envs at this layout")
    callbacks = []

    def on_progress(step, metrics):
        callbacks.append(time.perf_counter())
        if len(callbacks) == brax_ppo.WARMUP_EPOCHS:
            jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)

    try:
        result = brax_ppo.train(env, settings, run_evals=False, on_progress=on_progress)
    finally:
        if len(callbacks) >= brax_ppo.WARMUP_EPOCHS:
            jax.profiler.stop_trace()
    traced_s = time.perf_counter() - callbacks[brax_ppo.WARMUP_EPOCHS - 1]
    timing = dict(
        compile_s=result["compile_s"],
        run_s=result["measured_env_steps"] / result["steps_per_s"],
        traced_run_s=traced_s,
        env_steps=result["measured_env_steps"],
    )
    return timing, {}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--method", default="bi", help="a method, may carry overrides (bi:key=value); 'brax' for Brax's PPO"
    )
    measure.add_trainer_size_arguments(parser)
    parser.add_argument("--out", required=True, help="folder for profile_summary.json and the trace")
    parser.add_argument("--max-trace-mb", type=float, default=40.0)
    args = parser.parse_args(argv)
    sizes, env, num_envs = measure.trainer_sizes(args)
    # bad keys fail before anything runs
    config = None if args.method == "brax" else measure.trainer_config(sizes, args.method, env, num_envs)
    os.makedirs(args.out, exist_ok=True)

    measure.use_fresh_compilation_cache("profile-jax-cache-")

    trace_dir = tempfile.mkdtemp(prefix="profile-trace-")
    atexit.register(shutil.rmtree, trace_dir, ignore_errors=True)
    if config is None:
        timing, names = profile_brax(sizes, env, num_envs, trace_dir)
    else:
        timing, names = profile_ours(config, trace_dir)
    events, thread = read_trace(trace_dir, args.out, args.max_trace_mb)
    summary = summarize(events, thread, names)

    meta = report.metadata(
        {"method": args.method, "env": env, "num_envs": num_envs, "xla_flags": os.environ.get("XLA_FLAGS", "")}
    )
    steps, run_s = timing["env_steps"], timing["run_s"]
    result = {
        **meta,
        **timing,
        "steps_per_s": steps / run_s,
        # device time per env step of the traced call: comparable between our trainer and Brax's
        "device_us_per_env_step": summary["device_us"] / steps,
        "hlo_instructions_named": len(names),
        **summary,
    }
    with open(os.path.join(args.out, "profile_summary.json"), "w") as f:
        json.dump(result, f, indent=2)

    print(
        f"{args.method} on {env}, {num_envs} envs, {meta['device_kind']}: compile {timing['compile_s']:.1f} s, "
        f"{steps / run_s:,.0f} steps/s (call {run_s:.3f} s; traced {timing['traced_run_s']:.3f} s)"
    )
    print(
        f"device time {summary['device_us'] / 1e6:.3f} s ({result['device_us_per_env_step'] * 1e3:.1f} ns per env "
        f"step) over {', '.join(summary['threads_counted'])}; events per line: {summary['threads']}"
    )
    print(
        f"traced span {summary['span_us'] / 1e6:.3f} s: device busy {summary['busy_us'] / 1e6:.3f} s, idle "
        f"{summary['idle_us'] / 1e6:.3f} s in {summary['gaps']:,} gaps ({summary['long_gaps']:,} of >= 100 us: "
        f"{summary['long_gap_us_total'] / 1e6:.3f} s)"
    )
    print("| scope | device s | share |\n|---|---|---|")
    for row in summary["scopes"][:20]:
        print(f"| {row['scope']} | {row['us'] / 1e6:.4f} | {row['share']:.1%} |")
    print("| kernel | scope | device s | share |\n|---|---|---|---|")
    for row in summary["kernels"][:15]:
        print(f"| {row['kernel'][:60]} | {row['scope']} | {row['us'] / 1e6:.4f} | {row['share']:.1%} |")


if __name__ == "__main__":
    main()
