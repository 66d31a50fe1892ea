"""F100 (Park §2.6.2): 81 PI controllers, 2-state model, full model as the truth.

The constant diagonal scaling is optimized once on the model (``scaling:
"diagonal"``) and then fixed for every run, as a site would store it.
With the published model and gains the scaled truth margins are ≈ 0.04, so
Park's α = 0.2 / 16-test figures are out of reach (DESIGN §5); we use α = 0,
0.02 and a rejection level above the achievable margins.
"""

from __future__ import annotations

import numpy as np
import pytest

from ccert.schemas.campaign import DiagonalScaling
from ccert.schemas.documents import load_campaign, load_system
from ccert.service.offline import resolve_scaling, run_campaign
from ccert.workers.margin import b_margin, scale_plant
from tests.conftest import EXAMPLES
from tests.service.test_campaigns import assert_sound

pytestmark = pytest.mark.slow  # the F100 campaigns take about a minute


@pytest.fixture(scope="module")
def f100():
    campaign = load_campaign(EXAMPLES / "f100_campaign.json")
    truth = load_system(EXAMPLES / "f100_plant.json")
    ctrls = [e.system.to_state_space() for e in campaign.controller_set().controllers]
    W_i, W_o, how = resolve_scaling(campaign, campaign.plant.to_state_space(), ctrls)
    assert W_i is not None and W_o is not None and how.startswith("diagonal")
    fixed = campaign.model_copy(
        update={"scaling": DiagonalScaling(W_i=np.diag(W_i).tolist(), W_o=np.diag(W_o).tolist())}
    )
    return fixed, truth


@pytest.fixture(scope="module")
def runs(f100):
    campaign, truth = f100
    out = {}
    for alpha in (0.0, 0.02, 0.05):
        c = campaign.model_copy(update={"alpha": alpha})
        for strategy in ("park", "ccert"):
            out[(alpha, strategy)] = (c, run_campaign(c, truth, strategy=strategy))
    return out


def test_scaled_truth_margins_are_about_0_04(runs, f100):
    _, truth = f100
    _, run = runs[(0.0, "ccert")]
    P = scale_plant(truth, run.W_i, run.W_o)
    b = np.array([b_margin(P, c).b for c in run.controllers])
    assert np.all((b > 0.035) & (b < 0.045)), (b.min(), b.max())
    unscaled = b_margin(truth, load_system(EXAMPLES / "f100_controller_nominal.json")).b
    assert unscaled == pytest.approx(0.0014, abs=1e-4)  # scaling lifts b by ~30×


def test_alpha0_one_test_certifies_all_81(runs, f100):
    _, truth = f100
    c, run = runs[(0.0, "ccert")]
    s = assert_sound(run, truth, c)
    assert s["tests"] == 1 and len(s["certified"]) == 81  # as Park reports
    cp, park = runs[(0.0, "park")]
    sp = assert_sound(park, truth, cp)
    assert len(sp["certified"]) == 81 and sp["tests"] >= s["tests"]


def test_alpha_002_multi_test_campaign(runs, f100):
    _, truth = f100
    c, ccert = runs[(0.02, "ccert")]
    _, park = runs[(0.02, "park")]
    sc, sp = assert_sound(ccert, truth, c), assert_sound(park, truth, c)
    print(
        f"\nF100 α = 0.02: park {sp['tests']} tests ({len(sp['certified'])} certified), "
        f"ccert {sc['tests']} tests ({len(sc['certified'])} certified)"
    )
    assert sp["tests"] > 1 and sc["tests"] <= sp["tests"]
    assert len(sc["certified"]) >= len(sp["certified"])


def test_rejection_above_achievable_margins(runs, f100):
    _, truth = f100
    c, ccert = runs[(0.05, "ccert")]
    _, park = runs[(0.05, "park")]
    sc, sp = assert_sound(ccert, truth, c), assert_sound(park, truth, c)
    assert not sc["certified"] and len(sc["rejected"]) == 81
    assert len(sp["rejected"]) == 81 and sc["tests"] <= sp["tests"]
    print(f"\nF100 α = 0.05: park {sp['tests']} tests, ccert {sc['tests']} tests, all rejected")
