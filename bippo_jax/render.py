"""One executed episode as pictures: a self-contained page, Brax's 3-D viewer and the belief plot.

``episode_page`` is one HTML file that needs nothing else: the episode as an animated image
drawn by MuJoCo's own renderer (``episode_frames``: each step's generalized positions set on
the task's ``mj_model``, ``mj_forward``, one frame from the model's ``track`` camera where it
has one) beside the belief plot, both embedded as base64. Drawing needs an OpenGL backend:
on a machine without a display MuJoCo renders through EGL (``MUJOCO_GL=egl``, which
``bippo_jax`` sets when nothing else is set and no display is there; Mesa's software EGL
serves a CPU-only machine). Without one, ``episode_frames`` raises ``RenderUnavailable``
naming what to install or set.
``episode_html`` writes the episode with Brax's own interactive viewer (``brax.io.html``:
the system and every step's body poses; the viewer's scripts load from cdn.jsdelivr.net
and unpkg.com, so that page needs a network connection to draw).
``belief_figure`` draws, per observed dimension, the true state s_t, the corrupted
observations x_t where they arrived (missing steps marked below the axis) and, for methods
with a belief (BI-PPO), its mean μ_t ± 2σ_t.
All read an ``evaluate.EpisodeTrace`` (``record_episode``); only its first episode is drawn.
"""

from __future__ import annotations

import base64
import html as html_text
import io
from typing import Any, NamedTuple

import numpy as np

MAX_FRAMES = 250  # the animation keeps every k-th step so that a 1000-step episode stays ~1 MB


class RenderUnavailable(RuntimeError):
    """MuJoCo's renderer could not start (no OpenGL backend)."""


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


def belief_figure(trace, path: str, title: str = "", dims: int = 6, steps: int = 200) -> bytes:
    """PNG of the first ``dims`` dimensions over the first ``steps`` steps of the episode,
    written to ``path`` and returned (the page embeds the same bytes).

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
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    with open(path, "wb") as f:
        f.write(buffer.getvalue())
    return buffer.getvalue()


def episode_frames(mj_model, qpos: np.ndarray, width: int = 320, height: int = 240) -> np.ndarray:
    """RGB frames [T, height, width, 3] (uint8) of generalized positions ``qpos`` [T, nq].

    Each frame sets q_t, runs ``mj_forward`` (kinematics) and renders from the model's
    ``track`` camera (Brax's locomotion tasks follow the body's centre of mass with it), else
    its first camera, else MuJoCo's default free camera."""
    import mujoco

    try:
        renderer = mujoco.Renderer(mj_model, height=height, width=width)
    except Exception as err:  # the GL backend's own errors differ: EGL, OSMesa, GLFW
        raise RenderUnavailable(
            f"MuJoCo's renderer could not start ({type(err).__name__}: {err}); on a machine without a "
            "display set MUJOCO_GL=egl (Mesa's EGL, e.g. Debian's libegl-mesa0) or MUJOCO_GL=osmesa "
            "(libosmesa6) before mujoco is imported"
        ) from None
    names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
    camera = names.index("track") if "track" in names else (0 if names else -1)  # else the free camera
    data = mujoco.MjData(mj_model)
    frames = []
    try:
        for q in np.asarray(qpos, np.float64):
            data.qpos[:] = q
            mujoco.mj_forward(mj_model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def animation_bytes(frames: np.ndarray, seconds_per_frame: float) -> bytes:
    """An animated GIF of ``frames`` [T, H, W, 3] that loops, each frame shown for its step's time."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    duration = max(20, round(1000 * seconds_per_frame))  # browsers floor shorter GIF delays
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)
    return buffer.getvalue()


def episode_animation(mj_model, trace, dt: float) -> bytes:
    """The first episode of ``trace`` as an animated GIF, at most ``MAX_FRAMES`` frames."""
    steps = shown_steps(trace)
    if steps.size == 0:
        raise ValueError("the episode has no step to draw")
    stride = -(-steps.size // MAX_FRAMES)
    frames = episode_frames(mj_model, np.asarray(trace.qpos)[steps[::stride]])
    return animation_bytes(frames, dt * stride)


def _data_uri(kind: str, payload: bytes) -> str:
    return f"data:{kind};base64,{base64.b64encode(payload).decode()}"


def episode_page(title: str, animation: bytes | None, plot_png: bytes, note: str = "") -> str:
    """One self-contained HTML page: the animation (or ``note`` in its place) beside the belief plot."""
    if animation is not None:
        left = f'<img id="episode" alt="the episode" src="{_data_uri("image/gif", animation)}">'
    else:
        left = f'<p id="episode">{html_text.escape(note)}</p>'
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html_text.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:1em;background:#fff}}
.row{{display:flex;gap:1em;flex-wrap:wrap;align-items:flex-start}}
img{{max-width:100%}} #episode{{min-width:320px}} figcaption{{color:#555;font-size:90%}}</style></head>
<body><h2>{html_text.escape(title)}</h2>
<div class="row"><figure>{left}<figcaption>one deterministic episode, drawn by MuJoCo's renderer</figcaption></figure>
<figure><img id="belief" alt="the belief" src="{_data_uri("image/png", plot_png)}">
<figcaption>true state, observations that arrived, missing steps, and the belief mean ± 2σ</figcaption></figure></div>
</body></html>
"""
