"""The sweep's tables and figures, from the per-program JSON files that ``experiments.sweep`` writes.

    python -m experiments.sweep --report --out DIR        # (re)draw everything in DIR

Writes into DIR:
  runs.csv        one row per run (task, method, η, σ, seed, best evaluation reward and its
                  step, the best parameters' 10-episode reward mean ± std, imputation MSE,
                  belief NLL (mean and median over steps) and ±2σ coverage, steps/s)
  curves.csv.gz   every evaluation during training (task, method, η, σ, seed, env_steps, reward)
  train_curves.csv.gz  the training episode return every ``sweep.TRAIN_CURVE_EVERY`` updates
                  (both gzipped CSVs: ``pandas.read_csv`` and ``zcat`` read them as they are)
  execution.csv   seconds per episode, one env: agent + env, and the agent alone
  fig2_<task>.png   episode reward per setting and method (the paper's Fig. 2)
  figB1_<task>.png  imputation MSE per setting and method (the paper's Fig. B1)
  clean_<task>.png  the clean setting's evaluation curves (bi, ei, ppo) against the
                  paper's threshold and its PPO's maximum
  episode_<task>.png  one BI-PPO episode: true state, observations (missing steps marked),
                  belief mean ± 2σ, for the three dimensions that vary most
  table1.md       clean observations: maximum reward within the run's steps and steps to the
                  paper's threshold, for bi, ei, ppo and ACKTR (``ppo`` with ``optimizer=kfac``),
                  next to the paper's Table 1 (over several folders: ``experiments.table1``)
  claims.csv      the paper's pairwise claims per task (task, claim, metric, difference,
                  ci_low, ci_high, verdict, rank_p): ``report.orderings``
  tests.csv, mismatch_claims.csv, mismatch_<task>.png  with ``sweep --test``: the best
                  parameters under other corruptions (``experiments.mismatch``)
  report.md       setup, the tables above and the paper's orderings checked task by task
  table.txt       the short table printed at the end of a sweep

Bars and their error bars pool every seed's executed episodes: mean and ±1 std over
seeds × episodes (the paper: ±1 std of 10 episodes of one model per setting).
"""

from __future__ import annotations

import csv
import glob
import gzip
import io
import json
import math
import os
from collections import defaultdict

import numpy as np

from experiments import mismatch, stats

FIGURE_METHODS = ("fa", "bmi", "ei", "dr", "adr", "bi")
TABLE_METHODS = ("bi", "ei", "ppo", "acktr")
# Each Table 1 column's prefix in paper_table1.csv
PAPER_COLUMNS = {"bi": "bi_ppo", "ei": "ei_ppo", "ppo": "ppo", "acktr": "acktr"}
# The paper's orderings under corruption (§Experiments, "Episode Rewards"), as pairs (a, b)
# meaning "a above b": BI-PPO above every other method; DR/ADR above EI; BMI above FA.
PAPER_ORDER = (
    ("bi", "ei"),
    ("bi", "dr"),
    ("bi", "adr"),
    ("bi", "bmi"),
    ("bi", "fa"),
    ("dr", "ei"),
    ("adr", "ei"),
    ("bmi", "fa"),
)
PAPER_TABLE1 = os.path.join(os.path.dirname(__file__), "paper_table1.csv")


def table1_method(program: dict) -> str:
    """The Table 1 column a program fills: its method, but ``acktr`` for the PPO trainer
    with the K-FAC optimizer (``optimizer=kfac``: ACKTR's update, run by the sweep as
    ``ppo``)."""
    if program["method"] == "ppo" and program.get("config", {}).get("optimizer") == "kfac":
        return "acktr"
    return program["method"]


def table1_points(programs: list[dict], key: str) -> list[dict]:
    """Every program's ``key`` points (``"curves"``, ``"train_curves"``), each under its
    Table 1 column's name (``table1_method``)."""
    return [dict(c, method=table1_method(p)) for p in programs for c in p.get(key, [])]


def stored_path(path: str) -> str:
    """``path``, or ``path + ".gz"`` where only the gzipped file is there: results folders
    keep large files gzipped, and a command naming ``hopper_ppo.json`` reads
    ``hopper_ppo.json.gz``."""
    if not os.path.exists(path) and os.path.exists(path + ".gz"):
        return path + ".gz"
    return path


def read_json(path: str):
    """A JSON file, gzipped or not: results folders keep a program's large JSON as
    ``<task>_<method>.json.gz`` (17x smaller), as ``gzip -9`` leaves it (``stored_path``)."""
    path = stored_path(path)
    with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
        return json.load(f)


def load(out: str) -> tuple[dict, list[dict]]:
    """(summary.json or {}, every program's result) from a sweep folder, its results as
    ``<name>.json`` or ``<name>.json.gz`` (the plain file when both are there)."""
    summary = {}
    if os.path.exists(os.path.join(out, "summary.json")):
        summary = read_json(os.path.join(out, "summary.json"))
    paths = {p[: -len(".gz")]: p for p in glob.glob(os.path.join(out, "*.json.gz"))}
    paths |= {p: p for p in glob.glob(os.path.join(out, "*.json"))}
    programs = []
    for name, path in sorted(paths.items()):
        if os.path.basename(name) == "summary.json":
            continue
        data = read_json(path)
        # a program's result, not another tool's JSON (prior_conditioning writes a list)
        if isinstance(data, dict) and {"rows", "curves", "task", "method"} <= data.keys():
            programs.append(data)
    return summary, programs


def write_csv(path: str, rows: list[dict]) -> None:
    """``rows`` as a CSV, gzipped where ``path`` ends in ``.gz`` (``gzip -n``'s stream: no
    name or time in it, so a redrawn file is byte-equal when its rows are)."""
    if not rows:
        return
    # Every key of every row, in first-seen order: programs written by different versions
    # of the sweep (a column added since) share one CSV, their missing cells left empty.
    fields = list(dict.fromkeys(key for row in rows for key in row))
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=fields, restval="")
    writer.writeheader()
    writer.writerows(rows)
    data = text.getvalue().encode("utf-8")
    with open(path, "wb") as raw:
        if not path.endswith(".gz"):
            raw.write(data)
            return
        # one write of the whole text: the deflate stream depends on how it is fed
        with gzip.GzipFile(fileobj=raw, mode="wb", filename="", mtime=0) as packed:
            packed.write(data)


def pooled(rows: list[dict], mean_key: str, std_key: str | None) -> tuple[float, float]:
    """Mean and std over all episodes of several runs, from each run's mean and std
    (equal episode counts): var = mean(std² + mean²) − mean², the law of total variance."""
    means = np.array([r[mean_key] for r in rows], float)
    stds = np.array([r[std_key] for r in rows], float) if std_key else np.zeros_like(means)
    grand = float(means.mean())
    var = float(np.mean(stds**2 + means**2) - grand**2)
    return grand, math.sqrt(max(var, 0.0))


def by_setting(rows: list[dict]) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["task"], r["method"], r["eta"], r["sigma"])].append(r)
    return groups


def corrupted_settings(rows: list[dict], task: str) -> list[tuple[float, float]]:
    """The (η, σ) of a task's grid, in the paper's order (σ within η); the clean one excluded."""
    settings = {(r["eta"], r["sigma"]) for r in rows if r["task"] == task and r["method"] != "ppo"}
    return sorted(s for s in settings if s != (0.0, 0.0))


def bar_figure(rows: list[dict], task: str, mean_key: str, std_key: str | None, ylabel: str, path: str) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = corrupted_settings(rows, task)
    groups = by_setting(rows)
    methods = [m for m in FIGURE_METHODS if any((task, m, *s) in groups for s in settings)]
    if not settings or not methods:
        return False
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(settings)), 3.6))
    for j, method in enumerate(methods):
        xs, heights, errors = [], [], []
        for i, s in enumerate(settings):
            if (task, method, *s) in groups:
                mean, std = pooled(groups[(task, method, *s)], mean_key, std_key)
                xs.append(i + (j - (len(methods) - 1) / 2) * width)
                heights.append(mean)
                errors.append(std)
        ax.bar(xs, heights, width, yerr=errors, capsize=2, label=method.upper() + "-PPO")
    ax.set_xticks(range(len(settings)))
    ax.set_xticklabels([f"η={e:g}\nσ={s:g}" for e, s in settings])
    ax.set_ylabel(ylabel)
    ax.set_title(task)
    ax.legend(fontsize=7, ncol=len(methods), loc="upper center", bbox_to_anchor=(0.5, -0.18))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def clean_curve_figure(curves: list[dict], task: str, path: str) -> bool:
    """The clean setting's evaluation curves of Table 1's methods (seed mean ± 1 std over
    seeds), with the paper's threshold and its PPO's maximum reward as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in TABLE_METHODS if _clean(curves, task, m)]
    if not methods:
        return False
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for method in methods:
        steps, values = _by_step(_clean(curves, task, method), "eval_reward")
        mean, std = np.asarray([np.mean(v) for v in values]), np.asarray([np.std(v) for v in values])
        label = {"ppo": "PPO (oracle)", "acktr": "ACKTR"}.get(method, f"{method.upper()}-PPO")
        ax.plot(steps, mean, label=f"{label}, {len(values[0])} seeds")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    paper = read_paper_table().get(task)
    if paper:
        ax.axhline(float(paper["threshold"]), color="k", ls=":", lw=1, label="paper's threshold")
        ax.axhline(float(paper["ppo_max_reward"]), color="k", ls="--", lw=1, label="paper's PPO, max (Gym)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation reward (clean)")
    ax.set_title(task)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def episode_figure(npz_path: str, task: str, setting: dict, path: str, steps: int = 200) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.load(npz_path) as data:
        trace = {k: data[k] for k in data.files}
    if np.all(np.isnan(trace["belief_mean"])):
        return False
    length = int(trace["alive"].sum())
    t = np.arange(min(steps, length))
    clean, obs, mask = trace["clean"][t], trace["obs"][t], trace["mask"][t]
    mean, std = trace["belief_mean"][t], trace["belief_std"][t]
    dims = np.argsort(-clean.std(0))[:3]
    fig, axes = plt.subplots(len(dims), 1, figsize=(8, 2.0 * len(dims)), sharex=True)
    for ax, d in zip(np.atleast_1d(axes), dims, strict=True):
        ax.fill_between(t, mean[:, d] - 2 * std[:, d], mean[:, d] + 2 * std[:, d], alpha=0.3, label="belief ±2σ")
        ax.plot(t, clean[:, d], "k-", lw=1, label="true state")
        ax.plot(t, mean[:, d], "C0-", lw=1, label="belief mean")
        seen = mask[:, d]
        ax.plot(t[seen], obs[seen, d], "C1.", ms=3, label="observed")
        lo = min(clean[:, d].min(), (mean[:, d] - 2 * std[:, d]).min())
        ax.plot(t[~seen], np.full((~seen).sum(), lo), "r|", ms=6, label="missing")
        ax.set_ylabel(f"s[{d}]")
    np.atleast_1d(axes)[0].legend(fontsize=7, ncol=5, loc="upper right")
    np.atleast_1d(axes)[0].set_title(
        f"BI-PPO on {task}, η={setting['eta']:g}, σ={setting['sigma']:g} (seed {setting['seed']}, best parameters)"
    )
    np.atleast_1d(axes)[-1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def read_paper_table() -> dict[str, dict]:
    with open(PAPER_TABLE1) as f:
        return {row["task"]: row for row in csv.DictReader(f)}


def _by_step(points: list[dict], key: str) -> tuple[list[int], list[list[float]]]:
    """(the env steps in order, each step's ``key`` values over seeds)."""
    per_step: dict[int, list[float]] = defaultdict(list)
    for c in points:
        per_step[c["env_steps"]].append(c[key])
    steps = sorted(per_step)
    return steps, [per_step[s] for s in steps]


def _first_step_over(points: list[dict], key: str, threshold: float) -> float:
    """The first env step at which the seed-mean of ``key`` reaches ``threshold`` (inf if never)."""
    steps, values = _by_step(points, key)
    return next((s for s, v in zip(steps, values, strict=True) if np.mean(v) >= threshold), math.inf)


def _clean(points: list[dict], task: str, method: str) -> list[dict]:
    """The points of (task, method) in the clean setting (η = σ = 0)."""
    return [c for c in points if (c["task"], c["method"], c["eta"], c["sigma"]) == (task, method, 0.0, 0.0)]


def table1(rows: list[dict], curves: list[dict], train_curves: list[dict] = ()) -> list[dict]:
    """Clean observations, per (task, method): the maximum of the seed-mean evaluation curve,
    the first env step at which it reaches the paper's threshold (inf if never), and the
    median over seeds of each seed's best evaluation with its bootstrap 95% interval, and
    the first step at which the seed-mean training episode return reaches the threshold."""
    paper = read_paper_table()
    out = []
    for task in sorted({r["task"] for r in rows}):
        for method in TABLE_METHODS:
            points = _clean(curves, task, method)
            if not points:
                continue
            _, values = _by_step(points, "eval_reward")
            curve = [float(np.mean(v)) for v in values]
            threshold = float(paper[task]["threshold"]) if task in paper else math.nan
            seeds = len(values[0])
            entry = dict(task=task, method=method, seeds=seeds, max_reward=max(curve), threshold=threshold)
            best = defaultdict(lambda: -math.inf)  # each seed's best evaluation
            for c in points:
                best[c["seed"]] = max(best[c["seed"]], c["eval_reward"])
            median, low, high = stats.interval(list(best.values()), np.median)
            entry.update(median_best=median, median_best_low=low, median_best_high=high)
            # the same threshold on the training episodes' return (Baselines' logged curve)
            train = _clean(train_curves, task, method)
            entry["train_steps_to_threshold"] = (
                _first_step_over(train, "train_return", threshold) if train else math.nan
            )
            entry["steps_to_threshold"] = _first_step_over(points, "eval_reward", threshold)
            key = PAPER_COLUMNS[method]
            if task in paper:
                entry["paper_max_reward"] = float(paper[task][f"{key}_max_reward"])
                entry["paper_ksteps_to_threshold"] = float(paper[task][f"{key}_ksteps_to_threshold"])
            out.append(entry)
    return out


# Fig. B1's ordering of imputation MSE (lower is better): BI below EI below FA.
PAPER_MSE_ORDER = (("bi", "ei"), ("ei", "fa"), ("bi", "fa"))


def seed_values(rows: list[dict], key: str, setting: str = "corrupted") -> list[float]:
    """One value of ``key`` per seed, seeds in order: with ``setting="corrupted"`` each seed's
    mean over the settings with η > 0; ``"clean"`` the run of η = σ = 0; ``"ETA,SIGMA"`` the
    run of that setting. Non-finite values are left out."""
    if setting == "corrupted":
        chosen = [r for r in rows if r["eta"] > 0]
    else:
        eta, sigma = (0.0, 0.0) if setting == "clean" else (float(v) for v in setting.split(","))
        chosen = [r for r in rows if math.isclose(r["eta"], eta) and math.isclose(r["sigma"], sigma)]
    by_seed: dict[int, list[float]] = defaultdict(list)
    for r in chosen:
        if key not in r:
            raise ValueError(f"key={key!r} is not a column of the rows; they have {sorted(r)}")
        if math.isfinite(r[key]):
            by_seed[r["seed"]].append(r[key])
    return [float(np.mean(by_seed[s])) for s in sorted(by_seed)]


def _per_seed_means(rows: list[dict], task: str, method: str, key: str) -> list[float]:
    """Each seed's mean of ``key`` over the corrupted settings (η > 0), seeds in order."""
    return seed_values([r for r in rows if r["task"] == task and r["method"] == method], key)


def orderings(rows: list[dict]) -> list[dict]:
    """Per task, each of the paper's pairwise claims on the corrupted settings (η > 0): the
    difference of the per-seed means, a bootstrap 95% interval over seeds and a verdict
    (``experiments.stats.difference``). Rewards: ``a > b`` holds when mean(a) − mean(b) is
    above 0; imputation MSE: ``a < b`` holds when mean(b) − mean(a) is above 0, the
    difference then reported as mean(a) − mean(b) with its interval. ``rank_p``: the
    two-sided Mann–Whitney p-value of the same per-seed means (``stats.rank_test``)."""
    out = []
    for task in sorted({r["task"] for r in rows}):
        claims = [(a, b, "reward_mean", f"{a} > {b}", 1.0) for a, b in PAPER_ORDER]
        claims += [(a, b, "imputation_mse_mean", f"{a} < {b}", -1.0) for a, b in PAPER_MSE_ORDER]
        for a, b, key, claim, sign in claims:
            sa, sb = _per_seed_means(rows, task, a, key), _per_seed_means(rows, task, b, key)
            if not sa or not sb:
                continue
            diff, low, high, _ = stats.difference(sa, sb)
            # the verdict on the signed difference (positive = the claim's direction)
            verdict = stats.verdict(*sorted((sign * low, sign * high)))
            metric = "reward" if key == "reward_mean" else "imputation_mse"
            out.append(
                dict(
                    task=task,
                    claim=claim,
                    metric=metric,
                    a_mean=float(np.mean(sa)),
                    b_mean=float(np.mean(sb)),
                    seeds=f"{len(sa)}/{len(sb)}",
                    difference=diff,
                    ci_low=low,
                    ci_high=high,
                    verdict=verdict,
                    rank_p=stats.rank_test(sa, sb),
                )
            )
    return out


def _seconds(entry: dict, key: str) -> str:
    return f"{entry[key]:.3f}" if key in entry else "— (not measured)"


def _fmt_steps(x: float) -> str:
    if math.isnan(x):
        return "—"
    return "∞" if math.isinf(x) else f"{x / 1e3:,.0f}k"


def write_all(out: str) -> None:
    summary, programs = load(out)
    rows = [r for p in programs for r in p["rows"]]
    curves = [c for p in programs for c in p["curves"]]
    train_curves = [c for p in programs for c in p.get("train_curves", [])]  # since 2026-12-23
    execution = [p["execution"] | {"device": summary.get("device", "")} for p in programs]
    write_csv(os.path.join(out, "runs.csv"), rows)
    # The two long ones gzipped (a grid's train_curves.csv is ~1 MB, 8x less gzipped): what a
    # GPU call carries, results folders included, is bounded. A plain one left by an older
    # report is replaced.
    for name, points in (("curves.csv", curves), ("train_curves.csv", train_curves)):
        write_csv(os.path.join(out, name + ".gz"), points)
        if points and os.path.exists(os.path.join(out, name)):
            os.remove(os.path.join(out, name))
    write_csv(os.path.join(out, "execution.csv"), execution)
    figures = []
    table1_curves = table1_points(programs, "curves")  # ACKTR's programs under its own name
    sampled = [r for r in rows if "sampled_imputation_mse_mean" in r]  # programs run with --sampled-episodes
    for task in sorted({r["task"] for r in rows}):
        if bar_figure(rows, task, "reward_mean", "reward_std", "episode reward", os.path.join(out, f"fig2_{task}.png")):
            figures.append(f"fig2_{task}.png")
        mse = os.path.join(out, f"figB1_{task}.png")
        if bar_figure(rows, task, "imputation_mse_mean", "imputation_mse_std", "imputation MSE (normalized)", mse):
            figures.append(f"figB1_{task}.png")
        label = "imputation MSE, sampled actions (normalized)"
        mse = os.path.join(out, f"figB1_sampled_{task}.png")
        if sampled and bar_figure(
            sampled, task, "sampled_imputation_mse_mean", "sampled_imputation_mse_std", label, mse
        ):
            figures.append(f"figB1_sampled_{task}.png")
        if clean_curve_figure(table1_curves, task, os.path.join(out, f"clean_{task}.png")):
            figures.append(f"clean_{task}.png")
        bi = next((p for p in programs if p["task"] == task and p["method"] == "bi"), None)
        npz = os.path.join(out, f"{task}_bi_episode.npz")
        if (
            bi
            and os.path.exists(npz)
            and episode_figure(npz, task, bi["trace_setting"], os.path.join(out, f"episode_{task}.png"))
        ):
            figures.append(f"episode_{task}.png")
    mismatch_figures, mismatch_lines = mismatch.write_all(
        out, [t for p in programs for t in mismatch.program_tests(p)], write_csv
    )
    figures += mismatch_figures
    table = table1(rows, table1_curves, table1_points(programs, "train_curves"))
    order = orderings(rows)
    claim_columns = ("task", "claim", "metric", "difference", "ci_low", "ci_high", "verdict", "rank_p")
    write_csv(os.path.join(out, "claims.csv"), [{k: o[k] for k in claim_columns} for o in order])
    lines = _report_lines(summary, programs, rows, table, order, execution, figures) + mismatch_lines
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(out, "table1.md"), "w") as f:
        f.write("\n".join(table1_lines(table)) + "\n")
    with open(os.path.join(out, "table.txt"), "w") as f:
        f.write("\n".join(_short_table(summary, programs, rows)) + "\n")


def table1_lines(table: list[dict]) -> list[str]:
    lines = [
        "| task | method | seeds | max reward | paper | steps to threshold | paper | threshold "
        "| median best [95% CI] | median ≥ threshold | steps to threshold, training return |",
        "|" + "---|" * 11,
    ]
    for t in table:
        paper_steps = t.get("paper_ksteps_to_threshold", math.nan) * 1e3
        reached = "yes" if t["median_best"] >= t["threshold"] else "no"
        lines.append(
            f"| {t['task']} | {t['method']} | {t['seeds']} | {t['max_reward']:.1f} "
            f"| {t.get('paper_max_reward', math.nan):g} "
            f"| {_fmt_steps(t['steps_to_threshold'])} | {_fmt_steps(paper_steps)} | {t['threshold']:g} "
            f"| {t['median_best']:.1f} [{t['median_best_low']:.1f}, {t['median_best_high']:.1f}] | {reached} "
            f"| {_fmt_steps(t.get('train_steps_to_threshold', math.nan))} |"
        )
    return lines


def _short_table(summary: dict, programs: list[dict], rows: list[dict]) -> list[str]:
    head = f"{summary.get('device', '?')}, jax {summary.get('jax', '?')}, wall {summary.get('wall_s', math.nan):.0f} s"
    lines = [
        head,
        f"{'program':<34}{'runs':>5}{'compile s':>10}{'run s':>8}{'steps/s':>11}{'reward (η>0)':>14}{'mse':>8}",
    ]
    not_finite = []
    for p in programs:
        mine = [r for r in rows if r["task"] == p["task"] and r["method"] == p["method"]]
        corrupted = [r for r in mine if r["eta"] > 0] or mine
        reward = np.mean([r["reward_mean"] for r in corrupted])
        mse = np.mean([r["imputation_mse_mean"] for r in corrupted])
        lines.append(
            f"{p['name']:<34}{p['num_runs']:>5}{p['compile_s']:>10.0f}{p['run_s']:>8.0f}"
            f"{p['steps_per_s_total']:>11,.0f}{reward:>14.1f}{mse:>8.3f}"
        )
        broken = sum(not r.get("finite", True) for r in mine)
        if broken:
            count = f"{broken} of {p['num_runs']} runs"
            not_finite.append(f"{p['name']:<34} NOT FINITE: {count} (runs.csv's finite column)")
    lines += not_finite
    for entry in summary.get("programs", []):
        if "error" in entry:
            lines.append(f"{entry['name']:<34} {entry['error']}")
    return lines


def _learning_rates(programs) -> str:
    """``0.0003``, or each task's where they differ (a layout's ``TASK_OVERRIDES``):
    ``hopper 0.0003, swimmer 0.0001``."""
    by_task = {p["config"]["env"]: p["config"]["learning_rate"] for p in programs}
    if len(set(by_task.values())) == 1:
        return f"{next(iter(by_task.values())):g}"
    return ", ".join(f"{task} {lr:g}" for task, lr in by_task.items())


def _report_lines(summary, programs, rows, table, order, execution, figures) -> list[str]:
    lines = ["# Sweep report", ""]
    if programs:
        c = programs[0]["config"]
        lines += [
            f"- device: {summary.get('device', '?')}, jax {summary.get('jax', '?')}, date {summary.get('date', '?')}, "
            f"commit {summary.get('git_commit', '?')}",
            f"- command: `{summary.get('command', '?')}`",
            f"- per run: {programs[0]['steps_per_run']:,} env steps; {c['num_envs']} envs × {c['unroll_length']} steps "
            f"per update, {c['num_minibatches']} minibatches, {c['update_epochs']} epochs, "
            f"sequences of {c['seq_len']}; learning rate {_learning_rates(programs)}; "
            f"mechanism {c['mechanism']}; evaluation of {c['num_eval_envs']} episodes every {c['eval_every']} updates; "
            f"best parameters executed for {summary.get('episodes', '?')} deterministic episodes; "
            f"{summary.get('seeds', '?')} seed(s)",
            "",
        ]
    lines += ["## Programs", "", "```", *_short_table(summary, programs, rows), "```", ""]
    lines += [
        "## The paper's claims (per-seed means over η > 0; difference a − b, bootstrap 95% interval over seeds;"
        " rank p: two-sided Mann–Whitney)",
        "",
    ]
    if order:
        lines += [
            "| task | claim | metric | a | b | seeds | difference [95% CI] | verdict | rank p |",
            "|" + "---|" * 9,
        ]
        lines += [
            f"| {o['task']} | {o['claim']} | {o['metric']} | {o['a_mean']:.4g} | {o['b_mean']:.4g} | {o['seeds']} "
            f"| {o['difference']:+.4g} [{o['ci_low']:+.4g}, {o['ci_high']:+.4g}] | {o['verdict']} | {o['rank_p']:.2g} |"
            for o in order
        ]
    else:
        lines.append("(not enough methods ran to check any)")
    lines += ["", "## Table 1 (clean observations: η = 0, σ = 0)", "", *table1_lines(table), ""]
    lines += [
        "## Execution time per episode (one env, best parameters)",
        "",
        "| task | method | η | σ | agent + env s | agent alone s |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {e['task']} | {e['method']} | {e['eta']:g} | {e['sigma']:g} | {_seconds(e, 'episode_s')} "
        f"| {_seconds(e, 'model_s')} |"
        for e in execution
    ]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return lines
