"""Robustness where training and testing differ: a sweep's ``tests`` rows as curves and claims.

A sweep run with ``--test`` (``experiments.sweep``) executes every run's best parameters
under other corruptions after training: burst lengths L (``mechanism=burst``, L = 1 being
MCAR) and dead sensors (``mechanism=dead``) at some η, each with the run's own σ. This
module turns those rows into, per task and training setting:

  tests.csv                 one row per (run, test setting): reward and imputation MSE
  mismatch_<task>.png       reward and imputation MSE against the burst length (log axis)
                            and against the dead-sensor ratio, one line per method: the mean
                            over seeds with its bootstrap 95% band (``experiments.stats``)
  mismatch_claims.csv       per test setting, BI against each method (reward: bi > m;
                            MSE: bi < m), and, per method, how much its reward falls from
                            the shortest to the longest burst against BI's (``bi degrades
                            less than m``): the difference of seed means, its 95% interval,
                            the verdict and the Mann–Whitney p-value (``rank_p``)

Seeds are the unit: a run's value under a test setting is the mean over its executed
episodes; methods are trained from their own seeds, so differences resample each method's
seeds on their own (``stats.difference``).
"""

from __future__ import annotations

import os
from collections import defaultdict
from typing import NamedTuple

import numpy as np

from experiments import stats

METHODS = ("fa", "bmi", "ei", "dr", "adr", "bi")  # Fig. 2's order
# (row key, claim metric, axis label, +1: higher is better / −1: lower is better)
METRICS = (
    ("reward_mean", "reward", "episode reward", 1.0),
    ("imputation_mse_mean", "imputation_mse", "imputation MSE (normalized)", -1.0),
)


class Training(NamedTuple):
    """The setting a run trained under (tests.csv's task, train_* columns, eta and sigma)."""

    task: str
    mechanism: str
    burst_length: float | None
    eta: float
    sigma: float


def _training(row: dict) -> Training:
    """A tests.csv row's training setting; files written before the train_burst_length column
    read None."""
    length = row.get("train_burst_length")
    return Training(
        row["task"], row["train_mechanism"], None if length in (None, "") else length, row["eta"], row["sigma"]
    )


def program_tests(program: dict) -> list[dict]:
    """A sweep program's ``tests`` rows, each naming its training burst length: rows saved
    before the ``train_burst_length`` column take it from the program's config (None unless
    it trained under ``burst``), so such programs and newer ones of one training setting
    pool into one group."""
    config = program.get("config", {})
    length = config.get("burst_length") if config.get("mechanism") == "burst" else None
    rows = []
    for row in program.get("tests", []):
        if "train_burst_length" not in row:  # in the column's place, after test_mechanism
            items = list(row.items())
            at = next((i + 1 for i, (k, _) in enumerate(items) if k == "test_mechanism"), len(items))
            row = dict(items[:at] + [("train_burst_length", length)] + items[at:])
        rows.append(row)
    return rows


def per_seed(tests: list[dict], key: str) -> dict[tuple, list[float]]:
    """(task, train mechanism, train L, train η, σ, method, test mechanism, test η, L) → [value per seed]."""
    out: dict[tuple, list[float]] = defaultdict(list)
    for r in sorted(tests, key=lambda r: r["seed"]):
        test = (r["test_mechanism"], r["test_eta"], r["test_burst_length"])
        out[(*_training(r), r["method"], *test)].append(float(r[key]))
    return out


def _order(item) -> tuple:
    """Sort key of ``per_seed`` items: numbers as numbers, None first."""
    return tuple((0, "", -1.0) if v is None else (1, v, 0.0) if isinstance(v, str) else (1, "", v) for v in item[0])


def _burst_lengths(tests: list[dict], training: Training, eta: float) -> list[float]:
    return sorted(
        {
            r["test_burst_length"]
            for r in tests
            if _training(r) == training and r["test_mechanism"] == "burst" and r["test_eta"] == eta
        }
    )


def _training_columns(training: Training) -> dict:
    task, mech, length, eta, sigma = training
    return dict(task=task, train_mechanism=mech, train_burst_length=length, train_eta=eta, train_sigma=sigma)


def claims(tests: list[dict]) -> list[dict]:
    """BI against each method under every test setting, and the degradation from the
    shortest to the longest burst (at the training η), each with its bootstrap interval."""
    out = []
    for key, metric, _, sign in METRICS:
        values = per_seed(tests, key)
        for (*training, method, test_mech, test_eta, length), theirs in sorted(values.items(), key=_order):
            ours = values.get((*training, "bi", test_mech, test_eta, length))
            if method == "bi" or not ours:
                continue
            diff, low, high, _ = stats.difference(ours, theirs)
            verdict = stats.verdict(*sorted((sign * low, sign * high)))  # positive = the claim's direction
            claim = f"bi {'>' if sign > 0 else '<'} {method}"
            out.append(
                _training_columns(Training(*training))
                | dict(claim=claim, metric=metric)
                | dict(test_mechanism=test_mech, test_eta=test_eta, test_burst_length=length)
                | dict(difference=diff, ci_low=low, ci_high=high, verdict=verdict)
                | dict(rank_p=stats.rank_test(ours, theirs))
            )
    values = per_seed(tests, "reward_mean")
    for training in sorted({_training(r) for r in tests}, key=str):
        lengths = _burst_lengths(tests, training, training.eta)
        if len(lengths) < 2:
            continue
        short, long = lengths[0], lengths[-1]

        def drop(method, short=short, long=long, training=training):  # per seed: reward(short) − reward(long)
            a = values.get((*training, method, "burst", training.eta, short), [])
            b = values.get((*training, method, "burst", training.eta, long), [])
            return np.asarray(a) - np.asarray(b) if len(a) == len(b) and a else None

        ours = drop("bi")
        for method in METHODS:
            theirs = drop(method)
            if method == "bi" or ours is None or theirs is None:
                continue
            diff, low, high, verdict = stats.difference(theirs, ours)
            out.append(
                _training_columns(training)
                | dict(claim=f"bi degrades less than {method}", metric=f"reward drop L={short:g} to L={long:g}")
                | dict(test_mechanism="burst", test_eta=training.eta, test_burst_length=long)
                | dict(difference=diff, ci_low=low, ci_high=high, verdict=verdict)
                | dict(rank_p=stats.rank_test(theirs, ours))
            )
    return out


def figure(tests: list[dict], training: Training, path: str) -> bool:
    """Reward and imputation MSE against L (burst, at the training η) and against η (dead)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in tests if _training(r) == training]
    lengths = _burst_lengths(tests, training, training.eta)
    dead = sorted({r["test_eta"] for r in rows if r["test_mechanism"] == "dead"})
    if not lengths and not dead:
        return False
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(2, 2, figsize=(9.0, 6.0), squeeze=False)
    for row_axes, (key, _, label, _) in zip(axes, METRICS, strict=True):
        values = per_seed(rows, key)
        for ax, mechanism, xs in ((row_axes[0], "burst", lengths), (row_axes[1], "dead", dead)):
            for method in methods:
                test = [(mechanism, training.eta, x) if mechanism == "burst" else (mechanism, x, None) for x in xs]
                points = [(x, values.get((*training, method, *t))) for x, t in zip(xs, test, strict=True)]
                points = [(x, stats.interval(v)) for x, v in points if v]
                if not points:
                    continue
                x, (mean, low, high) = np.asarray([p[0] for p in points]), np.asarray([p[1] for p in points]).T
                ax.plot(x, mean, marker="o", label=f"{method.upper()}-PPO")
                ax.fill_between(x, low, high, alpha=0.15)
            if mechanism == "burst":
                ax.set_xscale("log")
                ax.set_xlabel(f"test burst length L (η = {training.eta:g}; L = 1 is MCAR)")
            else:
                ax.set_xlabel("test η, dead sensors (whole episode)")
            ax.set_ylabel(label)
    task, mech, length, eta, sigma = training
    mech = mech if length is None else f"{mech} L={length:g}"
    fig.suptitle(f"{task}: trained under {mech} η={eta:g} σ={sigma:g}; mean over seeds, bootstrap 95% band")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def figure_name(training: Training, trainings: list[Training]) -> str:
    """``mismatch_<task>.png``, with the training setting in the name when a task has several."""
    task, mech, length, eta, sigma = training
    if sum(t[0] == task for t in trainings) == 1:
        return f"mismatch_{task}.png"
    mech = mech if length is None else f"{mech}{length:g}"
    return f"mismatch_{task}_{mech}_eta{eta:g}_sigma{sigma:g}.png"


def report_lines(found: list[dict]) -> list[str]:
    """The claims as a markdown section for ``report.md`` (none: no lines)."""
    if not found:
        return []
    lines = [
        "## Training and testing differ (`mismatch_claims.csv`)",
        "",
        "| task | trained under | claim | tested under | difference [95% CI] | verdict | rank p |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in found:
        train_length = "" if c.get("train_burst_length") is None else f" L={c['train_burst_length']:g}"
        trained = f"{c['train_mechanism']}{train_length} η={c['train_eta']:g} σ={c['train_sigma']:g}"
        length = "" if c["test_burst_length"] is None else f" L={c['test_burst_length']:g}"
        tested = f"{c['test_mechanism']} η={c['test_eta']:g}{length}"
        diff = f"{c['difference']:+.4g} [{c['ci_low']:+.4g}, {c['ci_high']:+.4g}]"
        claim = f"{c['claim']} ({c['metric']})"
        lines.append(f"| {c['task']} | {trained} | {claim} | {tested} | {diff} | {c['verdict']} | {c['rank_p']:.2g} |")
    return ["", *lines]


def write_all(out: str, tests: list[dict], write_csv) -> tuple[list[str], list[str]]:
    """tests.csv, mismatch_claims.csv and the figures into ``out``; returns the figures'
    names and the report's lines."""
    if not tests:
        return [], []
    found = claims(tests)
    write_csv(os.path.join(out, "tests.csv"), tests)
    write_csv(os.path.join(out, "mismatch_claims.csv"), found)
    trainings = sorted({_training(r) for r in tests}, key=str)
    names = []
    for training in trainings:
        name = figure_name(training, trainings)
        if figure(tests, training, os.path.join(out, name)):
            names.append(name)
    return names, report_lines(found)
