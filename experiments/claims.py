"""The paper's claims over several grids: per task and claim a verdict, and per claim on how
many of the paper's eight tasks it holds, fails or is undecided.

    python -m experiments.claims results/paper_layout_grid_idp results/paper_layout_grid_hopper_eval \\
        --out results/paper_grid_claims

Each argument is a sweep folder (or one program's ``<task>_<method>.json``). A task's grid may
come from several folders (programs run in different device allowances); its programs are
pooled by (task, method), and a (task, method) found twice is refused, since nothing says
which to keep (pool seeds of one method with ``experiments.compare A+B`` instead). The
verdicts are ``report.orderings``'s: the difference of per-seed means over η > 0, a bootstrap
95% interval over seeds, holds / fails / undecided, and the rank test's p.

Writes into ``--out``: ``claims.csv`` (``task, claim, metric, difference, ci_low, ci_high,
verdict, rank_p``, then ``a_mean, b_mean, seeds`` and the folders the two programs came
from) and ``summary.md``, one row per claim: the tasks where it holds, fails, is undecided,
and those not yet run (a method of the claim missing there); ``overview.png``, one panel per
task: each method's mean executed reward over η > 0 with its bootstrap interval over seeds.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

from experiments import report
from experiments.compare import pool_programs
from experiments.sweep import TASKS

VERDICTS = ("holds", "fails", "undecided")
CSV_FIELDS = ("task", "claim", "metric", "difference", "ci_low", "ci_high", "verdict", "rank_p")
CSV_FIELDS += ("a_mean", "b_mean", "seeds", "a_from", "b_from")


def paper_claims() -> list[tuple[str, str, str]]:
    """(claim, a, b) in the order ``report.orderings`` writes them."""
    claims = [(f"{a} > {b}", a, b) for a, b in report.PAPER_ORDER]
    return claims + [(f"{a} < {b}", a, b) for a, b in report.PAPER_MSE_ORDER]


def load_programs(paths: list[str]) -> dict[tuple[str, str], tuple[dict, str]]:
    """(task, method) -> (program, where it came from), every program of every path; the
    oracle ``ppo`` is left out (no claim names it)."""

    def key_of(program: dict) -> tuple[str, str] | None:
        return None if program["method"] == "ppo" else (program["task"], program["method"])

    hint = "give each program once (pool one method's seeds with experiments.compare A+B)"
    return pool_programs(paths, "claims", key_of, "method", hint)


def task_claims(programs: dict[tuple[str, str], tuple[dict, str]]) -> list[dict]:
    """``report.orderings`` over every task's pooled programs, each row naming the folders
    of its two programs."""
    rows = [row for program, _ in programs.values() for row in program["rows"]]
    out = []
    for claim in report.orderings(rows):
        a, b = claim["claim"].replace(">", "<").split(" < ")
        out.append(claim | dict(a_from=programs[(claim["task"], a)][1], b_from=programs[(claim["task"], b)][1]))
    return out


def summary_rows(claims: list[dict], programs: dict[tuple[str, str], tuple[dict, str]]) -> list[dict]:
    """Per paper claim: the tasks (of the paper's eight) where it holds, fails, is undecided,
    and those where a method of it has not run."""
    verdict_of = {(c["task"], c["claim"]): c["verdict"] for c in claims}
    rows = []
    for claim, a, b in paper_claims():
        row = {v: [] for v in (*VERDICTS, "not run")}
        for task in TASKS:
            if (task, a) in programs and (task, b) in programs:
                row[verdict_of.get((task, claim), "not run")].append(task)
            else:
                row["not run"].append(task)
        rows.append(dict(claim=claim, metric="reward" if ">" in claim else "imputation_mse", **row))
    return rows


def overview_figure(programs: dict[tuple[str, str], tuple[dict, str]], path: str) -> bool:
    """One panel per task that has a program: each method's mean executed reward over η > 0
    (the claims' statistic: per seed, then over seeds) with its bootstrap 95% interval and
    the seeds as dots. False (no file) when no program has a corrupted setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from experiments import stats

    panels = {}
    for task in TASKS:
        methods = [m for m in report.FIGURE_METHODS if (task, m) in programs]
        values = {m: report.seed_values(programs[(task, m)][0]["rows"], "reward_mean") for m in methods}
        values = {m: v for m, v in values.items() if v}
        if values:
            panels[task] = values
    if not panels:
        return False
    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax, (task, values) in zip(list(axes.flat)[: len(panels)], panels.items(), strict=True):
        for i, (method, seeds) in enumerate(values.items()):
            mean, low, high = stats.interval(seeds)
            color = f"C{report.FIGURE_METHODS.index(method)}"  # one color a method in every panel
            ax.bar(i, mean, 0.7, yerr=[[mean - low], [high - mean]], capsize=3, color=color)
            ax.plot(np.full(len(seeds), i), seeds, "k.", markersize=3)
        ax.set_xticks(range(len(values)))
        ax.set_xticklabels([m.upper() for m in values], fontsize=8)
        ax.set_title(task, fontsize=9)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    axes[0][0].set_ylabel("reward over η > 0")
    fig.suptitle("reward over η > 0, 95% interval over seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def summary_markdown(rows: list[dict]) -> str:
    lines = [
        "| claim | metric | holds | fails | undecided | not run |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [f"{len(r[v])}" + (f" ({', '.join(r[v])})" if r[v] and v != "not run" else "") for v in VERDICTS]
        lines.append(f"| {r['claim']} | {r['metric']} | " + " | ".join(cells) + f" | {len(r['not run'])} |")
    return "\n".join(lines) + "\n"


def write(out: str, claims: list[dict], rows: list[dict], programs: dict) -> None:
    os.makedirs(out, exist_ok=True)
    overview_figure(programs, os.path.join(out, "overview.png"))
    with open(os.path.join(out, "claims.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(claims)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(summary_markdown(rows))


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", help="sweep folders or program JSONs")
    parser.add_argument("--out", help="folder for claims.csv and summary.md (default: print only)")
    args = parser.parse_args(argv)
    programs = load_programs(args.paths)
    claims = task_claims(programs)
    rows = summary_rows(claims, programs)
    print(summary_markdown(rows), end="")
    if args.out:
        write(args.out, claims, rows, programs)
    return rows


if __name__ == "__main__":
    sys.exit(main() and 0)
