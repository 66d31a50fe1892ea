"""Certification engine: a pure function from stored facts to decisions and a proposal.

Facts are the model margins b(P̂, C_i), the ν-gap table (grid lower bounds
with exact entries where known), exact gaps recomputed in state space, test
results with bounds of a stated kind, and per-test frequency-wise facts.
``plan(facts)`` returns every decision that the facts prove, the exact
computations that could prove more (``need_exact_gaps``, ``need_kappa_bands``),
and a ranked proposal for the next test.  Nothing here does I/O or
numerics beyond comparisons: every number a decision rests on is a stored
fact, so every step is reproducible from them (docs/design.md §3).

Inequalities used (levels a_c = certify level, a_r = reject level):

* certify, Park (2.16) / Lemma 2.4.1 (2.13) with Vinnicombe (2.6)–(2.7):
  arcsin δν⁺(C_i, C_j) < arcsin b⁻(P, C_i) − arcsin a_c  ⇒  b(P, C_j) > a_c;
* reject, Park (2.14): b⁺(P, C_i) ≤ a_r and
  arcsin δν⁺(C_i, C_j) ≤ arcsin a_r − arcsin b⁺(P, C_i)  ⇒  b(P, C_j) ≤ a_r
  (also valid for an unstable tested loop, b = 0: δν ≤ a_r < b_j would make
  (P, C_i) stable by (2.6));
* ccert only — pointwise Vinnicombe (the arcsin chordal distance is a metric
  at each ω): arcsin b_j(ω) ≥ arcsin b_i(ω) − arcsin κ_ij(ω).  With band
  facts β_ik ≤ b(P, C_i)(ω) and κ⁺_ijk ≥ κ_ij(ω) for ω in band k:
  - stability of (P, C_j) from ONE test i: WNC(C_i, C_j) and κ⁺_ijk < β_ik
    for every band (Vinnicombe; the plant-side form of Park Lemma 3.3.1);
  - b(P, C_j) ≥ min_k max_i sin(arcsin β_ik − arcsin κ⁺_ijk) > a_c
    (the infimum over ω taken after the pointwise difference, tests combined);
* ccert only — pointwise rejection: b(P, C_j) ≤ b_j(ω₀) and
  arcsin b_j(ω₀) ≤ arcsin b⁺_i(ω₀) + arcsin κ_ij(ω₀); so
  arcsin b⁺_i(ω₀) + arcsin κ_ij(ω₀) ≤ arcsin a_r at any single ω₀ rejects
  (b⁺_i(ω₀) must bound the pointwise margin, so only stable tested loops).

δν⁺ and κ⁺ are exact upper bounds (never grid values); b⁻/b⁺ carry their
bound kind (ccert.schemas.bound_kind); statistical and asserted bounds are used only when the
campaign opts in, and a decision has the weakest kind of the tests it rests on.
Predictions of b(P, C_j) only rank candidates and never decide.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ccert.schemas.bound_kind import BoundKind, weakest

from .gap_matrix import GapMatrix, as_gap_matrix

FloatArray = NDArray[np.float64]
Strategy = Literal["park", "ccert"]

# Strict inequalities are decided with this margin on the safe side, so that
# a decision never hinges on the last bits of a floating-point comparison.
SAFETY = 1e-12


@dataclass(frozen=True)
class TestFact:
    """What one closed-loop test of C_i established.

    b_lower ≤ b(P, C_i) ≤ b_upper, of kind ``kind``.  Frequency-wise:
    ``band_lower[k]`` ≤ b(P, C_i)(ω) for all ω in band k of the campaign's
    band partition; ``point_upper[k]`` ≥ b(P, C_i)(ω) at ``points[k]``.
    """

    __test__ = False  # not a pytest test class

    test_id: str
    controller: int
    b_lower: float
    b_upper: float
    kind: BoundKind
    stable: bool
    confidence: float | None = None
    band_lower: FloatArray | None = None
    points: FloatArray | None = None
    point_upper: FloatArray | None = None


@dataclass(frozen=True)
class Facts:
    """Everything the engine may use; all of it is stored by the coordinator."""

    ids: Sequence[str]
    b_model: FloatArray  # b(P̂, C_i), exact (0 where the model loop is unstable)
    # δν entries: grid lower bounds unless exact (an array, or a compact GapMatrix whose
    # entries are lower bounds of those)
    gap_table: FloatArray | GapMatrix
    tests: Sequence[TestFact]
    certify_level: float
    reject_level: float
    strategy: Strategy = "ccert"
    allow_statistical: bool = False
    # exact upper bounds δν⁺ (and WNC outcome) for pairs, keyed (min, max)
    exact_gaps: Mapping[tuple[int, int], tuple[float, bool]] = field(default_factory=dict)
    # band edges shared by all tests: band k is [edges[k], edges[k+1]]
    band_edges: FloatArray | None = None
    # κ⁺_ijk for (test_id, j): certified upper bounds of sup κ over each band
    kappa_bands: Mapping[tuple[str, int], FloatArray] = field(default_factory=dict)
    # κ_ij(points_k) for test_id: array (n, K), exact pointwise values
    kappa_points: Mapping[str, FloatArray] = field(default_factory=dict)
    # data-informed predictions of b(P, C_j), ranking only (None: use b_model)
    predicted: FloatArray | None = None
    # asserted bounds (uploaded without a record) decide only where the campaign opts in
    allow_asserted: bool = False


@dataclass(frozen=True)
class Decision:
    controller: int
    status: Literal["certified", "rejected"]
    tests: tuple[str, ...]
    inequality: str
    bound_kind: BoundKind
    evidence: dict[str, Any]


@dataclass(frozen=True)
class Proposal:
    controller: int
    score: int
    predicted_b: float
    reason: str


@dataclass(frozen=True)
class Plan:
    decisions: dict[int, Decision]
    need_exact_gaps: list[tuple[int, int]]
    need_kappa_bands: list[tuple[str, int]]
    proposals: list[Proposal]
    undecided: dict[int, str]

    @property
    def done(self) -> bool:
        return not self.proposals and not self.need_exact_gaps and not self.need_kappa_bands


def _key(i: int, j: int) -> tuple[int, int]:
    return (i, j) if i <= j else (j, i)


def _asin(x: float | FloatArray) -> Any:
    return np.arcsin(np.clip(x, 0.0, 1.0))


def plan(f: Facts) -> Plan:
    """Decisions, missing exact facts, and the ranked next tests, from the facts alone.

    A pure function of stored facts: certification by Park (2.16) (and its frequency-wise
    and exact-gap forms), rejection by (2.14), then the proposals ranked by how many
    undecided controllers each could settle (docs/certification.md).

    Parameters
    ----------
    f : Facts
        Controller ids, model margins, the gap table, the tests and the exact facts known.

    Returns
    -------
    Plan
        The decisions with their evidence, the exact gaps and band κ bounds still needed,
        the ranked proposals and why each undecided controller is undecided.
    """
    n = len(f.ids)
    a_c, a_r = f.certify_level, f.reject_level
    gaps = as_gap_matrix(f.gap_table)
    tests = [
        t
        for t in f.tests
        if (f.allow_statistical or t.kind != "statistical")
        and (f.allow_asserted or t.kind != "asserted")
    ]
    decisions: dict[int, Decision] = {}
    need_exact: set[tuple[int, int]] = set()
    need_bands: set[tuple[str, int]] = set()

    def decide(j: int, d: Decision) -> None:
        if j not in decisions:
            decisions[j] = d

    # direct evidence: the tested controller itself
    for t in tests:
        base = {
            "b_lower": t.b_lower,
            "b_upper": t.b_upper,
            "certify_level": a_c,
            "reject_level": a_r,
        }
        if t.stable and t.b_lower > a_c + SAFETY:
            decide(
                t.controller,
                Decision(
                    t.controller, "certified", (t.test_id,), "tested: b⁻(P,C) > α", t.kind, base
                ),
            )
        elif t.b_upper <= a_r:
            decide(
                t.controller,
                Decision(
                    t.controller, "rejected", (t.test_id,), "tested: b⁺(P,C) ≤ β", t.kind, base
                ),
            )

    # sup-based inference, Park (2.16) and (2.14)
    for t in tests:
        i = t.controller
        certify = t.stable and t.b_lower > a_c + SAFETY
        reject = t.b_upper <= a_r
        if not (certify or reject):
            continue
        if certify:
            radius = float(np.sin(_asin(t.b_lower) - _asin(a_c)))
            cand = np.flatnonzero(gaps.row(i) < radius)
        else:
            radius = float(np.sin(max(_asin(a_r) - _asin(t.b_upper), 0.0)))
            cand = np.flatnonzero(gaps.row(i) <= radius)
        for j in map(int, cand):
            if j == i or j in decisions:
                continue
            ex = f.exact_gaps.get(_key(i, j))
            if ex is None:
                need_exact.add(_key(i, j))
                continue
            gap, _wnc = ex
            if certify and _asin(gap) < _asin(t.b_lower) - _asin(a_c) - SAFETY:
                decide(
                    j,
                    Decision(
                        j,
                        "certified",
                        (t.test_id,),
                        "Park (2.16)",
                        t.kind,
                        {
                            "tested": f.ids[i],
                            "nugap_upper": gap,
                            "b_lower": t.b_lower,
                            "certify_level": a_c,
                        },
                    ),
                )
            elif reject and _asin(gap) <= _asin(a_r) - _asin(t.b_upper) - SAFETY:
                decide(
                    j,
                    Decision(
                        j,
                        "rejected",
                        (t.test_id,),
                        "Park (2.14)",
                        t.kind,
                        {
                            "tested": f.ids[i],
                            "nugap_upper": gap,
                            "b_upper": t.b_upper,
                            "reject_level": a_r,
                        },
                    ),
                )

    if f.strategy == "ccert":
        _pointwise_rejections(f, tests, decisions)
        _frequency_wise_certifications(f, tests, decisions, need_exact, need_bands)

    proposals = _rank(f, gaps, tests, decisions) if not need_exact and not need_bands else []
    undecided = {j: _why_undecided(f, gaps, tests, j) for j in range(n) if j not in decisions}
    return Plan(decisions, sorted(need_exact), sorted(need_bands), proposals, undecided)


def _pointwise_rejections(
    f: Facts, tests: Sequence[TestFact], decisions: dict[int, Decision]
) -> None:
    a_r = f.reject_level
    for t in tests:
        # only a stable tested loop: the data of an unstable one say nothing about
        # its pointwise b(ω), which need not be small (b(P,C) = 0 is not b(ω) = 0)
        if (
            not t.stable
            or t.point_upper is None
            or t.points is None
            or t.test_id not in f.kappa_points
        ):
            continue
        kp = f.kappa_points[t.test_id]  # (n, K)
        lhs = _asin(t.point_upper)[None, :] + _asin(kp)
        ok = lhs <= _asin(a_r) - SAFETY
        for j in map(int, np.flatnonzero(ok.any(axis=1))):
            if j in decisions:
                continue
            k = int(np.argmax(ok[j]))
            decisions[j] = Decision(
                j,
                "rejected",
                (t.test_id,),
                "pointwise Vinnicombe: arcsin b⁺_i(ω₀) + arcsin κ_ij(ω₀) ≤ arcsin β",
                t.kind,
                {
                    "tested": f.ids[t.controller],
                    "omega": float(t.points[k]),
                    "b_upper_at_omega": float(t.point_upper[k]),
                    "kappa_at_omega": float(kp[j, k]),
                    "reject_level": a_r,
                },
            )


def _frequency_wise_certifications(
    f: Facts,
    tests: Sequence[TestFact],
    decisions: dict[int, Decision],
    need_exact: set[tuple[int, int]],
    need_bands: set[tuple[str, int]],
) -> None:
    banded = [t for t in tests if t.stable and t.band_lower is not None and t.b_lower > 0]
    if not banded or f.band_edges is None:
        return
    n = len(f.ids)
    for j in range(n):
        if j in decisions:
            continue
        # screening with exact pointwise κ samples (lower bounds of the band sups)
        hopeful = [t for t in banded if _could_certify(f, t, j)]
        if not hopeful:
            continue
        missing = [(t.test_id, j) for t in hopeful if (t.test_id, j) not in f.kappa_bands]
        gaps_missing = [
            _key(t.controller, j)
            for t in hopeful
            if t.controller != j and _key(t.controller, j) not in f.exact_gaps
        ]
        if missing or gaps_missing:
            need_bands.update(missing)
            need_exact.update(gaps_missing)
            continue
        d = _certify_pointwise(f, hopeful, j)
        if d is not None:
            decisions[j] = d


def _could_certify(f: Facts, t: TestFact, j: int) -> bool:
    """Necessary condition on the pointwise samples: the bound could exceed a_c."""
    kp = f.kappa_points.get(t.test_id)
    if kp is None or t.band_lower is None or t.points is None or f.band_edges is None:
        return False
    band_of_point = np.clip(
        np.searchsorted(f.band_edges, t.points, side="right") - 1, 0, t.band_lower.size - 1
    )
    beta = t.band_lower[band_of_point]
    return bool(np.all(_asin(beta) - _asin(kp[j]) > _asin(f.certify_level)))


def _certify_pointwise(f: Facts, hopeful: Sequence[TestFact], j: int) -> Decision | None:
    a_c = f.certify_level
    # stability from a single test: WNC and κ⁺ < β in every band
    stab: TestFact | None = None
    for t in hopeful:
        if t.controller == j:
            continue
        _, wnc = f.exact_gaps[_key(t.controller, j)]
        kb = f.kappa_bands[(t.test_id, j)]
        assert t.band_lower is not None
        if wnc and np.all(kb < t.band_lower - SAFETY):
            stab = t
            break
    if stab is None:
        return None
    # level: min over bands of the best test in that band
    per_test = []
    for t in hopeful:
        assert t.band_lower is not None
        kb = f.kappa_bands[(t.test_id, j)]
        per_test.append(_asin(t.band_lower) - _asin(np.minimum(kb, 1.0)))
    best = np.max(np.array(per_test), axis=0)
    if float(np.min(best)) <= _asin(a_c) + SAFETY:
        return None
    which = np.argmax(np.array(per_test), axis=0)
    used = sorted({hopeful[int(k)].test_id for k in which} | {stab.test_id})
    return Decision(
        j,
        "certified",
        tuple(used),
        "pointwise Vinnicombe: min_k max_i sin(arcsin β_ik − arcsin κ⁺_ijk) > α",
        weakest([t.kind for t in hopeful if t.test_id in used]),
        {
            "stability_test": stab.test_id,
            "stability_nugap_upper": f.exact_gaps[_key(stab.controller, j)][0],
            "b_lower_implied": float(np.sin(np.min(best))),
            "band_tests": [hopeful[int(k)].test_id for k in which],
            "kappa_bands": {t: [float(x) for x in f.kappa_bands[(t, j)]] for t in used},
            "certify_level": a_c,
        },
    )


# proposals a plan lists, best first (GET /next shows 10; a 20,000-controller campaign's
# every candidate took 0.5 s of Python per plan)
MAX_PROPOSALS = 100


def _rank(
    f: Facts, gaps: GapMatrix, tests: Sequence[TestFact], decisions: Mapping[int, Decision]
) -> list[Proposal]:
    """Park Step 1 (strategy park) or its data-informed version (ccert): the best
    ``MAX_PROPOSALS`` candidates, best first.

    Both consider the same candidates: undecided, untested controllers with
    b(P̂,C) > α (Park's loop condition).  Park counts the undecided C_j
    within the certification radius of b(P̂,C_i), Park (2.15), ties on the
    larger b(P̂,C_i).  ccert uses the data-informed prediction b̃ of
    b(P,C_i) once a test exists; a candidate predicted to fail is scored by
    the controllers its test would reject, Park (2.14); before the first
    test, ties go to the most central candidate, whose count survives a
    true margin below the model's.
    """
    n = len(f.ids)
    a_c, a_r = f.certify_level, f.reject_level
    undecided = np.ones(n, dtype=bool)
    undecided[list(decisions)] = False
    informed = f.strategy == "ccert" and f.predicted is not None
    pred = f.predicted if (informed and f.predicted is not None) else f.b_model
    candidate = undecided & (np.asarray(f.b_model) > a_c)
    candidate[[t.controller for t in tests]] = False  # tested
    idx = np.flatnonzero(candidate)
    if not idx.size:
        return []
    p = pred[idx]
    radius = np.sin(np.maximum(_asin(p) - _asin(a_c), 0.0))  # certify, strict
    inclusive = np.zeros(idx.size, dtype=bool)
    if f.strategy == "ccert":
        fails = p <= a_c  # scored by what its test would reject, inclusive
        reject_r = np.sin(np.maximum(_asin(a_r) - _asin(np.minimum(p, a_r)), 0.0))
        radius = np.where(fails, reject_r, radius)
        inclusive = fails
    score, cover = gaps.count_within(idx, radius, inclusive, undecided)
    if f.strategy == "park" or informed:
        order = np.lexsort((-p, -score))  # most first, ties: larger b
    else:
        order = np.lexsort((-p, cover, -score))
    label = "predicted b(P,C)" if informed else "b(P̂,C)"
    out = []
    for k in order[:MAX_PROPOSALS]:
        verb = "reject" if f.strategy == "ccert" and p[k] <= a_c else "certify"
        out.append(
            Proposal(
                int(idx[k]),
                int(score[k]),
                float(p[k]),
                f"would {verb} {int(score[k])} undecided controllers if b(P,C) ≈ "
                f"{label} = {p[k]:.4f}",
            )
        )
    return out


def _why_undecided(f: Facts, gaps: GapMatrix, tests: Sequence[TestFact], j: int) -> str:
    a_c = f.certify_level
    own = [t for t in tests if t.controller == j]
    if own:
        t = own[-1]
        return (
            f"tested: {t.b_lower:.4f} ≤ b(P,C) ≤ {t.b_upper:.4f} straddles the levels "
            f"({a_c:g} / {f.reject_level:g})"
        )
    pred = f.b_model if (f.strategy == "park" or f.predicted is None) else f.predicted
    if f.b_model[j] == 0.0:
        return "does not stabilize the model P̂ (b(P̂,C) = 0); never proposed"
    if pred[j] <= a_c:
        return f"not tested: predicted b = {pred[j]:.4f} ≤ α, so not proposed"
    best = None
    for t in tests:
        if t.stable and t.b_lower > a_c:
            need = float(np.sin(_asin(t.b_lower) - _asin(a_c)))
            ex = f.exact_gaps.get(_key(t.controller, j))
            gap = gaps.value(t.controller, j) if ex is None else ex[0]
            if best is None or gap - need < best[0]:
                best = (gap - need, t, gap, need)
    if best is None:
        return "not yet reached by any certifying test"
    _, t, gap, need = best
    return f"nearest certifying test {f.ids[t.controller]}: δν = {gap:.4f}, needs < {need:.4f}"
