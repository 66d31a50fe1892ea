"""Whole campaigns with live tests against the batch flow (issue 16): Park's SISO campaign
at α = 0.3 and the sampled Regan 2×2, run to the end through ``ccert serve``, every test
streamed by ``ccert lab run --simulate-plant … --speed 50`` and stopped where the
coordinator says, against the same campaign with every planned record uploaded whole.

What must hold: the same decisions, no decision the truth contradicts, and ≥ 30 % less
recorded test time.  On Park's plant, with Park's standard design (two experiments streamed
back to back, N = 256, K = 8), every test that a period of the second experiment settles
stops there.  The 2×2 loop's standard design has four experiments (N = 2048, K = 4); with a
bound only on all four, a stop could save at most (K − 1)/(4K) = 18.75 %, so its campaign
is run with ``estimate_through_controller``: T = X·[C, I] (Park (2.4)), its first two
experiments bound b(P, C), and a stop can save up to 1 − (K + 1)/(4K) = 68.75 %
(docs/live-tests.md, docs/estimation.md).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from ccert.workers.excitation import standard_design
from tests.live_flow import FlowResult, Served, run_flow, unsound

EX = Path(__file__).resolve().parents[2] / "examples"
PRIORS = {"from_model_safety": 3.0, "u_bar": 0.0, "noise_amplitude": 1e-4}
NOISE = 1e-4

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    s = Served(tmp_path_factory.mktemp("live-campaigns"), deployment="livecamp")
    try:
        s.start()
        yield s
    finally:
        s.stop()


def both_flows(
    srv: Served, spec: dict[str, object], truth: Path, design: object
) -> tuple[FlowResult, FlowResult]:
    kw = {"truth": truth, "design": design, "priors": PRIORS, "noise": NOISE, "speed": 50.0}
    batch = run_flow(srv, spec, mode="batch", **kw)  # type: ignore[arg-type]
    live = run_flow(srv, spec, mode="live", **kw)  # type: ignore[arg-type]
    for r in (batch, live):
        print(
            f"{r.mode}: {len(r.tests)} tests, {r.recorded} of {r.planned} samples recorded, "
            f"{sum(v == 'certified' for v in r.decisions.values())} certified, "
            f"{sum(v == 'rejected' for v in r.decisions.values())} rejected, {r.seconds:.0f} s; "
            + ", ".join(f"{t.controller}: {t.stop['rule'] if t.stop else '-'}" for t in r.tests)
        )
    return batch, live


def test_park_siso_at_alpha_0_3_live_tests_decide_the_same_with_30_percent_less_test_time(
    srv: Served,
) -> None:
    spec = json.loads((EX / "park_siso_campaign.json").read_text())
    spec["alpha"] = 0.3
    truth = EX / "park_siso_plant_true.json"
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=8, n_pre=256)
    batch, live = both_flows(srv, spec, truth, d)
    assert live.decisions == batch.decisions
    assert sum(v == "certified" for v in live.decisions.values()) > 30
    assert unsound(live, spec, truth) == [] and unsound(batch, spec, truth) == []
    assert batch.recorded == batch.planned
    assert live.recorded <= 0.7 * batch.recorded, (live.recorded, batch.recorded)
    assert [t.controller for t in live.tests] == [t.controller for t in batch.tests]
    assert any(t.stop and t.stop["rule"] == "decided" for t in live.tests)


def test_a_sampled_2x2_campaign_through_the_controller_decides_the_same_with_30_percent_less_test_time(
    srv: Served,
) -> None:
    spec = json.loads((EX / "regan_2x2_sampled.json").read_text())
    spec["estimate_through_controller"] = True
    truth = EX / "regan_2x2_sampled.truth.json"
    K = 4
    d = standard_design(dt=0.01, n_inputs=4, n_period=2048, periods=K, n_pre=2048)
    batch, live = both_flows(srv, spec, truth, d)
    assert live.decisions == batch.decisions
    assert sum(v == "certified" for v in live.decisions.values()) >= 10
    assert sum(v == "rejected" for v in live.decisions.values()) >= 10
    assert unsound(live, spec, truth) == [] and unsound(batch, spec, truth) == []
    saving = 1 - live.recorded / batch.recorded
    ceiling = 1 - ((2 - 1) * K + 1) / (4 * K)  # a bound from the first period of the 2nd
    assert 0.30 <= saving <= ceiling + 1e-9, saving
    assert any(t.stop and t.stop["rule"] == "decided" for t in live.tests)
    assert all(t.stop is None or t.stop["rule"] in ("decided", "useless") for t in live.tests)
