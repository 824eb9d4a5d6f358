"""The command line, fuzzed: any list of key=value words validates or is refused by name.

Words are drawn over every config key (``config.DOMAINS``) with valid, boundary and invalid
values, plus unknown keys, repeated keys, empty values and words without '='. Each list
must either build a Config or raise ConfigError with one line that names a key it was
given; refused lists exit the CLI with status 2 before anything compiles. A few valid
configs are then built as the trainer would (``jax.eval_shape`` of its init: traced, not
compiled). The draws are derandomized (the same examples every run, so CI is reproducible);
``pytest tests/test_config_fuzz.py --hypothesis-seed=N`` explores others.
"""

from __future__ import annotations

import math
import re

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from bippo_jax.config import DOMAINS, ConfigError, make_config, parse_overrides  # noqa: E402
from bippo_jax.domains import Domain  # noqa: E402


def _number(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else str(int(x)) if math.isfinite(x) else str(x)


def values(domain: Domain) -> st.SearchStrategy[str]:
    """Text values for a key of ``domain``: inside it, on its bounds, just outside, malformed."""
    junk = st.sampled_from(["nan", "inf", "-inf", "abc", "1e400", "0x10", "--1", "2.5.1", " "])
    if domain.kind == "bool":
        return st.sampled_from(["true", "false", "1", "0", "yes", "off", "maybe", "2"])
    if domain.kind == "choice":
        return st.one_of(st.sampled_from(domain.choices), st.sampled_from(["bogus", "MCAR", "none"]))
    if domain.kind == "text":
        return st.one_of(st.sampled_from(["/tmp/bippo-fuzz-never-written"]), junk)
    bounds = [b for b in (domain.low, domain.high) if b is not None]
    edges = [e for b in bounds for e in (b - 1, b - 1e-6, b, b + 1e-6, b + 1)]
    if domain.kind == "int":
        low = int(domain.low) if domain.low is not None else -5
        ints = st.integers(min_value=low - 2, max_value=low + 40).map(str)
        return st.one_of(ints, st.sampled_from([_number(e) for e in edges] or ["0"]), junk, st.just("2.5"))
    floats = st.floats(
        min_value=domain.low if domain.low is not None else -10.0,
        max_value=domain.high if domain.high is not None else 10.0,
        allow_nan=False,
    ).map(repr)
    return st.one_of(floats, st.sampled_from([repr(float(e)) for e in edges] or ["0.0"]), junk)


known_word = st.sampled_from(sorted(DOMAINS)).flatmap(lambda k: values(DOMAINS[k]).map(lambda v: f"{k}={v}"))
odd_word = st.sampled_from(["colour=blue", "eta", "=0.3", "seed=", "eta=0.1"])
command_lines = st.lists(st.one_of(known_word, known_word, known_word, odd_word), max_size=6)


def outcome(words: list[str]):
    """A Config, or the ConfigError's message: what the CLI does before anything compiles."""
    try:
        return make_config(parse_overrides(words))
    except ConfigError as e:
        return str(e)


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(command_lines)
def test_every_command_line_validates_or_is_refused_naming_a_key(words):
    result = outcome(words)
    if not isinstance(result, str):
        return
    assert "\n" not in result and result, result
    # a given key (an unknown one included), or a key whose default conflicts with a given one
    keys = {w.partition("=")[0].strip() for w in words} | set(DOMAINS)
    named = any(k and re.search(rf"(?<![\w.]){re.escape(k)}(?![\w])", result) for k in keys)
    assert named or result.startswith("argument "), (words, result)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(words=command_lines)
def test_a_refused_command_line_exits_with_status_2_before_compiling(words, tmp_path_factory):
    from bippo_jax.cli import main

    if not isinstance(outcome(words), str):
        return  # a valid list would train: the next test builds valid ones without compiling
    out = tmp_path_factory.mktemp("cli")
    assert main([*words, f"out_dir={out}"] if not any(w.startswith("out_dir") for w in words) else words) == 2


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.fixed_dictionaries(
        {
            "method": st.sampled_from(sorted(DOMAINS["method"].choices)),
            "mechanism": st.sampled_from(sorted(DOMAINS["mechanism"].choices)),
            "eta": st.floats(0.0, 0.99),
            "sigma": st.floats(0.0, 5.0),
            "belief_features": st.sampled_from(DOMAINS["belief_features"].choices),
            "num_envs": st.sampled_from([2, 4]),
            "hidden_size": st.integers(1, 16),
        }
    )
)
def test_valid_configs_build_the_trainer_state_without_compiling(overrides):
    import jax

    from bippo_jax.train import make_trainer

    config = make_config(
        {**overrides, "backend": "spring", "unroll_length": 8, "seq_len": 8, "num_minibatches": 2, "lstm_size": 8}
    )
    trainer = make_trainer(config)
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    assert state.env.raw_obs.shape[-2:] == (config.num_envs, trainer.agent.obs_dim)
