"""The paper's Table 1 over several folders: per task, clean observations, BI-PPO, EI-PPO,
PPO and ACKTR beside the paper's numbers.

    python -m experiments.table1 results/paper_layout_oracle results/acktr_paper_layout \\
        results/paper_layout_grid_idp results/paper_layout_grid_hopper_eval/hopper_bi.json.gz ... \\
        --out results/paper_table1

Each argument is a sweep folder or one program's JSON (``.json`` or ``.json.gz``). Every
program with clean runs (η = σ = 0) fills one Table 1 column of its task: its method's (``bi``,
``ei``, ``ppo``), or ``acktr`` for ``ppo`` trained with ``optimizer=kfac``
(``report.table1_method``); programs of other methods are left out. A (task, column) found
twice is refused, since nothing says which to keep: give the wanted program's JSON instead of
its folder. The statistics are ``report.table1``'s, as each sweep's own ``table1.md``: the
maximum of the seed-mean evaluation curve, the first env step at which it reaches the paper's
threshold, the median over seeds of each seed's best evaluation with its bootstrap 95%
interval, and the first step at which the seed-mean training return reaches the threshold.

Writes into ``--out``: ``table1.md`` (one row per task and column, beside the paper's, then
the programs each row came from) and ``table1.csv`` (the same, with ``from``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from experiments import report
from experiments.compare import pool_programs


def load_columns(paths: list[str]) -> dict[tuple[str, str], tuple[dict, str]]:
    """(task, Table 1 column) -> (program, where it came from), for every program of every
    path that has clean runs and fills a column of Table 1."""

    def key_of(program: dict) -> tuple[str, str] | None:
        column = report.table1_method(program)
        clean = any(r["eta"] == 0 and r["sigma"] == 0 for r in program["rows"])
        return (program["task"], column) if column in report.TABLE_METHODS and clean else None

    hint = "give each once (the wanted program's JSON instead of its folder)"
    return pool_programs(paths, "table1", key_of, "column", hint)


def table(columns: dict[tuple[str, str], tuple[dict, str]]) -> list[dict]:
    """``report.table1`` over the pooled programs, each entry naming the path it came from.
    Each program's points go in alone, so that two programs of one method on different tasks
    never share a curve."""
    out = []
    for _, (program, path) in sorted(columns.items(), key=lambda kv: _order(kv[0])):
        points = report.table1_points([program], "curves")
        train = report.table1_points([program], "train_curves")
        # one entry, the column's; none for a program without evaluation curves (none recorded)
        out += [e | {"from": path} for e in report.table1(program["rows"], points, train)]
    return out


def _order(key: tuple[str, str]) -> tuple[str, int]:
    task, column = key
    return task, report.TABLE_METHODS.index(column)


def write(entries: list[dict], out: str) -> None:
    os.makedirs(out, exist_ok=True)
    fields = ("task", "method", "seeds", "max_reward", "paper_max_reward", "steps_to_threshold")
    fields += ("paper_ksteps_to_threshold", "threshold", "median_best", "median_best_low", "median_best_high")
    fields += ("train_steps_to_threshold", "from")
    report.write_csv(os.path.join(out, "table1.csv"), [{k: e.get(k, math.nan) for k in fields} for e in entries])
    lines = ["# Table 1: clean observations, ours beside the paper's", ""]
    lines += report.table1_lines(entries)  # the columns of a sweep's own table1.md
    lines += ["", "Programs:", ""]
    lines += [f"- {e['task']}, {e['method']}: `{e['from']}`" for e in entries]
    with open(os.path.join(out, "table1.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m experiments.table1", description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", help="sweep folders or program JSONs")
    parser.add_argument("--out", required=True, help="folder for table1.md and table1.csv")
    args = parser.parse_args(argv)
    entries = table(load_columns(args.paths))
    if not entries:
        raise SystemExit("table1: no program with clean runs (η = σ = 0) of bi, ei, ppo or ACKTR in the paths given")
    write(entries, args.out)
    print("\n".join(report.table1_lines(entries)))
    return entries


if __name__ == "__main__":
    main(sys.argv[1:])
