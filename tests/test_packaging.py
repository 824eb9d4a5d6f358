"""pyproject's requirements and the pinned set in constraints.txt agree (make install uses both)."""

import pathlib

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11 (CI's and the GPU machine's)

ROOT = pathlib.Path(__file__).parents[1]


def pinned_versions() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep, f"constraints.txt: {line!r} is not an exact pin (name==version)"
        pins[canonicalize_name(name)] = version
    return pins


def test_every_requirement_is_pinned_within_its_range():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]
    pins = pinned_versions()
    missing = [r.name for r in requirements if canonicalize_name(r.name) not in pins]
    assert not missing, f"constraints.txt pins none of {missing}"
    outside = [
        f"{r.name}=={pins[canonicalize_name(r.name)]} (pyproject: {r.specifier})"
        for r in requirements
        if not r.specifier.contains(pins[canonicalize_name(r.name)], prereleases=True)
    ]
    assert not outside, f"constraints.txt pins versions pyproject excludes: {outside}"


def test_the_installed_mujoco_is_the_pinned_one():
    # mujoco-mjx 3.17 fails on mujoco 4.1 (MjModel lost geom_solmix): the install must hold the pin.
    import mujoco

    assert mujoco.__version__ == pinned_versions()["mujoco"]
