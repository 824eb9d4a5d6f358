"""``benchmarks.physics_precision``: one env step under each matmul precision against HIGHEST.

On a CPU every precision is float32, so each precision's step must equal HIGHEST's exactly:
what is left to the GPU is the size of TF32's error, not the tool's plumbing.
"""

from __future__ import annotations

import json

import pytest

from benchmarks import physics_precision


def test_every_precision_steps_as_highest_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "precision.json"
    result = physics_precision.main(["--task", "inverted_pendulum", "--envs", "3", "--steps", "4", "--out", str(out)])
    assert json.loads(out.read_text())["num_states"] == 12
    assert set(result["precisions"]) == {"default", "high", "highest"}
    for row in result["precisions"].values():
        assert row["finite"]
        assert row["q"] == row["qd"] == {"median": 0.0, "p90": 0.0, "max": 0.0}
    assert "inverted_pendulum default" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--precisions", "default,tf32"], "--precisions: tf32 not among default, high, highest"),
        (["--envs", "0"], "--envs=0: expected a positive integer"),
    ],
)
def test_bad_arguments_are_named(argv, message, capsys):
    with pytest.raises(SystemExit):
        physics_precision.main(argv)
    assert message in capsys.readouterr().err
