"""Whole campaigns with the offline runner: Park's SISO example and soundness."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.schemas.documents import load_campaign, load_system
from ccert.service.offline import run_campaign
from ccert.workers.margin import b_margin, scale_plant
from tests.conftest import EXAMPLES


def assert_sound(run, truth, campaign):
    """No certified controller has true b ≤ certify level; no rejected one has b > reject level."""
    P = scale_plant(truth, run.W_i, run.W_o)
    s = run.summary()
    for j, cid in enumerate(run.ids):
        b_true = b_margin(P, run.controllers[j]).b
        status = s["controllers"][cid]["status"]
        if status == "certified":
            assert b_true > campaign.certify_level, (cid, b_true)
        elif status == "rejected":
            assert b_true <= campaign.reject_level, (cid, b_true)
    return s


@pytest.fixture(scope="module")
def park_siso():
    return load_campaign(EXAMPLES / "park_siso_campaign.json"), load_system(
        EXAMPLES / "park_siso_plant_true.json"
    )


@pytest.fixture(scope="module")
def park_runs(park_siso, park_campaign, park_run):
    campaign, truth = park_siso
    out = {}
    for alpha in (0.0, 0.3):
        c = campaign.model_copy(update={"alpha": alpha})
        for strategy in ("park", "ccert"):
            if (alpha, strategy) == (0.3, "ccert"):  # the session's run (tests/conftest.py)
                assert c == park_campaign[0]
                out[(alpha, strategy)] = (c, park_run)
                continue
            out[(alpha, strategy)] = (c, run_campaign(c, truth, strategy=strategy))
    return out


@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_park_siso_sound_and_ccert_at_least_as_good(park_runs, park_siso, alpha):
    _, truth = park_siso
    c, park = park_runs[(alpha, "park")]
    _, ccert = park_runs[(alpha, "ccert")]
    sp, sc = assert_sound(park, truth, c), assert_sound(ccert, truth, c)
    print(
        f"\nPark SISO α={alpha}: park {sp['tests']} tests, {len(sp['certified'])} certified, "
        f"{len(sp['rejected'])} rejected | ccert {sc['tests']} tests, "
        f"{len(sc['certified'])} certified, {len(sc['rejected'])} rejected "
        "(Park's thesis, his 74-point grid: α=0 31 tests/60 certified; α=0.3 7 tests/27)"
    )
    assert sc["tests"] <= sp["tests"]
    assert len(sc["certified"]) >= len(sp["certified"])
    assert len(sc["certified"]) + len(sc["rejected"]) >= len(sp["certified"]) + len(sp["rejected"])


def test_park_alpha0_decides_everything_and_first_test_covers_most(park_runs):
    _, run = park_runs[(0.0, "park")]
    s = run.summary()
    assert not s["undecided"]  # at α = 0 every P̂-stabilizing controller is decided
    first = run.log[0]
    assert first["score"] >= 30  # Park: the first search certifies 34 by the model count


def test_park_strategy_follows_step1_exactly(park_runs):
    """The first proposal is the argmax of Park (2.15) with ties on the larger b(P̂,C)."""
    _c, run = park_runs[(0.3, "park")]
    t = run.table
    b = t.b_model
    r = np.sin(np.arcsin(b) - np.arcsin(0.3))
    counts = np.where(b > 0.3, (t.nugap < r[:, None]).sum(axis=1), -1)
    best = np.flatnonzero(counts == counts.max())
    expected = best[np.argmax(b[best])]
    assert run.tested[0] == run.ids[expected]


def test_every_decision_has_evidence_and_undecided_have_reasons(park_runs):
    _, run = park_runs[(0.3, "ccert")]
    s = run.summary()
    for _cid, st in s["controllers"].items():
        if st["status"] == "undecided":
            assert st["reason"]
        else:
            assert st["decided_by"] and st["inequality"] and st["bound"] == "exact"
    for d in run.final.decisions.values():
        if d.inequality in ("Park (2.16)", "Park (2.14)"):
            i = run.ids.index(d.evidence["tested"])
            j = d.controller
            # the gap a decision used is an exact upper bound, never a grid value
            assert run.facts.exact_gaps[(min(i, j), max(i, j))][0] == d.evidence["nugap_upper"]
