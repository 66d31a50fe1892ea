"""The data of a campaign report (``schemas.report.ReportData``), from stored facts.

Two sources, one assembler (:func:`assemble`), so the coordinator's report and an offline
run's report are built by the same code from the same kinds of facts:

* :func:`from_service` — a coordinator campaign: the stored spec, controllers, model margins
  (``model_margins``), gap-table chunks (values and exact flags), exact gaps of the
  campaign's ``campaign.exact_gap`` jobs, test estimates and the stored decisions (exactly
  what ``GET /campaigns/{id}/decisions`` returns).  It only reads: nothing is planned,
  computed into the database or decided here.
* :func:`from_run` — an offline ``runner.CampaignRun`` (and a k-cell result for an infinite
  set).

Numbers that are not stored facts but evaluations of stored systems — σ̄(T(P̂, C)) of the
model on a frequency grid, σ̄(T(P, C)) of a simulated truth (``evidence.truth``) — are
labelled as such.  The b bound of a decision is the value its own inequality gives from its
stored evidence (e.g. Park (2.16): sin(arcsin b⁻ − arcsin δν⁺)), with the decision's kind.

One concept, one module (about 720 lines): the report document, from either source, built
by one assembler so both reports cannot drift.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ccert.schemas.bound_kind import BOUND_KINDS
from ccert.schemas.campaign import Campaign, TFFamily
from ccert.schemas.report import (
    BBound,
    ControllerRow,
    Counts,
    EstimateCurve,
    ExactGap,
    GapTable,
    KCellCell,
    KCellData,
    KCellTest,
    Parameters,
    ReportData,
    ScalingInfo,
    SigmaCurves,
    TestRow,
)
from ccert.workers.lti import FloatArray, StateSpace

from .encoding import jsonable
from .engine import TestFact

if TYPE_CHECKING:
    from .campaigns import CampaignService
    from .infinite import InfiniteResult
    from .offline import CampaignRun

N_OMEGA = 300  # frequency grid of the σ̄ curves
DEFAULT_MAX_GAP = 400  # the route's default size limit of the ν-gap table


# --------------------------------------------------------------------------- small helpers


def _num(x: Any) -> float | None:
    """A finite float or None."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _nums(xs: Any) -> list[float | None]:
    return [_num(x) for x in np.asarray(xs, dtype=float).ravel()]


def _inv(xs: Any) -> list[float | None]:
    """1/x elementwise; None where x ≤ 0 (no bound)."""
    a = np.asarray(xs, dtype=float).ravel()
    return [None if not (math.isfinite(v) and v > 0) else 1.0 / v for v in a]


def _asin(x: float) -> float:
    return float(np.arcsin(min(max(float(x), 0.0), 1.0)))


def decision_bound(
    outcome: str | None, kind: str | None, evidence: Mapping[str, Any] | None
) -> BBound | None:
    """The bound on b(P, C_j) that a decision's inequality gives from its stored evidence."""
    if outcome is None or evidence is None or kind not in BOUND_KINDS:
        return None
    ev = evidence

    def has(*keys: str) -> bool:
        return all(_num(ev.get(k)) is not None for k in keys)

    if outcome == "certified":
        if has("b_lower_implied"):  # pointwise Vinnicombe, tests combined
            return BBound(
                side="lower",
                value=float(ev["b_lower_implied"]),
                kind=kind,
                how="min_k max_i sin(arcsin β_ik − arcsin κ⁺_ijk)",
            )
        if has("b_lower", "nugap_upper"):  # Park (2.16)
            v = math.sin(max(_asin(ev["b_lower"]) - _asin(ev["nugap_upper"]), 0.0))
            return BBound(
                side="lower", value=v, kind=kind, how="sin(arcsin b⁻(P,C_i) − arcsin δν⁺(C_i,C_j))"
            )
        if has("b_lower"):  # the tested controller itself
            return BBound(
                side="lower", value=float(ev["b_lower"]), kind=kind, how="b⁻(P,C) of its test"
            )
        return None
    if has("b_upper_at_omega", "kappa_at_omega"):  # pointwise rejection at ω₀
        v = math.sin(min(math.pi / 2, _asin(ev["b_upper_at_omega"]) + _asin(ev["kappa_at_omega"])))
        return BBound(
            side="upper", value=v, kind=kind, how="sin(arcsin b⁺_i(ω₀) + arcsin κ_ij(ω₀))"
        )
    if has("b_upper", "nugap_upper"):  # Park (2.14)
        v = math.sin(min(math.pi / 2, _asin(ev["b_upper"]) + _asin(ev["nugap_upper"])))
        return BBound(
            side="upper", value=v, kind=kind, how="sin(arcsin b⁺(P,C_i) + arcsin δν⁺(C_i,C_j))"
        )
    if has("b_upper"):
        return BBound(
            side="upper", value=float(ev["b_upper"]), kind=kind, how="b⁺(P,C) of its test"
        )
    return None


def map_category(outcome: str | None, tested: bool, b_model: float) -> str:
    """Park Fig. 2.6's markers, plus ccert's: the map category of one controller."""
    if outcome is None:
        if tested:
            return "tested_undecided"
        return "model_unstable" if b_model == 0.0 else "untested"
    if outcome == "certified":
        return "tested_certified" if tested else "certified"
    return "tested_rejected" if tested else "rejected"


def sigma_grid(
    band_edges: FloatArray,
    points: FloatArray,
    n: int = N_OMEGA,
    systems: list[StateSpace] | None = None,
) -> FloatArray:
    """A log grid for the σ̄ panels: a decade beyond the dynamics of ``systems`` (the plant
    and the tested controllers) when given, else over the campaign's probe points and finite
    positive band edges (which reach far below any dynamics)."""
    from ccert.workers.lti import dynamics_range

    e = np.asarray(band_edges, dtype=float)
    p = np.asarray(points, dtype=float)
    cand = np.concatenate([e[np.isfinite(e) & (e > 0)], p[np.isfinite(p) & (p > 0)]])
    if systems:
        cand = np.array(dynamics_range(systems, 1.0))
    if cand.size == 0:
        cand = np.array([1e-2, 1e2])
    lo, hi = float(cand.min()), float(cand.max())
    if hi <= lo:
        lo, hi = lo / 10, lo * 10
    return np.asarray(np.geomspace(lo, hi, n), dtype=float)


def _sigma(P: StateSpace, C: StateSpace, w: FloatArray) -> FloatArray:
    from ccert.workers.hinf import sigma_max
    from ccert.workers.margin import closed_loop

    with np.errstate(all="ignore"):
        return np.asarray(sigma_max(closed_loop(P, C), w), dtype=float)


# --------------------------------------------------------------------------- estimates


def _curve_arrays(d: Mapping[str, Any]) -> tuple[Any, Any, Any, Any] | None:
    """(omega, sigma_hat, sigma_upper, sigma_lower) from one dict, in the forms an estimate
    may store: per-bin margins {omega, b_lower, b_upper[, b_nominal]} or σ̄ values
    {omega, sigma_hat[, eps | delta_T | error]}."""
    omega = d.get("omega")
    if omega is None:
        return None
    w = np.asarray(omega, dtype=float).ravel()
    n = w.size

    def arr(key: str) -> FloatArray | None:
        v = d.get(key)
        if v is None:
            return None
        a = np.asarray(v, dtype=float).ravel()
        if a.size != n:
            raise ValueError(f"{key}: {a.size} values for {n} frequencies")
        return a

    b_lo, b_hi, b_nom = arr("b_lower"), arr("b_upper"), arr("b_nominal")
    s_hat = arr("sigma_hat")
    err = next((a for a in (arr(k) for k in ("eps", "delta_T", "error")) if a is not None), None)
    with np.errstate(divide="ignore", invalid="ignore"):
        if s_hat is None and b_nom is not None:
            s_hat = np.where(b_nom > 0, 1.0 / b_nom, np.nan)
        upper = (
            np.where(b_lo > 0, 1.0 / b_lo, np.nan)
            if b_lo is not None
            else (s_hat + err if s_hat is not None and err is not None else None)
        )
        lower = (
            np.where(b_hi > 0, 1.0 / b_hi, np.nan)
            if b_hi is not None
            else (np.maximum(s_hat - err, 0.0) if s_hat is not None and err is not None else None)
        )
    if s_hat is None and upper is None and lower is None:
        return None
    return w, s_hat, upper, lower


def estimate_curve(
    detail: Mapping[str, Any] | None, kind: str
) -> tuple[EstimateCurve | None, str | None]:
    """The σ̄(T̂) curve with its error band a stored estimate carries, if any.

    Looked for (first found wins) in ``detail``, ``detail["frequency_wise"]``,
    ``detail["estimate"]`` (and its ``frequency_wise``) and ``detail["evidence"]`` (and its
    ``frequency_wise``).  Returns (curve, note); a note says why a present curve was not
    used."""
    if not detail:
        return None, None
    places: list[tuple[str, Any]] = [("detail", detail)]
    for key in ("estimate", "evidence"):
        sub = detail.get(key)
        if isinstance(sub, Mapping):
            places.append((f"detail.{key}", sub))
    cands: list[tuple[str, Mapping[str, Any]]] = []
    for name, d in places:
        cands.append((name, d))
        fw = d.get("frequency_wise")
        if isinstance(fw, Mapping):
            cands.append((f"{name}.frequency_wise", fw))
    for name, d in cands:
        try:
            got = _curve_arrays(d)
        except (TypeError, ValueError) as exc:
            return None, f"{name}: not drawn ({exc})"
        if got is None:
            continue
        w, s_hat, up, lo = got
        return EstimateCurve(
            omega=[float(x) for x in w],
            sigma_hat=None if s_hat is None else _nums(s_hat),
            sigma_upper=None if up is None else _nums(up),
            sigma_lower=None if lo is None else _nums(lo),
            kind=kind,
            source=name,
        ), None
    return None, None


# --------------------------------------------------------------------------- k-cells


def kcell_data(res: InfiniteResult) -> KCellData:
    return KCellData(
        names=list(res.names),
        box=[(float(a), float(b)) for a, b in res.box],
        alpha=float(res.alpha),
        cells=[
            KCellCell(
                center=[float(x) for x in c.center],
                half=float(c.half),
                status=c.status,
                by_test=c.by_test,
            )
            for c in res.cells
        ],
        tests=[
            KCellTest(
                theta=[float(x) for x in t.theta],
                b_lower=float(t.b_lower),
                radius=float(t.radius),
                planned_radius=float(t.planned_radius),
                certified_cells=int(t.certified_cells),
            )
            for t in res.tests
        ],
    )


def kcell_result(data: KCellData) -> InfiniteResult:
    from .infinite import Cell, InfiniteResult, InfiniteTest

    return InfiniteResult(
        names=list(data.names),
        cells=[
            Cell(np.array(c.center, dtype=float), c.half, c.status, c.by_test) for c in data.cells
        ],
        tests=[
            InfiniteTest(
                np.array(t.theta, dtype=float),
                t.b_lower,
                t.radius,
                t.planned_radius,
                t.certified_cells,
            )
            for t in data.tests
        ],
        alpha=data.alpha,
        box=[(a, b) for a, b in data.box],
    )


# --------------------------------------------------------------------------- assembly


@dataclass
class Inputs:
    """Everything the report shows, gathered from one source."""

    source: str
    campaign_id: int | None
    name: str
    status: str
    spec: Campaign
    ids: list[str]
    b_model: FloatArray
    b_model_lower: list[float | None]
    model_stable: list[bool]
    # per controller: state, outcome, tests, inequality, bound, evidence
    rows: list[dict[str, Any]]
    tests: list[TestFact]
    truths: dict[str, StateSpace | None]  # test id → scaled truth (simulated tests)
    details: dict[str, dict[str, Any]]  # test id → the stored estimate detail
    plant: StateSpace  # scaled model
    controllers: list[StateSpace]  # scaled
    gaps: GapSource
    exact_gaps: Mapping[tuple[int, int], tuple[float, bool]]
    band_edges: FloatArray
    points: FloatArray
    reasons: Mapping[int, str]
    scaling: ScalingInfo | None
    kcell: KCellData | None = None
    notes: list[str] = field(default_factory=list)
    strategy: str | None = None  # the strategy run, when it overrides the spec's


@dataclass(frozen=True)
class GapSource:
    """The ν-gap table a report draws from: its size, how many off-diagonal entries are
    exact, and any sub-table (values, exact flags) by index, so that a stored table is never
    copied whole (:func:`dense_gaps` for a table in memory)."""

    n: int
    n_exact_offdiag: int
    block: Callable[[Any], tuple[FloatArray, Any]]


def dense_gaps(nugap: FloatArray, exact: Any) -> GapSource:
    """A :class:`GapSource` over an n×n table in memory (offline runs)."""
    v = np.asarray(nugap, dtype=float)
    e = np.asarray(exact, dtype=bool)
    n = v.shape[0]
    off = int(np.count_nonzero(e & ~np.eye(n, dtype=bool))) if n else 0
    return GapSource(n, off, lambda idx: (v[np.ix_(idx, idx)], e[np.ix_(idx, idx)]))


def _gap_table(inp: Inputs, max_gap: int | None) -> GapTable:
    n = len(inp.ids)
    off = inp.gaps.n_exact_offdiag
    camp = [
        ExactGap(i=int(i), j=int(j), nugap_upper=float(g), wnc=bool(w))
        for (i, j), (g, w) in sorted(inp.exact_gaps.items())
    ]
    if max_gap is not None and max_gap == 0:
        return GapTable(
            n=n,
            omitted=True,
            decimated=False,
            max_gap=0,
            indices=[],
            values=[],
            exact=[],
            n_exact_offdiag=off,
            campaign_exact=camp,
        )
    if max_gap is not None and n > max_gap:
        idx = np.unique(np.round(np.linspace(0, n - 1, max_gap)).astype(int))
        decimated = True
    else:
        idx = np.arange(n)
        decimated = False
    sub, sub_exact = inp.gaps.block(idx)
    if not np.all(np.isfinite(sub)):
        raise ValueError(
            f"the stored ν-gap table has {int(np.sum(~np.isfinite(sub)))} missing entries"
        )
    return GapTable(
        n=n,
        omitted=False,
        decimated=decimated,
        max_gap=max_gap,
        indices=[int(i) for i in idx],
        values=[[float(x) for x in row] for row in sub],
        exact=[[bool(x) for x in row] for row in sub_exact],
        n_exact_offdiag=off,
        campaign_exact=camp,
    )


def _sigma_curves(inp: Inputs, t: TestFact, w: FloatArray) -> SigmaCurves:
    C = inp.controllers[t.controller]
    notes: list[str] = []
    model = _nums(_sigma(inp.plant, C, w))
    truth = inp.truths.get(t.test_id)
    truth_curve = truth_points = None
    pts = None if t.points is None else np.asarray(t.points, dtype=float)
    if truth is not None:
        truth_curve = _nums(_sigma(truth, C, w))
        if pts is not None:
            truth_points = _nums(_sigma(truth, C, pts))
    band_upper = point_lower = None
    if t.stable and t.band_lower is not None:
        band_upper = _inv(t.band_lower)
    elif t.band_lower is not None:
        notes.append("tested loop unstable: its band bounds say nothing about σ̄")
    if t.stable and pts is not None and t.point_upper is not None:
        point_lower = _inv(t.point_upper)
    est, note = estimate_curve(inp.details.get(t.test_id), t.kind)
    if note:
        notes.append(note)
    if truth is None and est is None and band_upper is None and point_lower is None:
        notes.append("the stored estimate has no frequency-wise data")
    return SigmaCurves(
        omega=[float(x) for x in w],
        model=model,
        truth=truth_curve,
        points=None if pts is None else [float(x) for x in pts],
        truth_points=truth_points,
        band_upper=band_upper,
        point_lower=point_lower,
        estimate=est,
        notes=notes,
    )


def assemble(inp: Inputs, *, max_gap: int | None = None, n_omega: int = N_OMEGA) -> ReportData:
    from .report_figures import controller_parameters

    spec = inp.spec
    n = len(inp.ids)
    tested = {t.controller for t in inp.tests}
    citing = {t.test_id: {"certified": 0, "rejected": 0} for t in inp.tests}
    rows: list[ControllerRow] = []
    for j, (cid, r) in enumerate(zip(inp.ids, inp.rows, strict=True)):
        outcome = r.get("outcome")
        for tid in r.get("tests") or []:
            if outcome in ("certified", "rejected") and tid in citing:
                citing[tid][outcome] += 1
        rows.append(
            ControllerRow(
                index=j,
                id=cid,
                state=str(r.get("state") or (outcome or "undecided")),
                outcome=outcome,
                status=outcome or "undecided",
                tested=j in tested,
                tests=r.get("tests"),
                inequality=r.get("inequality"),
                bound=r.get("bound"),
                b_bound=decision_bound(outcome, r.get("bound"), r.get("evidence")),
                b_model=float(inp.b_model[j]),
                b_model_lower=inp.b_model_lower[j],
                model_stable=bool(inp.model_stable[j]),
                map_category=map_category(outcome, j in tested, float(inp.b_model[j])),
                reason=None if outcome is not None else inp.reasons.get(j),
                evidence=None if r.get("evidence") is None else jsonable(r["evidence"]),
            )
        )
    w = sigma_grid(  # the σ̄ panels span the dynamics of the plant and the tested loops
        inp.band_edges,
        inp.points,
        n_omega,
        [inp.plant, *(inp.controllers[j] for j in sorted(tested))],
    )
    tests = [
        TestRow(
            number=k + 1,
            test_id=t.test_id,
            controller=inp.ids[t.controller],
            index=t.controller,
            b_lower=float(t.b_lower),
            b_upper=float(t.b_upper),
            kind=t.kind,
            confidence=t.confidence,
            stable=bool(t.stable),
            certified_citing=citing[t.test_id]["certified"],
            rejected_citing=citing[t.test_id]["rejected"],
            sigma=_sigma_curves(inp, t, w),
        )
        for k, t in enumerate(inp.tests)
    ]
    params = controller_parameters(spec, inp.ids)
    parameters = None
    if params is not None:
        names, theta = params
        parameters = Parameters(
            names=names,
            values=[[float(a), float(b)] for a, b in theta],
            source="family" if spec.family_parameters() is not None else "ids",
        )
    by = {s: sum(r.status == s for r in rows) for s in ("certified", "rejected", "undecided")}
    plant_dt = inp.plant.dt
    return ReportData(
        source=inp.source,
        campaign_id=inp.campaign_id,
        name=inp.name,
        status=inp.status,
        alpha=float(spec.alpha),
        certify_level=float(spec.certify_level),
        reject_level=float(spec.reject_level),
        strategy=str(inp.strategy or spec.strategy),
        allow_statistical=bool(spec.allow_statistical),
        dt=None if plant_dt is None else float(plant_dt),
        scaling=inp.scaling,
        counts=Counts(
            controllers=n,
            tests=len(inp.tests),
            certified=by["certified"],
            rejected=by["rejected"],
            undecided=by["undecided"],
            model_unstable=int(np.count_nonzero(inp.b_model == 0.0)),
        ),
        parameters=parameters,
        controllers=rows,
        tests=tests,
        band_edges=[float(x) if math.isfinite(x) else "inf" for x in inp.band_edges],
        points=[float(x) for x in inp.points],
        nugap=_gap_table(inp, max_gap),
        kcell=inp.kcell,
        notes=list(inp.notes),
    )


# --------------------------------------------------------------------------- sources


def from_service(
    service: CampaignService,
    campaign_id: int,
    *,
    max_gap: int | None = None,
    n_omega: int = N_OMEGA,
) -> ReportData:
    """The report data of a coordinator campaign, read from its stored facts (read only).

    Raises the service's NotFound (unknown id) or Conflict (still precomputing, failed)."""
    from sqlalchemy import select

    from ccert.schemas.documents import parse_system
    from ccert.workers.margin import diag_scaling, scale_plant

    from .campaigns import precompute
    from .campaigns.prepared import exact_offdiagonal, stored_block
    from .db.models import Estimate, GapTableChunk, ModelMargin, PlantModel
    from .engine import plan

    st = service.status(campaign_id).model_dump(mode="json")  # NotFound first
    for _attempt in range(3):
        loaded = precompute.load(service, campaign_id)  # Conflict while precomputing / failed
        dec = service.decisions(campaign_id).model_dump(mode="json")
        known = {t.test_id for t in loaded.tests}
        cited = {tid for d in dec["controllers"] for tid in (d["tests"] or [])}
        if cited <= known:  # no test recorded between the two reads
            break
    p = loaded.prepared
    names = [d["controller"] for d in dec["controllers"]]
    if names != p.ids:  # pragma: no cover - both are ordered by Controller.index
        raise RuntimeError("controllers and decisions disagree")
    with service.session_factory() as s:
        margins = {
            m.controller_id: m
            for m in s.scalars(select(ModelMargin).where(ModelMargin.campaign_id == campaign_id))
        }
        pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == campaign_id)).one()
        plant_doc = dict(pm.system)
        # the values and exact flags as stored (not the engine's 16-bit lower bounds), read
        # chunk by chunk for the report's (decimated) sub-table: no n×n copy
        n = len(p.ids)
        chunks = list(
            s.scalars(select(GapTableChunk).where(GapTableChunk.campaign_id == campaign_id))
        )
        gaps = GapSource(n, exact_offdiagonal(chunks), lambda idx: stored_block(n, chunks, idx))
        details: dict[str, dict[str, Any]] = {}
        for est in s.scalars(
            select(Estimate).where(Estimate.campaign_id == campaign_id).order_by(Estimate.id)
        ):
            d = dict(est.detail or {})
            if "test_id" in d:
                details[str(d["test_id"])] = d
    W_i, W_o = diag_scaling(p.W_i), diag_scaling(p.W_o)
    plant = scale_plant(parse_system(plant_doc, "plant model"), W_i, W_o)
    truths: dict[str, StateSpace | None] = {}
    notes: list[str] = []
    for t in loaded.tests:
        doc = loaded.truths.get(t.test_id)
        if doc is None:
            truths[t.test_id] = None
            continue
        try:
            truths[t.test_id] = scale_plant(parse_system(doc, "evidence.truth"), W_i, W_o)
        except ValueError as exc:  # stored, so valid when recorded; never fail the report
            truths[t.test_id] = None
            notes.append(f"{t.test_id}: evidence.truth not drawn ({exc})")
    pl = plan(loaded.facts())
    rows = [
        {
            "state": d["status"],
            "outcome": d["outcome"],
            "tests": d["tests"],
            "inequality": d["inequality"],
            "bound": d["bound"],
            "evidence": d["evidence"],
        }
        for d in dec["controllers"]
    ]
    mm = [margins.get(db_id) for db_id in p.db_ids]
    sc = st.get("scaling")
    scaling = None if sc is None else ScalingInfo(W_i=sc["W_i"], W_o=sc["W_o"], how=str(sc["how"]))
    if isinstance(p.spec.controllers, TFFamily):
        notes.append(
            "k-cell covers of infinite sets come from offline runs (ccert report "
            "FILE --simulate-truth P); the coordinator certifies the finite set it "
            "stores"
        )
    inp = Inputs(
        source="coordinator",
        campaign_id=campaign_id,
        name=str(st["name"]),
        status=str(st["status"]),
        spec=p.spec,
        ids=list(p.ids),
        b_model=p.b_model,
        b_model_lower=[None if m is None else _num(m.b_lower) for m in mm],
        model_stable=[
            bool(m.stable) if m is not None else bool(p.b_model[k] > 0) for k, m in enumerate(mm)
        ],
        rows=rows,
        tests=list(loaded.tests),
        truths=truths,
        details=details,
        plant=plant,
        controllers=list(p.controllers),
        gaps=gaps,
        exact_gaps=loaded.exact_gaps,
        band_edges=p.band_edges,
        points=p.points,
        reasons=pl.undecided,
        scaling=scaling,
        notes=notes,
    )
    return assemble(inp, max_gap=max_gap, n_omega=n_omega)


def from_run(
    run: CampaignRun,
    campaign: Campaign,
    *,
    infinite: InfiniteResult | None = None,
    max_gap: int | None = None,
    n_omega: int = N_OMEGA,
) -> ReportData:
    """The report data of an offline run (its facts, final plan and simulated lab)."""
    ids = list(run.ids)
    tested = {t.controller for t in run.facts.tests}
    rows: list[dict[str, Any]] = []
    for j in range(len(ids)):
        d = run.final.decisions.get(j)
        if d is None:
            rows.append(
                {
                    "state": "tested" if j in tested else "undecided",
                    "outcome": None,
                    "tests": None,
                    "inequality": None,
                    "bound": None,
                    "evidence": None,
                }
            )
            continue
        ev = {
            "tests": list(d.tests),
            "inequality": d.inequality,
            "bound": d.bound_kind,
            **jsonable(d.evidence),
        }
        rows.append(
            {
                "state": d.status,
                "outcome": d.status,
                "tests": list(d.tests),
                "inequality": d.inequality,
                "bound": d.bound_kind,
                "evidence": ev,
            }
        )
    truth: StateSpace | None = getattr(run.lab, "truth", None)
    points = getattr(run.lab, "points", None)
    if points is None:
        points = next((t.points for t in run.facts.tests if t.points is not None), np.zeros(0))
    edges = run.facts.band_edges if run.facts.band_edges is not None else np.zeros(0)
    how = (
        {"none": "none", "diagonal": "diagonal (optimized on the model)"}.get(
            campaign.scaling, "diagonal"
        )
        if isinstance(campaign.scaling, str)
        else "diagonal (given)"
    )
    scaling = ScalingInfo(
        W_i=None if run.W_i is None else [float(x) for x in np.diag(run.W_i)],
        W_o=None if run.W_o is None else [float(x) for x in np.diag(run.W_o)],
        how=how,
    )
    b_model = np.asarray(run.facts.b_model, dtype=float)
    inp = Inputs(
        source="offline",
        campaign_id=None,
        name=campaign.name or "campaign",
        status="done" if run.final.done else "ready",
        spec=campaign,
        ids=ids,
        b_model=b_model,
        b_model_lower=[None] * len(ids),
        model_stable=[bool(b > 0) for b in b_model],
        rows=rows,
        tests=list(run.facts.tests),
        truths={t.test_id: truth for t in run.facts.tests},
        details={},
        plant=run.plant,
        controllers=list(run.controllers),
        gaps=dense_gaps(run.table.nugap, run.table.exact),
        exact_gaps=run.facts.exact_gaps,
        band_edges=np.asarray(edges, dtype=float),
        points=np.asarray(points, dtype=float),
        reasons=run.final.undecided,
        scaling=scaling,
        kcell=None if infinite is None else kcell_data(infinite),
        notes=["offline run: tests simulated on the truth plant (kind exact)"],
        strategy=str(run.facts.strategy),
    )
    return assemble(inp, max_gap=max_gap, n_omega=n_omega)
