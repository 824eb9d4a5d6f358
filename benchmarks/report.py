"""Host-side output of the throughput benchmark: run metadata, JSON files, the markdown table, plots."""

from __future__ import annotations

import argparse
import datetime
import functools
import importlib.metadata
import json
import math
import os
import platform
import re
import subprocess
import sys
from typing import Any

import jax

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def git_commit() -> str | None:
    """The commit being run: ``GIT_COMMIT`` when set, else the checkout's HEAD.

    GIT_COMMIT wins: the GPU machine's copy of the tree may carry a stale .git (on
    2026-12-15 it reported f969dd2, dirty, for a run of 411ea10).
    """
    return os.environ.get("GIT_COMMIT") or _git("rev-parse", "HEAD")


def mjx_linesearch_in_use() -> str:
    """MJX's line-search form this process steps its envs with (``bippo_jax.mjx_linesearch``);
    importing ``bippo_jax.envs`` installs it, so a summary written before the first env is
    made still names the form its programs use."""
    from bippo_jax import envs, mjx_linesearch

    return mjx_linesearch.in_use() if envs.MJX_LINESEARCH in mjx_linesearch.CHOICES else envs.MJX_LINESEARCH


def write_summary(path: str | None, summary: dict[str, Any]) -> None:
    """A tool's summary as JSON at ``path`` (nothing without one)."""
    if path:
        with open(path, "w") as f:
            json.dump(summary, f, indent=1)


def env_tool_parser(doc: str, envs: int, steps: int) -> argparse.ArgumentParser:
    """The arguments of a tool that steps one task's batched env: ``--task``, ``--envs``,
    ``--steps`` (defaults ``envs``, ``steps``) and ``--out`` (the summary's JSON)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--task", default="hopper")
    parser.add_argument("--envs", type=int, default=envs)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--out", default=None)
    return parser


def require_positive(parser, args, *names: str) -> None:
    """``parser.error`` naming the first of ``args.<name>`` that is below 1."""
    for name in names:
        if getattr(args, name) < 1:
            parser.error(f"--{name}={getattr(args, name)}: expected a positive integer")


def run_header() -> dict[str, Any]:
    """The fields every experiment summary starts with: UTC date, device kind, jax version,
    commit, XLA_FLAGS as the backends read them, MJX's line-search form (both can change a
    program's speed, ``bippo_jax.mjx_linesearch``) and JAX's default matrix-product precision
    (``JAX_DEFAULT_MATMUL_PRECISION``; "default" is TF32 on recent NVIDIA GPUs and float32 on
    the CPU, so it changes a GPU run's numbers as well as its speed).

    ``metadata`` below is the benchmarks' fuller record (library versions, platform, command).
    """
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "git_commit": git_commit(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "mjx_linesearch": mjx_linesearch_in_use(),
        "matmul_precision": str(jax.config.jax_default_matmul_precision or "default"),
    }


def metadata(config: dict[str, Any]) -> dict[str, Any]:
    """Device, library versions, date, git commit and the benchmark's own config."""
    device = jax.devices()[0]
    status = None if os.environ.get("GIT_COMMIT") else _git("status", "--porcelain")
    return {
        "device": device.platform,
        "device_kind": device.device_kind,
        "num_devices": jax.device_count(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "brax": _version("brax"),
        "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"),
        "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "git_dirty": None if status is None else bool(status),
        "command": sys.argv,
        # XLA_FLAGS as the backends read them (bippo_jax adds its GPU defaults on import) and
        # the threefry lowering, the other of those defaults (a JAX option, not an XLA flag).
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "threefry_gpu_kernel_lowering": bool(jax.config.jax_threefry_gpu_kernel_lowering),
        "mjx_linesearch": mjx_linesearch_in_use(),
        "config": config,
    }


def device_slug(meta: dict[str, Any]) -> str:
    return re.sub(r"[^a-z0-9]+", "-", meta["device_kind"].lower()).strip("-") or meta["device"]


def result_path(out_dir: str, suite: str, meta: dict[str, Any], ext: str) -> str:
    """``<out_dir>/<suite>-<device>-<date>.<ext>`` (date to the second, UTC)."""
    stamp = meta["date"].replace(":", "").replace("+0000", "Z")
    return os.path.join(out_dir, f"{suite}-{device_slug(meta)}-{stamp}.{ext}")


def write_json(path: str, meta: dict[str, Any], suite: str, rows: list[dict[str, Any]], errors: list[str]) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump({**meta, "suite": suite, "rows": rows, "errors": errors}, f, indent=2, allow_nan=True)
    os.replace(tmp, path)


def _fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return format(value, spec)


def markdown_table(suite: str, meta: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    head = (
        f"**{suite}** — {meta['device_kind']}, jax {meta['jax']}, {meta['date']}\n\n"
        "| row | env | D | envs | seeds | steps/s | compile s | × ceiling | × Brax | filter share |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        share = r.get("filter_share")
        share_text = "—" if share is None else f"{share:.0%}"
        if r.get("filter_share_vs_ref") is not None:
            share_text += f" ({r['filter_share_vs_ref']:.0%} vs {r['filter_share_ref']})"
        lines.append(
            f"| {r['name']} | {r['env']} | {r['obs_dim']} | {r['num_envs']} | {r['num_seeds']} "
            f"| {_fmt(r['steps_per_s'], ',.0f')} | {_fmt(r['compile_s'], '.1f')} "
            f"| {_fmt(r['ratio_to_ceiling'], '.3f')} | {_fmt(r['ratio_to_brax'], '.2f')} | {share_text} |"
        )
    return "\n".join(lines)


# x axis of each suite's plot; headline is a bar chart.
PLOT_X = {
    "envs": ("num_envs", "environments"),
    "dims": ("obs_dim", "observation dimension D"),
    "seeds": ("num_seeds", "seeds (vmapped)"),
}


def _abscissa(suite: str, meta: dict[str, Any], row: dict[str, Any]) -> float:
    if suite == "seeds":  # the ceiling ran num_envs × seeds envs: plot it at that many seeds
        return row["num_envs"] * row["num_seeds"] / meta["config"]["seeds_num_envs"]
    return row[PLOT_X[suite][0]]


def plot(suite: str, meta: dict[str, Any], rows: list[dict[str, Any]], path: str) -> None:
    """A PNG of steps/s: bars for the headline, lines over the swept size otherwise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["steps_per_s"] and math.isfinite(r["steps_per_s"])]
    groups = [[r for r in rows if r["kind"] != "filter"], [r for r in rows if r["kind"] == "filter"]]
    groups = [g for g in groups[: 1 if suite == "headline" else 2] if g]
    if not groups:
        return
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 4.5), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        if suite == "headline":
            bars = ax.barh([r["name"] for r in group], [r["steps_per_s"] for r in group])
            ax.invert_yaxis()
            for bar, r in zip(bars, group, strict=True):
                note = f" {r['steps_per_s']:,.0f}"
                if r["ratio_to_brax"] is not None:
                    note += f" ({r['ratio_to_brax']:.2f}× Brax)"
                ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2, note, va="center", fontsize=8)
            ax.set_xscale("log")
            ax.set_xlim(right=30 * max(r["steps_per_s"] for r in group))  # room for the notes
            ax.set_xlabel("env steps / s")
        else:
            label = PLOT_X[suite][1]
            x = functools.partial(_abscissa, suite, meta)
            for name in dict.fromkeys(r["name"] for r in group):
                points = sorted((x(r), r["steps_per_s"]) for r in group if r["name"] == name)
                ax.plot(*zip(*points, strict=True), marker="o", label=name)
            if group[0]["kind"] == "filter":  # the O(D³) guide through the first point
                points = sorted((x(r), r["steps_per_s"]) for r in group if r["name"] == group[0]["name"])
                x0, y0 = points[0]
                ax.plot([p[0] for p in points], [y0 * (x0 / p[0]) ** 3 for p in points], "k:", label="∝ 1/D³")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(label)
            ax.set_ylabel("filtered steps / s" if group[0]["kind"] == "filter" else "env steps / s (all seeds)")
            ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    env = rows[0]["env"] if rows else ""
    fig.suptitle(f"{suite}: {meta['device_kind']}, jax {meta['jax']}, {env if suite != 'dims' else ''}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
