"""ccert.workers.record_facts: the fact numbers of one record."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import load_system
from ccert.workers.error_bounds import look_level, priors_from_model
from ccert.workers.excitation import standard_design
from ccert.workers.lti import ss
from ccert.workers.margin import b_margin
from ccert.workers.record_facts import estimate_record
from ccert.workers.rig import simulate, true_loop

EX = Path(__file__).resolve().parents[2] / "examples"
P = load_system(EX / "park_siso_plant_true.json")


def test_a_record_chosen_among_looks_is_estimated_at_their_level_and_labelled_overall() -> None:
    """``looks`` L: the fact's numbers are those of the record estimated at
    1 − (1 − c)/L (wider than at c itself, the Bonferroni price of the sequential stop),
    and the fact is labelled c; it still brackets the sampled loop's b."""
    C = ss([[-0.5]], [[1.0]], [[0.0625]], [[-0.125]], 1.0)  # ρ1 z/(z + ρ2), Park (2.17)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=3, n_pre=256)
    rec = simulate(P, C, d, rng=np.random.default_rng(7), noise=0.02, noise_kind="uniform")
    pr = priors_from_model(true_loop(P, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0)
    edges, points = np.array([0.0, 0.5, np.pi]), np.array([0.1, 1.0])

    def fact(confidence: float, looks: int = 1) -> tuple[float, float, str, float | None]:
        r = estimate_record(
            rec.injected,
            rec.measured,
            d,
            n_outputs=1,
            priors=replace(pr, noise_bound=None, noise_amplitude=None),
            band_edges=edges,
            points=points,
            statistical=True,
            confidence=confidence,
            looks=looks,
        )
        assert r.status == "ok", r.reason
        n = r.numbers
        return n.b_lower, n.b_upper, n.kind, n.confidence

    level = look_level(0.95, 6)
    assert level == pytest.approx(1 - 0.05 / 6)
    chosen, alone, at_level = fact(0.95, 6), fact(0.95), fact(level)
    assert chosen[:2] == at_level[:2] and chosen[2:] == ("statistical", 0.95)
    assert at_level[3] == level
    assert chosen[0] < alone[0]  # the stricter level widens the bound
    b = b_margin(P, C).b
    assert chosen[0] <= b <= chosen[1]


@pytest.mark.parametrize(("confidence", "looks"), [(0.0, 2), (1.0, 2), (0.95, 0)])
def test_look_level_refuses_what_is_not_a_confidence_or_a_count(
    confidence: float, looks: int
) -> None:
    with pytest.raises(ValueError, match="confidence"):
        look_level(confidence, looks)
