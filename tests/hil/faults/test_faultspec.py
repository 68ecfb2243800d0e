"""hil.faults.spec: the fault spec and its one-line grammar."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.faults.spec import Delay, FaultSpec, FaultSpecError, parse_faults
from protocol.configtools import ConfigError

# --------------------------------------------------------------------------- the spec


def test_parse_the_documented_example():
    spec = parse_faults(
        "drop=0.05,delay=2ms,dup=0.01,reorder=0.01,corrupt=0.001,truncate=0.001,seed=7,dir=recv"
    )
    assert spec == FaultSpec(
        drop=0.05,
        delay=Delay("fixed", 0.002),
        dup=0.01,
        reorder=0.01,
        corrupt=0.001,
        truncate=0.001,
        seed=7,
        direction="recv",
    )
    assert not spec.is_clean()
    assert spec.applies_to("recv") and not spec.applies_to("send")


@pytest.mark.parametrize(
    ("text", "delay"),
    [
        ("delay=2ms", Delay("fixed", 0.002)),
        ("delay=fixed:0.5s", Delay("fixed", 0.5)),
        ("delay=250us", Delay("fixed", 250e-6)),
        ("delay=250µs", Delay("fixed", 250e-6)),
        ("delay=0", Delay("fixed", 0.0)),
        ("delay=uniform:0:4ms", Delay("uniform", 0.0, 0.004)),
        ("delay=uniform:1:4ms", Delay("uniform", 0.001, 0.004)),
        ("delay=uniform:500us:1ms", Delay("uniform", 0.0005, 0.001)),
        ("delay=exp:2ms", Delay("exp", 0.002)),
        ("delay=exponential:1s", Delay("exp", 1.0)),
    ],
)
def test_delay_grammar(text, delay):
    assert parse_faults(text).delay == delay


def test_other_keys_and_aliases():
    spec = parse_faults(" Duplicate=0.5 , direction=SEND, ids=0x009+41, hold=1ms, seed=0x10 ")
    assert spec.dup == 0.5 and spec.direction == "send"
    assert spec.ids == frozenset({0x009, 0x029}) and spec.hold == 0.001 and spec.seed == 16
    for text in (None, "", "none", "off", "  "):
        assert parse_faults(text) == FaultSpec()
        assert parse_faults(text).is_clean()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("drop=1.5", "faults: drop=1.5: expected a probability in [0, 1]"),
        ("dup=-0.1", "faults: dup=-0.1: expected a probability in [0, 1]"),
        ("corrupt=nan", "faults: corrupt=nan: expected a probability in [0, 1]"),
        ("reorder=lots", "faults: reorder=lots: expected a probability in [0, 1]"),
        ("drop", "faults: drop: expected key=value"),
        ("drop=", "faults: drop=: expected key=value"),
        ("jitter=1ms", "faults: jitter=1ms: unknown fault 'jitter' (expected one of drop,"),
        ("drop=0.1,drop=0.2", "faults: drop=0.2: drop is given twice"),
        ("drop=0.1,,dup=0.1", "faults: 'drop=0.1,,dup=0.1': empty item (a stray comma?)"),
        ("delay=2", "faults: delay=2: expected a duration like 2ms"),
        ("delay=2 parsecs", "faults: delay=2 parsecs: expected a duration"),
        ("delay=uniform:4ms", "faults: delay=uniform:4ms: expected a duration"),
        ("delay=uniform:4ms:1ms", "faults: delay=uniform:4ms:1ms: uniform from"),
        ("delay=gauss:1ms", "faults: delay=gauss:1ms: expected a duration"),
        ("delay=-1ms", "faults: delay=-1ms: expected a duration"),
        ("hold=forever", "faults: hold=forever: expected a duration like 20ms"),
        ("seed=1.5", "faults: seed=1.5: expected an integer"),
        ("dir=sideways", "faults: dir=sideways: expected send, recv or both"),
        ("ids=0x9+zz", "faults: ids=0x9+zz: 'zz' is not a CAN ID"),
        ("ids=0x40000000", "faults: ids=0x40000000: 0x40000000 is out of range"),
    ],
)
def test_spec_errors_are_one_line_and_name_the_token(text, message):
    with pytest.raises(FaultSpecError) as info:
        parse_faults(text)
    text_of = str(info.value)
    assert text_of.startswith(message), text_of
    assert "\n" not in text_of
    assert isinstance(info.value, ValueError) and isinstance(info.value, ConfigError)


def test_direct_construction_is_validated():
    with pytest.raises(FaultSpecError, match="drop=2"):
        FaultSpec(drop=2)
    with pytest.raises(FaultSpecError, match="dir=up"):
        FaultSpec(direction="up")  # type: ignore[arg-type]
    with pytest.raises(FaultSpecError):
        Delay("uniform", 0.002, 0.001)
    with pytest.raises(FaultSpecError):
        Delay("fixed", -1.0)
    with pytest.raises(FaultSpecError):
        FaultSpec(ids=frozenset())


def test_is_clean():
    assert FaultSpec().is_clean()
    assert FaultSpec(seed=4, direction="send", hold=1.0).is_clean()
    assert FaultSpec(delay=Delay("uniform", 0.0, 0.0)).is_clean()
    assert not FaultSpec(delay=Delay("exp", 0.001)).is_clean()
    assert not FaultSpec(truncate=1e-9).is_clean()


probabilities = st.one_of(st.just(0.0), st.floats(0, 1, allow_nan=False))
durations = st.one_of(
    st.just(0.0),
    st.integers(0, 10_000).map(lambda n: n * 1e-3),
    st.floats(0, 10, allow_nan=False, allow_infinity=False),
)
delays = st.one_of(
    st.none(),
    durations.map(lambda d: Delay("fixed", d)),
    durations.map(lambda d: Delay("exp", d)),
    st.tuples(durations, durations).map(lambda t: Delay("uniform", min(t), max(t))),
)


@settings(max_examples=200, deadline=None)
@given(
    drop=probabilities,
    dup=probabilities,
    reorder=probabilities,
    corrupt=probabilities,
    truncate=probabilities,
    delay=delays,
    hold=durations,
    seed=st.integers(-(2**40), 2**40),
    direction=st.sampled_from(["send", "recv", "both"]),
    ids=st.one_of(st.none(), st.frozensets(st.integers(0, 0x1FFFFFFF), min_size=1, max_size=4)),
)
def test_spec_string_round_trips(**fields):
    spec = FaultSpec(**fields)
    assert parse_faults(str(spec)) == spec


def test_delay_distributions_sample_as_documented():
    rng = random.Random(0)
    assert Delay("fixed", 0.002).sample(rng) == 0.002
    u = [Delay("uniform", 0.001, 0.004).sample(rng) for _ in range(10_000)]
    assert min(u) >= 0.001 and max(u) <= 0.004
    assert abs(sum(u) / len(u) - 0.0025) < 5 * 0.003 / math.sqrt(12 * 10_000)
    e = [Delay("exp", 0.002).sample(rng) for _ in range(10_000)]
    assert min(e) >= 0
    assert abs(sum(e) / len(e) - 0.002) < 5 * 0.002 / math.sqrt(10_000)
