"""Park Thm 2.7.1 radius: every controller within it is ν-gap-close as claimed."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.schemas.documents import parse_system
from ccert.workers.kcell import park_siso_radius
from ccert.workers.margin import b_margin
from ccert.workers.nugap import nugap
from tests.conftest import example


def C(r1, r2):
    return parse_system({"type": "tf", "num": [r1, 0.0], "den": [1.0, r2], "dt": 1.0})


@pytest.mark.parametrize("theta0", [(-0.125, 0.125), (-0.125, 0.375), (0.3, -0.2), (0.9, 0.1)])
def test_radius_is_sound_on_random_points(theta0):
    Ph = example("park_siso_plant_model.json")
    b = b_margin(Ph, C(*theta0)).b
    r = park_siso_radius(Ph, *theta0, b=b, alpha=0.3)
    assert r.radius > 0 and r.gamma == pytest.approx(np.sin(np.arcsin(b) - np.arcsin(0.3)))
    rng = np.random.default_rng(1)
    for _ in range(25):
        ang = rng.uniform(0, 2 * np.pi)
        rad = r.radius * np.sqrt(rng.uniform(0.5, 1.0))  # bias toward the rim
        t1 = (theta0[0] + rad * np.cos(ang), theta0[1] + rad * np.sin(ang))
        g = nugap(C(*theta0), C(*t1))
        # δν ≤ γ, so arcsin δν ≤ arcsin b − arcsin α (Park (2.28), γ = sin(·) corrected)
        assert g.nugap_upper <= r.gamma * (1 + 1e-9)
        assert b_margin(Ph, C(*t1)).stable  # the Youla argument keeps P̂ stabilized


def test_no_radius_below_alpha():
    Ph = example("park_siso_plant_model.json")
    assert park_siso_radius(Ph, -0.125, 0.125, b=0.2, alpha=0.3).radius == 0.0


def test_continuous_or_mimo_plants_refused():
    with pytest.raises(ValueError, match="discrete-time SISO"):
        park_siso_radius(example("park_mimo_plant.json"), 0.1, 0.1, b=0.5, alpha=0.1)
