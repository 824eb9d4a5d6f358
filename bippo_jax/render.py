"""One executed episode as pictures: Brax's 3-D viewer page and the belief plot.

``episode_html`` writes the episode with Brax's own viewer (``brax.io.html``: one HTML file
holding the system and every step's body poses; the viewer's scripts load from
cdn.jsdelivr.net and unpkg.com, so the page needs a network connection to draw).
``belief_figure`` draws, per observed dimension, the true state s_t, the corrupted
observations x_t where they arrived (missing steps marked below the axis) and, for methods
with a belief (BI-PPO), its mean μ_t ± 2σ_t.
Both read an ``evaluate.EpisodeTrace`` (``record_episode``); only its first episode is drawn.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class _Frame(NamedTuple):  # what brax.io.json reads of a pipeline state: its bodies' poses x
    x: Any  # brax.base.Transform


def shown_steps(trace) -> np.ndarray:
    """Indices of the first episode's steps whose pose belongs to it: a step that ends the
    episode leaves the auto-reset's pose behind, so it is left out (unless it is the last)."""
    alive = np.asarray(trace.alive, bool)
    after = np.append(alive[1:], True)
    return np.flatnonzero(alive & after)


def episode_html(env, trace) -> str:
    """Brax's viewer page for the first episode of ``trace`` on ``env`` (a Brax env, wrapped or not)."""
    from brax import base
    from brax.io import html

    pos, rot = np.asarray(trace.body_pos), np.asarray(trace.body_rot)
    frames = [_Frame(base.Transform(pos=pos[t], rot=rot[t])) for t in shown_steps(trace)]
    if not frames:
        raise ValueError("the episode has no step to draw")
    return html.render(env.sys, frames)


def belief_figure(trace, path: str, title: str = "", dims: int = 6, steps: int = 200) -> None:
    """PNG of the first ``dims`` dimensions over the first ``steps`` steps of the episode.

    Needs matplotlib (``pip install matplotlib``)."""
    try:
        import matplotlib
    except ImportError:
        raise ImportError("the belief plot needs matplotlib: pip install matplotlib") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = np.flatnonzero(np.asarray(trace.alive, bool))[:steps]
    clean, obs, mask = (np.asarray(getattr(trace, f))[shown] for f in ("clean", "obs", "mask"))
    mean, std = np.asarray(trace.belief_mean)[shown], np.asarray(trace.belief_std)[shown]
    dims = min(dims, clean.shape[1])
    fig, axes = plt.subplots(dims, 1, figsize=(9.0, 1.6 * dims + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(shown, clean[:, i], color="black", lw=1.0, label="true state s_t")
        seen = mask[:, i]
        ax.plot(shown[seen], obs[seen, i], ".", color="tab:blue", ms=3, label="observed x_t")
        low = min(clean[:, i].min(), obs[seen, i].min() if seen.any() else clean[:, i].min())
        ax.plot(shown[~seen], np.full((~seen).sum(), low), "|", color="tab:red", ms=6, label="missing")
        if np.isfinite(mean[:, i]).any():
            ax.plot(shown, mean[:, i], color="tab:green", lw=1.0, label="belief mean μ_t")
            ax.fill_between(shown, mean[:, i] - 2 * std[:, i], mean[:, i] + 2 * std[:, i], color="tab:green", alpha=0.2)
        ax.set_ylabel(f"dim {i}")
    axes[0, 0].legend(fontsize=7, ncol=4, loc="upper right")
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(title or "one executed episode")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
