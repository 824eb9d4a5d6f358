"""A page as a person sees it: headless Chromium's screenshot (tests skip, saying why, where
no Chromium is installed: Debian's `apt-get install chromium`)."""

import shutil
import subprocess

import numpy as np
import pytest


def chromium() -> str:
    """The browser's path, or the calling test skipped with the reason."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.skip("no Chromium here to look at the rendered page (Debian: apt-get install chromium)")
    return found


def non_white_fraction(page, shot, size: str = "1200,900") -> float:
    """Screenshots ``page`` (a local file) into ``shot`` and returns the fraction of its pixels
    that are not near-white: a page that drew nothing is ~0."""
    from PIL import Image

    command = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}"]
    subprocess.run([*command, f"--window-size={size}", f"file://{page}"], capture_output=True, timeout=120, check=True)
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    return float((pixels < 240).any(axis=-1).mean())
