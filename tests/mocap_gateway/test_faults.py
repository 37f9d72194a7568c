"""Mocap faults on purpose (``mocap_gateway.faults``) and what the gateway reports of them: which
body failed, why, and when its poses were good again."""

from __future__ import annotations

import math

import pytest

from stlfleet.mocap_gateway.faults import FaultInjector, InjectedFault, parse_fault
from stlfleet.mocap_gateway.gateway import BodyFault, BodyRecovered, Gateway
from stlfleet.protocol.messages import Pose
from tests.mocap_gateway.test_filter import make_filter, rejected, sample


def feed(gw: Gateway, inj: FaultInjector, t0: float, t1: float, bodies=("agent1", "agent2")):
    """10 Hz samples of robots driving along x at 0.2 m/s through ``inj`` into ``gw``."""
    k = round(t0 * 10)
    while k < round(t1 * 10):
        t = k / 10
        for i, body in enumerate(bodies):
            s = inj.apply(sample(body=body, t=t, x=1.0 + 0.2 * t, y=1.0 + i))
            if s is not None:
                gw.handle(s)
        k += 1


def test_fault_specs_parse_and_bad_ones_say_why() -> None:
    assert parse_fault("agent1:nan:10:12") == InjectedFault("agent1", "nan", 10.0, 12.0)
    assert parse_fault("agent2:jump:5:6:0.3").offset == 0.3
    for bad, why in (
        ("agent1:nan:10", "BODY:KIND"),
        ("agent1:melt:1:2", "fault kind"),
        ("agent1:nan:3:2", "START < END"),
        ("agent1:nan:a:2", "numbers"),
    ):
        with pytest.raises(ValueError, match=why):
            parse_fault(bad)


def test_injected_samples() -> None:
    inj = FaultInjector(
        [
            parse_fault(f"agent1:{k}:{i}:{i + 1}")
            for i, k in enumerate(("dropout", "nan", "jump", "frozen"), start=1)
        ]
    )
    assert inj.apply(sample(t=0.5, x=1.0)).position == (1.0, 2.0, 0.0)  # before: untouched
    assert inj.apply(sample(t=1.5)) is None  # dropout
    assert math.isnan(inj.apply(sample(t=2.5)).position[0])  # nan
    assert inj.apply(sample(t=3.5, x=1.2)).position[0] == pytest.approx(1.7)  # jump of 0.5 m
    frozen = inj.apply(sample(t=4.5, x=2.0, theta=1.0))  # the last good sample's pose
    assert frozen.position == (1.0, 2.0, 0.0) and frozen.t == 4.5
    assert inj.apply(sample(body="agent2", t=1.5)) is not None  # other bodies untouched
    mm = inj.apply(sample(t=3.5, x=1200.0, units="mm"))
    assert mm.position[0] == pytest.approx(1700.0)


@pytest.mark.parametrize(
    ("kind", "reason"),
    [("dropout", "missing"), ("nan", "non_finite"), ("jump", "jump"), ("frozen", "frozen")],
)
def test_gateway_names_the_body_and_the_reason_and_when_it_recovers(kind, reason) -> None:
    out: list[Pose] = []
    gw = Gateway(make_filter(frozen_after=0.3), out.append, name="gw")
    inj = FaultInjector([InjectedFault("agent1", kind, 2.0, 2.8)])
    feed(gw, inj, 0.0, 5.0)
    faults = [e for e in gw.episodes if isinstance(e, BodyFault)]
    back = [e for e in gw.episodes if isinstance(e, BodyRecovered)]
    assert [(f.body, f.reason) for f in faults] == [("agent1", reason)]
    assert gw.fault_counts == {("agent1", reason): 1}
    # detected: at once for a bad sample, after max_age (0.5 s) without one, after frozen_after
    lag = {"missing": 0.6, "frozen": 0.3}.get(reason, 0.0)
    assert faults[0].t == pytest.approx(2.0 + lag, abs=0.11)
    assert len(back) == 1 and back[0].body == "agent1" and back[0].since == faults[0].t
    assert 2.8 <= back[0].t <= 2.9  # the first good sample after the fault
    agent1 = [p.t for p in out if p.body == "agent1"]
    assert not [t for t in agent1 if 2.0 + lag < t < 2.8]  # nothing bad got through
    assert len([p for p in out if p.body == "agent2"]) == 50  # the other body is unaffected


def test_frozen_check_is_off_by_default_and_a_standing_body_with_noise_passes() -> None:
    gw = Gateway(make_filter(), lambda p: None, name="gw")
    for k in range(30):
        gw.handle(sample(t=k / 10))  # bit-identical: a noise-free simulator's standing robot
    assert not gw.episodes
    f = make_filter(frozen_after=0.3)
    for k in range(30):
        assert isinstance(f.accept(sample(t=k / 10, x=1.0 + 1e-4 * (k % 2))), Pose)
    for k in range(30, 33):
        f.accept(sample(t=k / 10))
    rejected(f.accept(sample(t=3.4)), "frozen")
