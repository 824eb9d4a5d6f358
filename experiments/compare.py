"""Two or more programs' seeds side by side: is one program's result different from another's?

    python -m experiments.compare results/paper_layout_oracle/hopper_ppo.json \\
        results/matmul_precision_h200_hopper/hopper_ppo.json --label cpu --label gpu_highest

Each argument is a program's result (``<task>_<method>.json``, as ``experiments.sweep``
writes it, or gzipped as results folders keep it) or a sweep folder holding exactly one
program of ``--task``/``--method``; several joined by ``+`` pool their seeds into one sample
(seeds 0–4 and, from ``--set seed=5``, 5–9; a seed in two of them is refused). A program gives
one value per seed (``--key``, default ``best_eval_reward``):

- ``--setting clean`` (the default): the run of η = 0, σ = 0;
- ``--setting corrupted``: the seed's mean over the settings with η > 0 (the grid's claims);
- ``--setting ETA,SIGMA``: the run of that setting.

Every program after the first is compared with the first: the difference of seed means with
its bootstrap 95% interval and verdict (``stats.difference``) and the two-sided Mann–Whitney
p-value (``stats.rank_test``). The seeds of two programs are independent draws (a program
draws its own, on each device), so nothing pairs them. ``--threshold X`` also counts the
seeds at or above X. ``--out FILE.json`` keeps the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable

import numpy as np

from experiments import report, stats


def load_rows(paths: str, task: str | None = None, method: str | None = None) -> list[dict]:
    """The rows of one program, or of several joined by ``+`` (``A.json+B.json``: seeds 0–4
    and 5–9 of one method, run apart) pooled; a seed in two of them is refused, since its
    runs would count twice as independent draws."""
    rows, origin = [], {}
    for path in paths.split("+"):
        program_rows = load_program(path, task, method)["rows"]
        for seed in sorted({r["seed"] for r in program_rows}):
            if seed in origin:
                raise SystemExit(f"compare: seed {seed} is in both {origin[seed]} and {path}: pool disjoint seeds")
            origin[seed] = path
        rows += program_rows
    return rows


def load_program(path: str, task: str | None = None, method: str | None = None) -> dict:
    """A program's result from its JSON, or the one program of (task, method) in a sweep folder."""
    if os.path.isdir(path):
        _, programs = report.load(path)
        found = [p for p in programs if (task in (None, p["task"])) and (method in (None, p["method"]))]
        if len(found) != 1:
            names = ", ".join(p["name"] for p in programs) or "none"
            raise SystemExit(
                f"compare: {path} holds {len(found)} programs matching --task={task} --method={method} "
                f"(programs there: {names}); name one"
            )
        return found[0]
    program = report.read_json(path)  # <task>_<method>.json or .json.gz
    if "rows" not in program:
        raise SystemExit(f"compare: {path} is not a program's result (no 'rows'): a sweep's <task>_<method>.json")
    return program


def pool_programs(
    paths: list[str], tool: str, key_of: Callable[[dict], tuple[str, str] | None], key_name: str, hint: str
) -> dict[tuple[str, str], tuple[dict, str]]:
    """(task, ``key_of``'s second part) -> (program, the path it came from), for every program
    of every path (a sweep folder or one program's JSON) whose ``key_of`` is not None. A path
    that does not exist, or a key found twice (nothing says which to keep), stops ``tool``
    with a message naming ``key_name`` and ``hint``."""
    found: dict[tuple[str, str], tuple[dict, str]] = {}
    for path in paths:
        if not os.path.exists(report.stored_path(path)):
            raise SystemExit(f"{tool}: {path!r} does not exist: give sweep folders or program JSONs")
        programs = report.load(path)[1] if os.path.isdir(path) else [load_program(path)]
        for program in programs:
            key = key_of(program)
            if key is None:
                continue
            if key in found:
                raise SystemExit(
                    f"{tool}: task={key[0]} {key_name}={key[1]} is in both {found[key][1]} and {path}: {hint}"
                )
            found[key] = (program, path)
    return found


def compare(samples: dict[str, list[float]], threshold: float | None = None) -> dict:
    """Each sample's median with its bootstrap interval and its mean (and how many seeds reach
    ``threshold``), and each later sample against the first."""
    out = dict(samples={}, against_first={})
    for label, x in samples.items():
        median, low, high = stats.interval(x, np.median)
        entry = dict(values=x, median=median, median_low=low, median_high=high, mean=float(np.mean(x)))
        if threshold is not None:
            entry["at_or_above_threshold"] = int(sum(v >= threshold for v in x))
        out["samples"][label] = entry
    (first, base), *rest = samples.items()
    for label, x in rest:
        diff, low, high, verdict = stats.difference(x, base)
        out["against_first"][label] = dict(
            difference=diff, ci_low=low, ci_high=high, verdict=verdict, rank_p=stats.rank_test(x, base)
        )
    out["first"] = first
    return out


def lines(result: dict) -> list[str]:
    """``main``'s result as the printed table: a row per sample, then a line per comparison."""
    threshold = result["threshold"]
    extra = f"  ≥ {threshold:g}" if threshold is not None else ""
    out = [f"{result['key']}, setting {result['setting']}: per seed; median [bootstrap 95%]; mean{extra}"]
    for label, s in result["samples"].items():
        values = " ".join(f"{v:.4g}" for v in s["values"])
        count = f"  {s['at_or_above_threshold']}/{len(s['values'])}" if threshold is not None else ""
        out.append(
            f"  {label:<20} {values:<40} {s['median']:.4g} [{s['median_low']:.4g}, {s['median_high']:.4g}]"
            f"  {s['mean']:.4g}{count}"
        )
    for label, d in result["against_first"].items():
        out.append(
            f"  {label} − {result['first']}: {d['difference']:+.4g} [{d['ci_low']:+.4g}, {d['ci_high']:+.4g}] "
            f"{d['verdict']}; Mann–Whitney p = {d['rank_p']:.2g}"
        )
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "programs",
        nargs="+",
        help="program JSONs or sweep folders (the first is the baseline); A+B pools their seeds",
    )
    parser.add_argument("--label", action="append", help="a name per program (default: its path)")
    parser.add_argument("--task", help="the task, for a sweep folder of several programs")
    parser.add_argument("--method", help="the method, for a sweep folder of several programs")
    parser.add_argument("--key", default="best_eval_reward", help="a column of the rows (default best_eval_reward)")
    parser.add_argument("--setting", default="clean", help="clean, corrupted or ETA,SIGMA (default clean)")
    parser.add_argument("--threshold", type=float, help="also count the seeds at or above this value")
    parser.add_argument("--out", help="write the numbers as JSON")
    args = parser.parse_args(argv)
    if len(args.programs) < 2:
        parser.error("give at least two programs to compare")
    labels = args.label or args.programs
    if len(labels) != len(args.programs) or len(set(labels)) != len(labels):
        parser.error(f"--label: give one distinct label per program ({len(args.programs)}), got {args.label}")
    if args.setting not in ("clean", "corrupted") and len(args.setting.split(",")) != 2:
        parser.error(f"--setting={args.setting!r}: expected clean, corrupted or ETA,SIGMA (e.g. 0.3,1)")
    samples = {}
    for label, path in zip(labels, args.programs, strict=True):
        try:
            values = report.seed_values(load_rows(path, args.task, args.method), args.key, args.setting)
        except ValueError as error:
            raise SystemExit(f"compare: {path}: {error}") from None
        if not values:
            raise SystemExit(f"compare: {path} has no finite {args.key} in setting {args.setting}")
        samples[label] = values
    result = compare(samples, args.threshold) | dict(
        key=args.key, setting=args.setting, threshold=args.threshold, programs=args.programs
    )
    print("\n".join(lines(result)))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
