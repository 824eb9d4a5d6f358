"""bippo_jax.render's self-contained episode page, on a two-body MuJoCo model (no training):
the frames follow the generalized positions, the page embeds everything it shows, and
without an OpenGL backend the failure names what to set."""

import base64
import io
import re

import mujoco
import numpy as np
import pytest
from PIL import Image

from bippo_jax import render
from tests import browser

MODEL = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <geom type="plane" size="3 3 .1" rgba=".8 .8 .8 1"/>
    <body name="box" pos="0 0 .5"><joint name="slide" type="slide" axis="1 0 0"/>
      <geom type="box" size=".2 .2 .2" rgba="1 0 0 1"/></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(MODEL)


def test_frames_follow_the_generalized_positions(model):
    qpos = np.array([[0.0], [0.0], [0.8]])
    frames = render.episode_frames(model, qpos, width=96, height=64)
    assert frames.shape == (3, 64, 96, 3) and frames.dtype == np.uint8
    assert np.array_equal(frames[0], frames[1])  # the same q, the same picture
    red = lambda f: ((f[..., 0] > 150) & (f[..., 1] < 80)).nonzero()[1].mean()  # the box's mean column
    assert red(frames[2]) > red(frames[0]) + 5  # slid along +x: to the right in the default camera


def test_the_animation_keeps_every_frame_and_its_time():
    frames = np.zeros((4, 8, 8, 3), np.uint8)
    frames[1:, 2:5, 2:5] = 255  # frames must differ, or the GIF writer merges them
    frames[2:, 5:, 5:] = 128
    frames[3, 0, 0] = 64
    animation = Image.open(io.BytesIO(render.animation_bytes(frames, 0.05)))
    assert animation.n_frames == 4 and animation.info["duration"] == 50


def test_a_missing_gl_backend_is_named(model, monkeypatch):
    def no_context(*args, **kwargs):
        raise ImportError("no EGL")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    with pytest.raises(render.RenderUnavailable, match="MUJOCO_GL=egl"):
        render.episode_frames(model, np.zeros((1, 1)))


def test_the_page_embeds_the_animation_and_the_plot(model, tmp_path):
    frames = render.episode_frames(model, np.linspace(-0.5, 0.5, 6)[:, None], width=160, height=120)
    plot = io.BytesIO()
    Image.fromarray(np.full((60, 80, 3), 30, np.uint8)).save(plot, format="PNG")
    page = tmp_path / "episode.html"
    page.write_text(render.episode_page("a <box>", render.animation_bytes(frames, 0.04), plot.getvalue()))
    html = page.read_text()
    assert "https://" not in html and "<title>a &lt;box&gt;</title>" in html
    gif = base64.b64decode(re.search(r"data:image/gif;base64,([A-Za-z0-9+/=]+)", html).group(1))
    assert Image.open(io.BytesIO(gif)).n_frames == 6
    assert browser.non_white_fraction(page, tmp_path / "shot.png") > 0.02


def test_without_an_animation_the_page_says_why_and_a_blank_page_reads_blank(tmp_path):
    plot = io.BytesIO()
    Image.fromarray(np.full((4, 4, 3), 255, np.uint8)).save(plot, format="PNG")
    html = render.episode_page("t", None, plot.getvalue(), note="no OpenGL backend: set MUJOCO_GL=egl")
    assert "no OpenGL backend: set MUJOCO_GL=egl" in html and "image/gif" not in html
    blank = tmp_path / "blank.html"
    blank.write_text("<html><body></body></html>")
    assert browser.non_white_fraction(blank, tmp_path / "blank.png") < 0.01  # the check has teeth
