"""``benchmarks.parity_curves``: our oracle and Brax's PPO, N seeds a side, and the test of a gap.

The analysis on made-up curves (the bootstrap interval and the rank test, only where both sides
evaluated), the settings' arithmetic, and (slow) the whole path at tiny sizes on the CPU.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from benchmarks import brax_ppo
from benchmarks.parity_curves import brax_settings, epoch_updates, gap, late_gap, main


def curves(ours: list[list[float]], brax: list[list[float]], steps=(100, 200, 300)) -> list[dict]:
    """Rows of curves.csv: ours[seed][checkpoint], brax[seed][checkpoint]."""
    rows = []
    for impl, runs in (("ours", ours), ("brax", brax)):
        for seed, run in enumerate(runs):
            rows += [
                dict(task="t", impl=impl, seed=seed, env_steps=s, eval_reward=r)
                for s, r in zip(steps, run, strict=True)
            ]
    return rows


def test_the_gap_is_tested_where_both_sides_evaluated():
    rows = curves([[1, 5, 9], [2, 6, 10], [3, 7, 11]], [[1, 1, 1], [2, 2, 2], [3, 3, 3]])
    rows.append(dict(task="t", impl="ours", seed=0, env_steps=400, eval_reward=50.0))  # Brax never got there
    table = gap(rows)
    assert [r["env_steps"] for r in table] == [100, 200, 300]
    first, _, last = table
    assert first["difference"] == 0 and first["verdict"] == "undecided"
    assert last["difference"] == 8 and last["verdict"] == "holds" and last["ci_low"] > 0
    expected = mannwhitneyu([9, 10, 11], [1, 2, 3], alternative="two-sided").pvalue
    assert last["mann_whitney_p"] == pytest.approx(expected)


def test_the_late_gap_compares_each_seeds_mean_over_the_last_third():
    ours = [[0, 0, 10], [0, 0, 12], [0, 0, 14]]
    brax = [[5, 5, 20], [5, 5, 22], [5, 5, 24]]
    late = late_gap(curves(ours, brax))
    assert late["env_steps"] == [300]
    assert late["difference"] == pytest.approx(-10) and late["verdict"] == "fails"


def test_the_settings_hold_whole_updates_in_every_epoch():
    settings = brax_settings("ant", 20_000_000, 21)
    per_update = 5 * 2048 * 32  # Brax's Ant: unroll × batch × minibatches
    assert settings["num_timesteps"] % (20 * per_update) == 0
    assert abs(settings["num_timesteps"] - 20_000_000) <= 10 * per_update
    assert epoch_updates(settings) == settings["num_timesteps"] // (20 * per_update)
    assert brax_settings("halfcheetah", 20_000_000, 21)["discounting"] == brax_ppo.PUBLISHED_HALFCHEETAH["discounting"]
    assert brax_settings("hopper", 20_000_000, 21)["discounting"] == brax_ppo.PUBLISHED_ANT["discounting"]


@pytest.mark.slow  # compiles our vmapped trainer and Brax's twice
def test_both_trainers_train_every_seed_and_are_scored_at_the_same_steps(tmp_path):
    main(["--tiny", "--seeds", "2", "--num-evals", "4", "--out", str(tmp_path)])
    with open(tmp_path / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    steps = {impl: sorted({int(r["env_steps"]) for r in rows if r["impl"] == impl}) for impl in ("ours", "brax")}
    assert steps["ours"] == steps["brax"] == [64, 128, 192]  # 3 epochs of one 64-step update
    for impl in ("ours", "brax"):
        seeds = {int(r["seed"]) for r in rows if r["impl"] == impl}
        assert seeds == {0, 1}, impl
        assert all(np.isfinite(float(r["eval_reward"])) for r in rows if r["impl"] == impl)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ours"]["config"]["preset"] == "brax" and summary["late_gap"]["verdict"] in (
        "holds",
        "fails",
        "undecided",
    )
    assert (tmp_path / "gap.csv").exists() and (tmp_path / "curves.png").exists()
