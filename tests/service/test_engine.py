"""The engine on hand-made facts: each inequality, its boundary and its preconditions."""

from __future__ import annotations

import math

import numpy as np

from ccert.service.engine import Facts, TestFact, plan


def facts(gaps, b_model, tests, alpha=0.3, **kw):
    n = len(b_model)
    table = np.array(gaps, dtype=float) if gaps is not None else np.zeros((n, n))
    return Facts(
        [f"c{k}" for k in range(n)],
        np.array(b_model, dtype=float),
        table,
        tests,
        alpha,
        kw.pop("beta", alpha),
        **kw,
    )


def radius(b, a):
    return math.sin(math.asin(b) - math.asin(a))


def test_park_step1_counts_and_breaks_ties_on_model_margin():
    # c0 and c1 would each certify 2 controllers; c1 has the larger b(P̂,C)
    g = [[0, 0.5, 0.05, 0.9], [0.5, 0, 0.9, 0.05], [0.05, 0.9, 0, 0.9], [0.9, 0.05, 0.9, 0]]
    pl = plan(facts(g, [0.6, 0.7, 0.2, 0.2], [], strategy="park"))
    assert [p.controller for p in pl.proposals[:2]] == [1, 0]
    assert pl.proposals[0].score == 2
    assert 2 not in {p.controller for p in pl.proposals}  # b(P̂,C) ≤ α is never proposed


def test_grid_values_never_decide_exact_gaps_are_requested():
    g = [[0, 0.1], [0.1, 0]]
    t = TestFact("T1", 0, 0.6, 0.6, "exact", True)
    pl = plan(facts(g, [0.6, 0.6], [t]))
    assert 1 not in pl.decisions and pl.need_exact_gaps == [(0, 1)]
    # with the exact gap it certifies; with a larger exact gap it does not
    ok = plan(facts(g, [0.6, 0.6], [t], exact_gaps={(0, 1): (0.1, True)}))
    assert ok.decisions[1].status == "certified" and ok.decisions[1].inequality == "Park (2.16)"
    no = plan(facts(g, [0.6, 0.6], [t], exact_gaps={(0, 1): (0.4, True)}))
    assert 1 not in no.decisions


def test_certification_is_strict_at_the_boundary():
    b, a = 0.6, 0.3
    r = radius(b, a)
    t = TestFact("T1", 0, b, b, "exact", True)
    g = [[0, r * 0.999], [r * 0.999, 0]]
    at = plan(facts(g, [b, b], [t], alpha=a, exact_gaps={(0, 1): (r, True)}))
    assert 1 not in at.decisions  # arcsin δν = arcsin b − arcsin α is not "<"
    below = plan(facts(g, [b, b], [t], alpha=a, exact_gaps={(0, 1): (r * 0.999, True)}))
    assert below.decisions[1].status == "certified"


def test_lower_bound_certifies_upper_bound_rejects():
    # b ∈ [0.32, 0.5]: the lower bound is used to certify
    t = TestFact("T1", 0, 0.32, 0.5, "deterministic", True)
    g = [[0, 0.05], [0.05, 0]]
    pl = plan(facts(g, [0.5, 0.5], [t], exact_gaps={(0, 1): (0.05, True)}))
    assert 1 not in pl.decisions  # radius from 0.32 is 0.02 < 0.05
    assert pl.decisions[0].status == "certified"  # b⁻ = 0.32 > 0.3
    # rejection uses b⁺: b ∈ [0.1, 0.2] at β = 0.3, Park (2.14)
    t2 = TestFact("T1", 0, 0.1, 0.2, "deterministic", True)
    r = math.sin(math.asin(0.3) - math.asin(0.2))
    pl2 = plan(
        facts([[0, r / 2], [r / 2, 0]], [0.5, 0.5], [t2], exact_gaps={(0, 1): (r / 2, True)})
    )
    assert pl2.decisions[1].status == "rejected" and pl2.decisions[1].inequality == "Park (2.14)"
    assert pl2.decisions[0].status == "rejected"


def test_straddling_test_decides_nothing_and_says_why():
    t = TestFact("T1", 0, 0.25, 0.35, "deterministic", True)
    pl = plan(facts([[0, 0.01], [0.01, 0]], [0.5, 0.5], [t]))
    assert not pl.decisions
    assert "straddles" in pl.undecided[0]


def test_statistical_bounds_need_opt_in():
    t = TestFact("T1", 0, 0.6, 0.6, "statistical", True, confidence=0.95)
    f0 = facts([[0, 0.1], [0.1, 0]], [0.6, 0.6], [t], exact_gaps={(0, 1): (0.1, True)})
    assert not plan(f0).decisions
    f1 = facts(
        [[0, 0.1], [0.1, 0]],
        [0.6, 0.6],
        [t],
        exact_gaps={(0, 1): (0.1, True)},
        allow_statistical=True,
    )
    d = plan(f1).decisions
    assert d[1].status == "certified" and d[1].bound_kind == "statistical"


def test_unstable_tested_loop_rejects_only_within_alpha():
    t = TestFact("T1", 0, 0.0, 0.0, "exact", False)
    g = [[0, 0.2, 0.4], [0.2, 0, 0.5], [0.4, 0.5, 0]]
    pl = plan(facts(g, [0.5, 0.5, 0.5], [t], exact_gaps={(0, 1): (0.2, True), (0, 2): (0.4, True)}))
    assert pl.decisions[1].status == "rejected"  # δν = 0.2 ≤ α = 0.3
    assert 2 not in pl.decisions


def test_pointwise_rejection_uses_a_single_frequency():
    # at ω₀ the tested loop has b(ω₀) ≤ 0.1 and κ(ω₀) = 0.1: arcsin 0.1 + arcsin 0.1 < arcsin 0.3
    pts = np.array([0.1, 1.0])
    t = TestFact("T1", 0, 0.05, 0.08, "exact", True, None, None, pts, np.array([0.9, 0.1]))
    kp = {"T1": np.array([[0.0, 0.0], [0.5, 0.1]])}
    g = [[0, 0.6], [0.6, 0]]  # sup-based Park (2.14) cannot reject: δν = 0.6
    ccert = plan(facts(g, [0.5, 0.5], [t], kappa_points=kp, exact_gaps={(0, 1): (0.6, True)}))
    assert ccert.decisions[1].status == "rejected"
    assert ccert.decisions[1].evidence["omega"] == 1.0
    park = plan(
        facts(
            g, [0.5, 0.5], [t], kappa_points=kp, strategy="park", exact_gaps={(0, 1): (0.6, True)}
        )
    )
    assert 1 not in park.decisions


def test_frequency_wise_certification_needs_band_facts_and_wnc():
    edges = np.array([0.0, 1.0, np.inf])
    pts = np.array([0.5, 2.0])
    # β = 0.9 at low frequency, 0.5 at high; κ small where β is small
    t = TestFact(
        "T1", 0, 0.5, 0.5, "exact", True, None, np.array([0.9, 0.5]), pts, np.array([0.95, 0.55])
    )
    kp = {"T1": np.array([[0, 0], [0.6, 0.05]])}
    g = [[0, 0.6], [0.6, 0]]  # sup-based fails: δν 0.6 > radius(0.5, 0.3)
    base = dict(band_edges=edges, kappa_points=kp, exact_gaps={(0, 1): (0.6, True)})
    pl = plan(facts(g, [0.5, 0.5], [t], **base))
    assert pl.need_kappa_bands == [("T1", 1)] and 1 not in pl.decisions
    kb = {("T1", 1): np.array([0.62, 0.06])}
    ok = plan(facts(g, [0.5, 0.5], [t], kappa_bands=kb, **base))
    d = ok.decisions[1]
    assert d.status == "certified" and d.inequality.startswith("pointwise Vinnicombe: min_k")
    implied = min(
        math.sin(math.asin(0.9) - math.asin(0.62)), math.sin(math.asin(0.5) - math.asin(0.06))
    )
    assert math.isclose(d.evidence["b_lower_implied"], implied)
    # the same facts with the WNC failing cannot certify
    nowpc = dict(base, exact_gaps={(0, 1): (1.0, False)})
    assert 1 not in plan(facts(g, [0.5, 0.5], [t], kappa_bands=kb, **nowpc)).decisions
    # park never uses band facts
    assert (
        1 not in plan(facts(g, [0.5, 0.5], [t], kappa_bands=kb, strategy="park", **base)).decisions
    )


def test_pointwise_rejection_never_from_an_unstable_tested_loop():
    # an unstable loop has b = 0 but its pointwise b(ω) need not be small: a small
    # "point_upper" from such a test must not reject anything
    pts = np.array([1.0])
    t = TestFact("T1", 0, 0.0, 0.0, "exact", False, None, None, pts, np.array([0.01]))
    kp = {"T1": np.array([[0.0], [0.05]])}
    g = [[0, 0.6], [0.6, 0]]
    pl = plan(facts(g, [0.5, 0.5], [t], kappa_points=kp, exact_gaps={(0, 1): (0.6, True)}))
    assert 1 not in pl.decisions


def test_a_plan_lists_the_best_max_proposals_candidates_best_first():
    """Park Step 1 over 300 candidates: the plan keeps the best MAX_PROPOSALS, in the
    order of the whole ranking (score, then the larger b(P̂,C)); tested, decided and
    b(P̂,C) ≤ α controllers are never among them."""
    from ccert.service.engine import MAX_PROPOSALS

    n = 300
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, n)
    g = np.abs(x[:, None] - x[None, :])  # δν on a line: central ones count the most
    b = rng.uniform(0.35, 0.9, n)
    b[:5] = 0.2  # never proposed
    tested = TestFact("T1", 7, 0.2, 0.95, "exact", True)  # straddles α: decides nothing
    pl = plan(facts(g, b, [tested], strategy="park"))
    assert len(pl.proposals) == MAX_PROPOSALS < n
    # the whole ranking, recomputed here: Park (2.15) counts over the undecided
    r = np.sin(np.maximum(np.arcsin(b) - np.arcsin(0.3), 0.0))
    count = (g < r[:, None]).sum(axis=1)
    cand = [i for i in range(n) if b[i] > 0.3 and i != 7]
    best = sorted(cand, key=lambda i: (-count[i], -b[i]))[:MAX_PROPOSALS]
    assert [p.controller for p in pl.proposals] == best
    assert [p.score for p in pl.proposals] == [int(count[i]) for i in best]
