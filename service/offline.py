"""Offline campaign runner: the whole certify loop without the service.

``run_campaign`` prepares the facts (scaling, model margins, gap table),
then alternates ``engine.plan`` with the computations it asks for (exact
gaps, band-wise κ bounds) and with tests run by a *lab*.  The lab here is
``TruthLab``: a simulated test that evaluates the truth model exactly, as
Park does in his examples (§2.6.1: "the experiment ... will be substituted
by computation of (2.5)"); its bounds are labelled kind "exact".
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ccert.schemas.campaign import Campaign
from ccert.workers.bands import band_partition, band_points, kappa_band_sups
from ccert.workers.gaptable import GapTable, gap_table
from ccert.workers.hinf import band_sup, sigma_max
from ccert.workers.lti import FloatArray, StateSpace, common_dt, freqresp
from ccert.workers.margin import b_margin, closed_loop, scale_controller, scale_plant
from ccert.workers.nugap import graph_basis, kappa_from_bases, nugap
from ccert.workers.runtime.jobs import resolve_scaling as _resolve_scaling

from .engine import Facts, Plan, Strategy, TestFact, plan
from .gap_matrix import QuantizedGaps

__all__ = [
    "CampaignError",
    "CampaignRun",
    "Lab",
    "TruthLab",
    "band_partition",
    "band_points",
    "kappa_band_sups",
    "resolve_scaling",
    "run_campaign",
]


class CampaignError(ValueError):
    """The campaign cannot be run as specified (bad input)."""


class Lab(Protocol):
    def run_test(self, test_id: str, controller: StateSpace, index: int) -> TestFact: ...


@dataclass
class TruthLab:
    """A simulated test that evaluates b(P, C) of the truth model exactly.

    Bounds: b⁻ is the certified lower bound 1/‖T‖∞⁺; b⁺ = 1/γ with γ ≤ ‖T‖∞
    attained; band lower bounds 1/sup_band σ̄(T) with certified band sups;
    point values 1/σ̄(T(jω)) by direct evaluation.
    """

    truth: StateSpace  # already scaled
    band_edges: FloatArray
    points: FloatArray
    frf: dict[str, np.ndarray] = field(default_factory=dict)

    def run_test(self, test_id: str, controller: StateSpace, index: int) -> TestFact:
        m = b_margin(self.truth, controller)
        self.frf[test_id] = freqresp(self.truth, self.points)  # what T̂ would reveal of P
        T = closed_loop(self.truth, controller)
        if not m.stable:
            # b = 0; the pointwise b(ω) of an unstable loop is still 1/σ̄(T(jω))
            zeros = np.zeros(self.band_edges.size - 1)
            pointwise = np.minimum(1.0, 1.0 / sigma_max(T, self.points)) * (1 + 1e-12)
            return TestFact(
                test_id, index, 0.0, 0.0, "exact", False, None, zeros, self.points, pointwise
            )
        bands = np.array(
            [1.0 / band_sup(T, lo, hi) for lo, hi in itertools.pairwise(self.band_edges)]
        )
        point_upper = np.minimum(1.0, 1.0 / sigma_max(T, self.points)) * (1 + 1e-12)
        b_upper = min(1.0, m.b * (1 + 1e-12))
        return TestFact(
            test_id,
            index,
            m.b_lower,
            b_upper,
            "exact",
            True,
            None,
            np.minimum(bands, 1.0),
            self.points,
            point_upper,
        )


@dataclass
class CampaignRun:
    ids: list[str]
    controllers: list[StateSpace]  # scaled
    plant: StateSpace  # scaled model
    table: GapTable
    facts: Facts
    final: Plan
    tested: list[str]
    W_i: FloatArray | None
    W_o: FloatArray | None
    log: list[dict[str, Any]]
    alpha: float
    lab: Any = None

    def summary(self) -> dict[str, Any]:
        dec = self.final.decisions
        status = {}
        for j, cid in enumerate(self.ids):
            d = dec.get(j)
            b_lower = None
            for t in self.facts.tests:
                if t.controller == j:
                    b_lower = t.b_lower
            if d is not None and d.status == "certified" and b_lower is None:
                b_lower = d.evidence.get("b_lower_implied")
                if b_lower is None and "nugap_upper" in d.evidence:
                    b_lower = float(
                        np.sin(
                            np.arcsin(d.evidence["b_lower"]) - np.arcsin(d.evidence["nugap_upper"])
                        )
                    )
            status[cid] = {
                "status": "undecided" if d is None else d.status,
                "decided_by": None if d is None else list(d.tests),
                "inequality": None if d is None else d.inequality,
                "bound": None if d is None else d.bound_kind,
                "b_lower": b_lower,
                "b_model": float(self.facts.b_model[j]),
                "reason": self.final.undecided.get(j),
            }
        return {
            "tests": len(self.tested),
            "tested": self.tested,
            "certified": [c for c, s in status.items() if s["status"] == "certified"],
            "rejected": [c for c, s in status.items() if s["status"] == "rejected"],
            "undecided": [c for c, s in status.items() if s["status"] == "undecided"],
            "alpha": self.alpha,
            "certify_level": self.facts.certify_level,
            "reject_level": self.facts.reject_level,
            "strategy": self.facts.strategy,
            # controllers whose loop with the model is unstable: kept, never proposed
            "model_unstable": [c for j, c in enumerate(self.ids) if self.facts.b_model[j] == 0.0],
            "controllers": status,
        }


def resolve_scaling(
    campaign: Campaign, plant: StateSpace, controllers: list[StateSpace]
) -> tuple[FloatArray | None, FloatArray | None, str]:
    """The constant scaling (W_i, W_o) the campaign asks for.

    Parameters
    ----------
    campaign : Campaign
        Its ``scaling``: "none", "diagonal" (optimized once for the set) or given diagonals.
    plant : StateSpace
        The model P̂.
    controllers : list of StateSpace
        The unscaled controllers.

    Returns
    -------
    W_i, W_o : FloatArray or None
        The scalings (None: none).
    how : str
        How they were chosen, for the report.

    Raises
    ------
    CampaignError
        The request cannot be met (no controller stabilizes P̂, wrong sizes).
    """
    try:
        return _resolve_scaling(campaign, plant, controllers)
    except ValueError as exc:
        raise CampaignError(str(exc)) from None


def run_campaign(
    campaign: Campaign,
    truth: StateSpace,
    *,
    strategy: Strategy | None = None,
    lab_factory: Callable[[StateSpace, FloatArray, FloatArray, StateSpace], Lab] | None = None,
    n_bands: int = 24,
    max_tests: int | None = None,
    progress: Callable[[str], None] | None = None,
    compact_table: bool = False,
) -> CampaignRun:
    """Run the certification loop to the end with a simulated lab.

    Prepares the facts (scaling, model margins b(P̂, C), the ν-gap table), then alternates
    ``engine.plan`` with the exact gaps and band κ bounds it asks for and with the tests
    it proposes, run by the lab, until the plan is done (or ``max_tests``).

    Parameters
    ----------
    campaign : Campaign
        The campaign spec (plant model P̂, controllers, α, strategy, scaling).
    truth : StateSpace
        The plant the simulated lab tests against, on P̂'s time base.
    strategy : {"park", "ccert"}, optional
        Overrides the campaign's strategy.
    lab_factory : callable, optional
        ``(truth, band_edges, points, P̂) -> Lab``; default :class:`TruthLab` (exact tests).
    n_bands : int
        Bands of the frequency-wise inference.
    max_tests : int, optional
        Stop after this many tests.
    progress : callable, optional
        Called with one line per phase.
    compact_table : bool, optional
        Plan over the table's 16-bit lower bounds (``QuantizedGaps``, as the coordinator
        holds it) instead of the float64 table.

    Returns
    -------
    CampaignRun
        The facts, the final plan, the tests in order and the log.

    Raises
    ------
    CampaignError
        Systems on different time bases, a scaling that cannot be resolved, or a set that
        cannot be prepared.
    """
    from ccert.schemas.lti import SSSystem, TFSystem, ZPKSystem

    plant_spec = campaign.plant
    assert isinstance(plant_spec, SSSystem | TFSystem | ZPKSystem)
    P_hat = plant_spec.to_state_space()
    cs = campaign.controller_set()
    ids = [e.id for e in cs.controllers]
    ctrls = [e.system.to_state_space() for e in cs.controllers]
    try:
        common_dt(P_hat, truth, *ctrls)
    except ValueError as exc:
        raise CampaignError(str(exc)) from None
    p, m = P_hat.n_outputs, P_hat.n_inputs
    if (truth.n_outputs, truth.n_inputs) != (p, m):
        raise CampaignError(f"truth plant is {truth.n_outputs}x{truth.n_inputs}, model is {p}x{m}")
    if (ctrls[0].n_outputs, ctrls[0].n_inputs) != (m, p):
        raise CampaignError(
            f"controllers are {ctrls[0].n_outputs}x{ctrls[0].n_inputs}, the plant needs {m}x{p}"
        )
    W_i, W_o, _how = resolve_scaling(campaign, P_hat, ctrls)
    Ps = scale_plant(P_hat, W_i, W_o)
    Ts = scale_plant(truth, W_i, W_o)
    Cs = [scale_controller(c, W_i, W_o) for c in ctrls]
    table = gap_table(Cs, ids=ids, plant=Ps)
    assert table.b_model is not None
    dt = P_hat.dt
    edges = band_partition(table.omega, n_bands, dt)
    points = band_points(edges)
    lab: Lab = (lab_factory or (lambda tr, e, p_, _m: TruthLab(tr, e, p_)))(Ts, edges, points, Ps)
    bases_pts = [graph_basis(c, points) for c in Cs]
    strat = strategy or campaign.strategy
    planned_table = QuantizedGaps.from_dense(table.nugap) if compact_table else table.nugap

    exact_gaps: dict[tuple[int, int], tuple[float, bool]] = {}
    kappa_bands: dict[tuple[str, int], FloatArray] = {}
    kappa_points: dict[str, FloatArray] = {}
    tests: list[TestFact] = []
    tested: list[str] = []
    log: list[dict[str, Any]] = []
    predicted: FloatArray | None = None
    frf: dict[str, np.ndarray] = {}

    def facts() -> Facts:
        return Facts(
            ids,
            table.b_model if table.b_model is not None else np.zeros(len(ids)),
            planned_table,
            tests,
            campaign.certify_level,
            campaign.reject_level,
            strat,
            campaign.allow_statistical,
            exact_gaps,
            edges,
            kappa_bands,
            kappa_points,
            predicted,
        )

    while True:
        pl = plan(facts())
        if pl.need_exact_gaps or pl.need_kappa_bands:
            for i, j in pl.need_exact_gaps:
                r = nugap(Cs[i], Cs[j])
                exact_gaps[(i, j)] = (r.nugap_upper, r.wnc.holds)
            for test_id, j in pl.need_kappa_bands:
                t = next(t for t in tests if t.test_id == test_id)
                kappa_bands[(test_id, j)] = kappa_band_sups(Cs[t.controller], Cs[j], edges)
            continue
        if not pl.proposals or (max_tests is not None and len(tested) >= max_tests):
            break
        nxt = pl.proposals[0]
        test_id = f"T{len(tested) + 1}:{ids[nxt.controller]}"
        t = lab.run_test(test_id, Cs[nxt.controller], nxt.controller)
        tests.append(t)
        tested.append(ids[nxt.controller])
        Qi = bases_pts[nxt.controller]
        kappa_points[test_id] = np.stack([kappa_from_bases(Qi, Q) for Q in bases_pts])
        lab_frf = getattr(lab, "frf", {})
        if test_id in lab_frf:  # the plant response the test revealed (ranking only)
            frf[test_id] = lab_frf[test_id]
        predicted = _predict(Cs, points, frf, table.b_model)
        log.append(
            {
                "test": test_id,
                "score": nxt.score,
                "predicted_b": nxt.predicted_b,
                "b_lower": t.b_lower,
                "b_upper": t.b_upper,
            }
        )
        if progress is not None:
            progress(f"{test_id}: b in [{t.b_lower:.4f}, {t.b_upper:.4f}]")
    return CampaignRun(ids, Cs, Ps, table, facts(), pl, tested, W_i, W_o, log, campaign.alpha, lab)


def _predict(
    Cs: Sequence[StateSpace], points: FloatArray, frf: dict[str, np.ndarray], b_model: FloatArray
) -> FloatArray | None:
    """Data-informed b(P, C_j): min over the probe points of 1/σ̄(T(P̃, C_j)); ranking only."""
    if not frf:
        return None
    # every test reveals the plant FRF at the probe points; average what they saw
    Pt = np.mean(np.stack(list(frf.values())), axis=0)
    pred = np.empty(len(Cs))
    for j, C in enumerate(Cs):
        Cw = freqresp(C, points)
        m = Pt.shape[2]
        worst = 0.0
        for k in range(points.size):
            S = np.linalg.solve(np.eye(m) + Cw[k] @ Pt[k], np.eye(m))
            T = np.vstack([Pt[k], np.eye(m)]) @ S @ np.hstack([Cw[k], np.eye(m)])
            worst = max(worst, float(np.linalg.norm(T, 2)))
        pred[j] = min(1.0, 1.0 / worst) if b_model[j] > 0 else 0.0
    return pred
