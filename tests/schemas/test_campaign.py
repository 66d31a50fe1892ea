"""Campaign specifications: the minimal form, families, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import SchemaError, parse_campaign
from ccert.service.offline import CampaignError, run_campaign
from ccert.workers.lti import ss
from tests.conftest import EXAMPLES
from tests.helpers import ccert_here

PLANT = json.loads((EXAMPLES / "park_siso_plant_model.json").read_text())


def sys_tf(r1, r2):
    return {"type": "tf", "num": [r1, 0.0], "den": [1.0, r2], "dt": 1.0}


MINIMAL = {
    "plant": PLANT,
    "controllers": [
        {"id": "a", "system": sys_tf(0.2, 0.1)},
        {"id": "b", "system": sys_tf(0.3, 0.1)},
    ],
    "alpha": 0.2,
    "strategy": "park",
}


def test_minimal_form_and_defaults():
    c = parse_campaign(MINIMAL)
    assert c.strategy == "park" and c.scaling == "none" and not c.allow_statistical
    assert c.certify_level == c.reject_level == 0.2
    assert [e.id for e in c.controller_entries()] == ["a", "b"]
    assert not c.estimate_through_controller
    assert parse_campaign(
        dict(MINIMAL, estimate_through_controller=True)
    ).estimate_through_controller
    c2 = parse_campaign(dict(MINIMAL, scaling="none", strategy="ccert", delta_alpha=0.05))
    assert c2.certify_level == pytest.approx(0.15) and c2.reject_level == pytest.approx(0.25)


def test_tf_family_matches_park_2_17():
    fam = {
        "family": "tf",
        "num": ["rho1", 0],
        "den": [1, "rho2"],
        "dt": 1.0,
        "grid": {"rho1": [-0.125, 0.125], "rho2": [0.0, 0.25, 0.5]},
    }
    c = parse_campaign(dict(MINIMAL, controllers=fam))
    entries = c.controller_entries()
    assert len(entries) == 6 and entries[0].id == "rho1=-0.125,rho2=0"
    assert entries[5].system.num == [0.125, 0.0] and entries[5].system.den == [1.0, 0.5]
    assert c.family_parameters()[5] == {"rho1": 0.125, "rho2": 0.5}


def test_pi_family_matches_f100_grid():
    kp = np.eye(2).tolist()
    ki = (0.1 * np.eye(2)).tolist()
    fam = {
        "family": "pi",
        "kp": kp,
        "ki": ki,
        "vary": [
            {"gain": "kp", "entry": [0, 0], "span": 0.3, "points": 3},
            {"gain": "ki", "entry": [1, 1], "span": 0.3, "points": 3},
        ],
    }
    plant = {
        "type": "ss",
        "A": [[-1, 0], [0, -2]],
        "B": [[1, 0], [0, 1]],
        "C": [[1, 0], [0, 1]],
        "D": [[0, 0], [0, 0]],
    }
    c = parse_campaign({"plant": plant, "controllers": fam, "alpha": 0.0, "strategy": "ccert"})
    e = c.controller_entries()
    assert len(e) == 9
    assert e[0].system.D[0][0] == pytest.approx(0.7) and e[0].system.C[1][1] == pytest.approx(0.07)
    assert e[8].system.D[0][0] == pytest.approx(1.3) and e[8].system.C[1][1] == pytest.approx(0.13)


BAD = [
    (dict(MINIMAL, alpha=1.0), "alpha must be in [0, 1)"),
    (dict(MINIMAL, alpha=-0.1), "alpha must be in [0, 1)"),
    (dict(MINIMAL, controllers=[]), "controllers"),
    (dict(MINIMAL, strategy="fast"), "strategy"),
    (dict(MINIMAL, beta=0.3, delta_alpha=0.1), "either beta or delta_alpha"),
    (
        dict(
            MINIMAL,
            controllers=[
                {"id": "a", "system": sys_tf(0.2, 0.1)},
                {"id": "a", "system": sys_tf(0.3, 0.1)},
            ],
        ),
        "duplicate",
    ),
    (
        dict(
            MINIMAL,
            controllers={
                "family": "tf",
                "num": ["k", 0, 0],
                "den": [1, "p"],
                "dt": 1.0,
                "grid": {"k": [1.0], "p": [0.5]},
            },
        ),
        "improper",
    ),
    (
        dict(
            MINIMAL,
            controllers={
                "family": "tf",
                "num": ["k"],
                "den": [1, "q"],
                "dt": 1.0,
                "grid": {"k": [1.0]},
            },
        ),
        "have no grid",
    ),
    (
        dict(
            MINIMAL,
            controllers={
                "family": "tf",
                "num": ["k"],
                "den": ["k", 0],
                "dt": 1.0,
                "grid": {"k": [0.0]},
            },
        ),
        "den is empty or all zeros",
    ),
    (
        dict(
            MINIMAL,
            controllers={
                "family": "pi",
                "kp": [[1]],
                "ki": [[1, 2]],
                "vary": [{"gain": "kp", "entry": [0, 0], "span": 0.3, "points": 3}],
            },
        ),
        "must be equal",
    ),
    (
        dict(
            MINIMAL,
            controllers={
                "family": "pi",
                "kp": [[1]],
                "ki": [[1]],
                "vary": [{"gain": "kp", "entry": [2, 0], "span": 0.3, "points": 3}],
            },
        ),
        "outside",
    ),
    (dict(MINIMAL, scaling={"W_i": [1.0], "W_o": [-1.0]}), "positive"),
    (dict(MINIMAL, plant={"type": "tf", "num": [1], "den": [1, 0.5], "dt": -1}), "dt"),
    (
        dict(
            MINIMAL,
            plant={"type": "tf", "num": [1], "den": [1, 0.5], "dt": None},
            controllers=[{"type": "tf", "num": [0.2], "den": [1.0], "dt": None}],
            estimate_through_controller=True,
        ),
        "estimate_through_controller: the plant is continuous-time",
    ),
    (dict(MINIMAL, estimate_through_controller="maybe"), "estimate_through_controller"),
]


@pytest.mark.parametrize("data,message", BAD)
def test_bad_campaigns(data, message):
    with pytest.raises(SchemaError) as exc:
        parse_campaign(data, "camp.json")
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_mismatched_dimensions_and_time_bases_refused():
    c = parse_campaign(MINIMAL)
    with pytest.raises(CampaignError, match="mixed time bases"):
        run_campaign(c, ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]]))  # continuous truth
    with pytest.raises(CampaignError, match="truth plant is 2x1"):
        run_campaign(c, ss([[0.5]], [[1.0]], [[1.0], [1.0]], [[0.0], [0.0]], dt=1.0))


def test_non_stabilizing_controllers_are_flagged_not_dropped():
    c = parse_campaign(
        dict(
            MINIMAL,
            controllers=[
                {"id": "ok", "system": sys_tf(0.2, 0.1)},
                {"id": "bad", "system": sys_tf(5.0, 0.1)},
            ],
        )
    )
    from ccert.schemas.documents import load_system

    run = run_campaign(c, load_system(EXAMPLES / "park_siso_plant_true.json"))
    s = run.summary()
    assert s["model_unstable"] == ["bad"]
    assert "bad" in s["controllers"] and "bad" not in s["tested"]
    assert s["controllers"]["bad"]["status"] in ("undecided", "rejected")


def test_cli_certify_bad_input(tmp_path: Path):
    """Refusals of ``ccert certify``, through ``ccert.cli.main`` in this process."""
    f = tmp_path / "c.json"
    f.write_text(json.dumps(dict(MINIMAL, alpha=2)))
    truth = str(EXAMPLES / "park_siso_plant_true.json")
    p = ccert_here("certify", str(f), "--simulate-truth", truth)
    assert p.returncode == 2 and "alpha must be in [0, 1)" in p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    f.write_text(json.dumps(MINIMAL))
    p = ccert_here("certify", str(f), "--simulate-truth", str(EXAMPLES / "park_mimo_plant.json"))
    assert p.returncode == 2 and "Traceback" not in p.stderr
