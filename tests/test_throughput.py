"""The throughput benchmark's tiny headline suite: every row measured, JSON complete, numbers sane.

Runs ``benchmarks.throughput.main`` in this process (ceiling rows, the oracle ``ppo``, ``bi``
and BI's filter alone; Brax's PPO is skipped to keep it short) with the persistent
compilation cache allowed, so a rerun on the same machine mostly loads compiled programs.
"""

from __future__ import annotations

import glob
import json
import math

import pytest

from benchmarks import throughput

ROW_KEYS = {"name", "kind", "env", "num_envs", "num_seeds", "obs_dim", "env_steps", "run_s", "steps_per_s",
            "steps_per_s_per_seed", "compile_s", "ratio_to_ceiling", "ratio_to_brax"}  # fmt: skip
META_KEYS = {"device", "device_kind", "jax", "jaxlib", "brax", "mujoco", "date", "git_commit", "config", "suite"}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("throughput")
    args = ["--suite", "headline", "--tiny", "--methods", "ppo,no_such_method,bi", "--no-brax", "--compile-cache"]
    assert throughput.main([*args, "--out", str(out)]) == 0
    (path,) = glob.glob(f"{out}/headline-*.json")
    assert glob.glob(f"{out}/headline-*.png")
    with open(path) as f:
        return json.load(f)


def test_json_names_device_versions_and_config(result):
    assert META_KEYS <= set(result)
    assert result["suite"] == "headline" and result["errors"] == []
    assert result["config"]["methods"] == ["ppo", "bi"]  # an unknown method is skipped with a printed line


def test_every_row_is_measured_with_positive_finite_numbers(result):
    rows = {r["name"]: r for r in result["rows"]}
    expected = {"ceiling", "ceiling+corruption", "ppo", "bi", "bi_filter_rollout", "bi_filter_update"}
    assert set(rows) == expected
    for r in rows.values():
        assert ROW_KEYS <= set(r), r["name"]
        assert r["env"] == "inverted_pendulum" and r["num_envs"] == 16 and r["obs_dim"] == 4
        for key in ("steps_per_s", "compile_s", "run_s", "env_steps"):
            assert math.isfinite(r[key]) and r[key] > 0, (r["name"], key, r[key])
        assert r["ratio_to_brax"] is None  # no Brax row in this run
        if r["kind"] in ("ceiling", "trainer"):  # timed after an untimed first call
            assert math.isfinite(r["first_call_s"]) and r["first_call_s"] > 0, r["name"]
    assert rows["ceiling"]["ratio_to_ceiling"] == 1.0
    for name in ("ceiling+corruption", "ppo", "bi"):
        ratio = rows[name]["ratio_to_ceiling"]
        assert ratio == pytest.approx(rows[name]["steps_per_s"] / rows["ceiling"]["steps_per_s"]), name
    assert rows["ppo"]["finite"] and rows["bi"]["finite"]
    # one update of the tiny layout: 256 env steps; the filter re-runs them once per epoch (4)
    assert rows["ppo"]["env_steps"] == 256 and rows["bi_filter_update"]["env_steps"] == 4 * 256


def test_bi_reports_its_filter_share(result):
    (bi,) = [r for r in result["rows"] if r["name"] == "bi"]
    assert 0 < bi["filter_share"] and math.isfinite(bi["filter_share"])
    assert bi["filter_share_ref"] == "ppo" and bi["filter_share_vs_ref"] < 1


def test_programs_are_timed_after_one_untimed_call():
    import jax
    import jax.numpy as jnp

    from benchmarks import measure

    calls = []

    def program(x):
        jax.debug.callback(lambda _: calls.append(1), x)
        return x + 1

    out, compile_s, run_s, first_call_s = measure.time_compiled(program, jnp.zeros(()), min_seconds=0.0)
    assert len(calls) == 2 and float(out) == 1.0  # the warm-up call, then one timed call
    assert compile_s > 0 and run_s > 0 and first_call_s > 0
    calls.clear()
    measure.time_compiled(program, jnp.zeros(()), min_seconds=60.0, max_calls=3)
    assert len(calls) == 1 + 3  # short programs: the median of max_calls timed calls


def test_compile_only_compiles_and_runs_nothing(monkeypatch):
    import jax
    import jax.numpy as jnp

    from benchmarks import measure

    calls = []

    def program(x):
        jax.debug.callback(lambda _: calls.append(1), x)
        return {"y": x + 1, "n": jnp.arange(3)}

    monkeypatch.setattr(measure, "COMPILE_ONLY", True)
    out, compile_s, run_s, first_call_s = measure.time_compiled(program, jnp.ones(()))
    assert calls == [] and compile_s > 0 and math.isnan(run_s) and math.isnan(first_call_s)
    assert out["y"].shape == () and out["n"].shape == (3,) and out["n"].dtype == jnp.arange(3).dtype
    assert not out["n"].any()  # zeros of the output's shapes, not values of a run


def test_compile_only_needs_a_persistent_cache_to_fill(monkeypatch, capsys):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    with pytest.raises(SystemExit):
        throughput.main(["--suite", "envs", "--tiny", "--compile-only"])
    assert "JAX_COMPILATION_CACHE_DIR" in capsys.readouterr().err


def test_filter_share_of_a_model_epochs_row_counts_its_refiltered_epochs():
    """A ``bi:model_epochs=k`` row re-filters in k of the 4 epochs the filter row timed."""
    bench = throughput.Bench(throughput.TINY_SIZES, ["bi"], brax=False, time_budget=None)
    where = dict(env="ant", num_envs=8, obs_dim=27)
    bench.memo[("bi_filter",)] = [
        dict(name="bi_filter_rollout", run_s=0.1, **where),
        dict(name="bi_filter_update", run_s=0.8, config={"update_epochs": 4}, **where),
    ]
    config = dict(num_envs=8, unroll_length=10, update_epochs=4, refilter="minibatch")
    for model_epochs, filter_s in ((0, 0.1 + 0.8), (1, 0.1 + 0.2)):
        bi = dict(where, steps_per_s=80.0, config=config | dict(model_epochs=model_epochs))  # 1 s per update
        bi["name"] = f"bi:model_epochs={model_epochs}"
        assert bench._filter_share(bi)["filter_share"] == pytest.approx(filter_s)


def test_a_bi_row_that_changes_the_filter_gets_filter_rows_of_its_own():
    """``bi:kalman_update=sequential`` times its own filter rows and its share reads them, not the
    default form's; schedule-only overrides (model_epochs, refilter) share the plain rows."""
    assert throughput.filter_spec("bi:model_epochs=1:kalman_update=sequential") == "bi:kalman_update=sequential"
    assert throughput.filter_spec("bi:refilter=epoch") == throughput.filter_spec("bi") == "bi"
    assert throughput.filter_row_name("bi_filter_update", "bi:model_epochs=1") == "bi_filter_update"
    bench = throughput.Bench(throughput.TINY_SIZES, ["bi"], brax=False, time_budget=None)
    where = dict(env="ant", num_envs=8, obs_dim=27)
    bench.memo[("bi_filter",)] = [
        dict(name="bi_filter_rollout", run_s=0.1, **where),
        dict(name="bi_filter_update", run_s=0.8, config={"update_epochs": 4}, **where),
    ]
    bench.memo[("bi_filter", "sequential")] = [
        dict(name="bi_filter_rollout:kalman_update=sequential", run_s=0.2, **where),
        dict(name="bi_filter_update:kalman_update=sequential", run_s=0.4, config={"update_epochs": 4}, **where),
    ]
    config = dict(num_envs=8, unroll_length=10, update_epochs=4, refilter="minibatch", model_epochs=0)
    bi = dict(where, name="bi:kalman_update=sequential", steps_per_s=80.0, config=config)  # 1 s per update
    assert bench._filter_share(bi)["filter_share"] == pytest.approx(0.2 + 0.4)


def test_compile_probe_names_a_bad_override_before_compiling():
    from benchmarks import compile_probe
    from bippo_jax.config import ConfigError

    with pytest.raises(ConfigError, match="kalman_update='qr' is unknown"):
        compile_probe.main(["--tiny", "--methods", "zero,bi:kalman_update=qr"])


def test_compile_flags_checks_its_sets_and_tables_each_against_the_base(capsys, tmp_path):
    from benchmarks import compile_flags

    assert compile_flags.parse_set("no_unroll=--a=1 --b") == ("no_unroll", "--a=1 --b")
    for bad in ("noflags", "base=--a", "two words=--a"):
        with pytest.raises(ValueError, match="NAME=FLAGS"):
            compile_flags.parse_set(bad)
    bad_argvs = (
        (["--set", "a=--x", "--set", "a=--y"], "must differ"),
        (["--lanes", "0"], "--lanes"),
        (["--parts", "train_fn,nope"], "unknown ['nope']"),
    )
    for argv, message in bad_argvs:
        with pytest.raises(SystemExit):
            compile_flags.main([*argv, "--out", str(tmp_path)])
        assert message in capsys.readouterr().err
    row = lambda name, compile_s: dict(name=name, compile_s=compile_s, steps_per_s=1000.0)  # noqa: E731
    results = [
        dict(name="base", flags="--x", rc=0, rows=[row("bi", 80.0), row("ppo", 40.0)], log_tail=None),
        dict(name="fast", flags="--x --y", rc=0, rows=[row("bi", 60.0), row("ppo", 40.0)], log_tail=None),
        dict(name="bad", flags="--x --z", rc=-6, rows=[], log_tail="Unknown flag"),
    ]
    lines = compile_flags.table(results).splitlines()
    assert "| fast | `--x --y` | bi | 60.0 | 0.75 | 1,000 |" in lines
    assert "| fast | `--x --y` | ppo | 40.0 | 1.00 | 1,000 |" in lines
    assert "| bad | `--x --z` | — | failed (rc -6) | | |" in lines
    compile_only = [
        dict(name="base", flags="", rc=0, rows=[dict(name="bi/train_fn", compile_s=50.0, hlo_instructions=1234)])
    ]
    assert "| base | `` | bi/train_fn | 50.0 | 1.00 | — (1,234 HLO instructions) |" in compile_flags.table(compile_only)
    # Concurrent processes each get a share of the GPU, unless the caller chose one.
    assert compile_flags.lane_environment("--x", 1, {"A": "1"}) == {"A": "1", "XLA_FLAGS": "--x"}
    # An upper-case NAME=VALUE token is an environment variable (JAX's options), not an XLA flag.
    env = compile_flags.lane_environment("--x JAX_THREEFRY_GPU_KERNEL_LOWERING=1 --y=Z", 1, {})
    assert env == {"XLA_FLAGS": "--x --y=Z", "JAX_THREEFRY_GPU_KERNEL_LOWERING": "1"}
    assert compile_flags.lane_environment("--x", 3, {})["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.30"
    mine = {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.2"}
    assert compile_flags.lane_environment("--x", 3, mine)["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.2"


def test_compile_probe_parts_compile_alone_and_count_their_instructions():
    """``--parts`` rows: each piece compiled as its own program, sized by its instruction count."""
    from benchmarks import compile_probe

    hlo = """HloModule m
fused_computation {
  p0 = f32[4]{0} parameter(0)
  ROOT sine.1 = f32[4]{0} sine(p0)
}
ENTRY main {
  %x = f32[4]{0} parameter(0)
  ROOT %fusion = f32[4]{0} fusion(%x), kind=kLoop, calls=fused_computation
}"""
    assert compile_probe.hlo_instructions(hlo) == 4  # fused instructions count too
    with pytest.raises(
        ValueError, match="unknown \\['reset'\\]; allowed: all, or a comma-separated subset of env_reset"
    ):
        compile_probe.parse_parts("reset,env_step")
    assert compile_probe.parse_parts("all") == compile_probe.PARTS and compile_probe.parse_parts(None) == ()

    (row,) = compile_probe.measure_parts(throughput.TINY_SIZES, "ppo", "inverted_pendulum", 16, ("agent_init",))
    assert row["name"] == "ppo/agent_init" and row["num_envs"] == 16
    assert row["compile_s"] > 0 and row["lower_s"] > 0 and row["hlo_instructions"] > 100
    assert "| ppo | agent_init |" in compile_probe.parts_table([row])


def test_profile_attributes_device_time_to_the_librarys_scopes():
    """A hand-made trace in the shape jax 0.11.2 writes on the GPU: op names from args.name,
    CUDA-graph kernels apart, the 'XLA Modules' summary line not counted twice."""
    from benchmarks import profile_trainer

    assert profile_trainer.scope_path("jit(f)/rollout/while/body/env_step/add") == "rollout/env_step"
    assert (
        profile_trainer.scope_path("jit(f)/minibatch_loss/transpose(jvp(replay_steps))/kalman_update/trsm")
        == "minibatch_loss/replay_steps/kalman_update [bwd]"
    )
    assert profile_trainer.scope_path("jit(f)/transitions/add") == "other"  # whole names only

    def kernel(tid, dur, **args):
        return {"ph": "X", "pid": 1, "tid": tid, "ts": 0.0, "dur": dur, "name": "k", "args": args}

    trace = {
        "traceEvents": [
            {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": 1, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7(Compute)"}},
            {"ph": "M", "pid": 1, "tid": 8, "name": "thread_name", "args": {"name": "XLA Modules"}},
            {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}},
            kernel(7, 30.0, hlo_op="triangular-solve.1", name="jit(f)/minibatch_loss/refilter_scan/kalman_update/t"),
            kernel(7, 50.0, hlo_op="command_buffer_3", tf_op="XlaModule:"),
            kernel(7, 20.0, hlo_op="fusion.2"),
            kernel(8, 1000.0, hlo_op="jit_f"),
            {"ph": "X", "pid": 2, "tid": 1, "ts": 0.0, "dur": 500.0, "name": "host work"},
        ]
    }
    events, threads = profile_trainer.device_events(trace)
    summary = profile_trainer.summarize(events, threads, {"fusion.2": "jit(f)/rollout/env_step/add"})
    shares = {row["scope"]: row["share"] for row in summary["scopes"]}
    assert summary["device_us"] == 100.0
    assert shares == {
        "CUDA graphs (unnamed)": 0.5,
        "minibatch_loss/refilter_scan/kalman_update": 0.3,
        "rollout/env_step": 0.2,
    }
    assert summary["span_us"] == 50.0 and summary["idle_us"] == 0.0  # all three start at 0


def test_profile_counts_the_devices_idle_gaps():
    """Busy time is the union of the events' intervals (overlaps count once), idle time the
    rest of the span, and gaps of >= 100 us are counted apart."""
    from benchmarks import profile_trainer

    idle = profile_trainer.idle_time([(0.0, 10.0), (5.0, 20.0), (30.0, 40.0), (240.0, 250.0), (250.0, 260.0)])
    assert idle["span_us"] == 260.0 and idle["busy_us"] == 20.0 + 10.0 + 20.0
    assert idle["idle_us"] == 10.0 + 200.0 and idle["gaps"] == 2
    assert idle["long_gaps"] == 1 and idle["long_gap_us_total"] == 200.0
    assert profile_trainer.idle_time([])["busy_us"] == 0.0


def test_suites_measure_the_sweep_methods_and_any_bi_row_brings_the_filter_rows():
    """Which rows each suite asks for (recorded, nothing measured): the envs and dims suites
    run every sweep method, the seeds suite all but the oracle, and a headline with only a
    ``bi:...`` spec asks for BI's filter rows too, for its filter share (the memo measures them once)."""
    sizes = throughput.TINY_SIZES
    bench = throughput.Bench(
        sizes, ["bi:model_epochs=1", "bi"], brax=False, time_budget=None, sweep_methods=("ppo", "bi:model_epochs=1")
    )
    asked = []
    bench.trainer = lambda method, env, n, seeds=1: asked.append(("trainer", method, env, n, seeds))
    bench.bi_filter = lambda env, n, dim=None, method="bi": asked.append(("filter", env, n, dim, method))
    bench.ceiling = bench.ceilings = lambda env, n: asked.append(("ceiling", env, n))
    bench.brax_ppo = lambda env, n: None
    bench.headline()
    assert [a for a in asked if a[0] == "filter"] == [
        ("filter", sizes.env, sizes.num_envs, None, m) for m in ("bi:model_epochs=1", "bi")
    ]
    asked.clear()
    bench.envs()
    assert [a[1] for a in asked if a[0] == "trainer"] == ["ppo", "bi:model_epochs=1"] * len(sizes.num_envs_list)
    asked.clear()
    bench.dims()
    assert {a[1] for a in asked if a[0] == "trainer"} == {"ppo", "bi:model_epochs=1"}
    assert {a[2] for a in asked if a[0] == "trainer"} == set(sizes.tasks)
    asked.clear()
    bench.seeds()
    trainers = [a for a in asked if a[0] == "trainer"]
    assert [(a[1], a[4]) for a in trainers] == [("bi:model_epochs=1", s) for s in sizes.seeds]
    with pytest.raises(SystemExit):
        throughput.parse_args(["--suite", "envs,nope"])
    assert throughput.known_methods("ppo,no_such,bi:model_epochs=1") == ["ppo", "bi:model_epochs=1"]


def test_brax_settings_match_the_benchmark_layout():
    """Brax's rows and profiles run its published settings at our sample layout: the same env
    steps per update (batch · minibatches · unroll), warm-up epochs plus one measured."""
    from benchmarks import brax_ppo, measure

    sizes = measure.TINY_SIZES
    settings = measure.brax_settings(sizes, "inverted_pendulum", sizes.num_envs)
    assert settings["batch_size"] * settings["num_minibatches"] * settings["unroll_length"] == sizes.steps_per_update
    assert settings["num_timesteps"] == (brax_ppo.WARMUP_EPOCHS + 1) * sizes.updates * sizes.steps_per_update
    assert settings["num_evals"] == brax_ppo.WARMUP_EPOCHS + 2
    assert settings["discounting"] == brax_ppo.PUBLISHED_ANT["discounting"]
    # 64 rollouts per update do not split over 48 envs: no Brax row rather than another layout
    assert measure.brax_settings(sizes, "inverted_pendulum", 48) is None
