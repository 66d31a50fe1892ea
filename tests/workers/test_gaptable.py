"""Gap tables: agreement with the exact routine, flags, WNC pruning, margins."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.signal as sig

from ccert.schemas.documents import load_controller_set
from ccert.workers import table_wnc
from ccert.workers.gaptable import (
    WNC_FAILS,
    WNC_HOLDS,
    WNC_SRC_COUNTED,
    WNC_SRC_LEMMA,
    WNC_SRC_TRIANGLE,
    _b_freq,
    controller_data,
    gap_block,
    gap_table,
    gap_tile,
    pivot_uppers,
    tile_edges,
)
from ccert.workers.lti import StateSpace, default_grid, ss
from ccert.workers.margin import b_margin, b_margin_freq, scale_controller, scale_plant
from ccert.workers.nugap import nugap
from tests.conftest import EXAMPLES, example


def tf(num, den, dt=None):
    A, B, C, D = sig.tf2ss(num, den)
    return ss(A, B, C, D, dt)


@pytest.fixture(scope="module")
def park_siso():
    ids, ctrls = load_controller_set(EXAMPLES / "park_siso_controllers.json")
    plant = example("park_siso_plant_model.json")
    return ids, ctrls, plant, gap_table(ctrls, ids=ids, plant=plant)


def test_table_is_symmetric_with_zero_diagonal(park_siso):
    _, _, _, t = park_siso
    assert np.array_equal(t.nugap, t.nugap.T)
    assert np.all(np.diag(t.nugap) == 0) and np.all(np.diag(t.exact))
    assert np.array_equal(t.wnc, t.wnc.T) and np.array_equal(t.exact, t.exact.T)
    assert np.all((t.nugap >= 0) & (t.nugap <= 1))


def test_entries_are_lower_bounds_of_exact_gaps(park_siso):
    _, ctrls, _, t = park_siso
    rng = np.random.default_rng(0)
    pairs = [tuple(rng.choice(len(ctrls), 2, replace=False)) for _ in range(40)]
    for i, j in pairs:
        r = nugap(ctrls[i], ctrls[j])
        # a grid entry never exceeds the exact value (by more than rounding)
        assert t.nugap[i, j] <= r.nugap_upper + 1e-12
        assert t.kappa_grid[i, j] <= r.kappa_max * (1 + 1e-9) + 1e-12
        # a counted WNC agrees with the exact routine
        if t.wnc_source[i, j] == WNC_SRC_COUNTED:
            assert (t.wnc[i, j] == 1) == r.wnc.holds
        if t.exact[i, j]:
            assert t.nugap[i, j] == pytest.approx(r.nugap, abs=1e-9)


def test_lemma_pruning_agrees_with_counting(park_siso):
    _, ctrls, _plant, t = park_siso
    by_lemma = np.argwhere(np.triu(t.wnc_source == WNC_SRC_LEMMA, 1))
    assert len(by_lemma) > 0, "the plant should let Lemma 3.3.1 settle some pairs"
    t2 = gap_table(ctrls)  # no plant: every pair counted
    assert np.all(t2.wnc_source[np.triu_indices(len(ctrls), 1)] == WNC_SRC_COUNTED)
    for i, j in by_lemma:
        assert t2.wnc[i, j] == 1  # Lemma 3.3.1 claims the WNC; counting confirms
    np.testing.assert_allclose(t.kappa_grid, t2.kappa_grid, atol=1e-14)


def test_margins_in_the_same_pass(park_siso):
    _, ctrls, plant, t = park_siso
    assert t.b_model is not None and t.margins is not None
    for k in (0, 7, 24, 72):
        assert t.b_model[k] == pytest.approx(b_margin(plant, ctrls[k]).b, rel=1e-12)


def test_exact_gap_turns_entry_exact(park_siso):
    _, ctrls, _, t = park_siso
    i, j = 3, 30
    r = t.exact_gap(i, j)
    assert t.exact[i, j] and t.exact[j, i]
    assert t.nugap[i, j] == t.nugap[j, i] == pytest.approx(r.nugap_upper)
    assert r.nugap == pytest.approx(nugap(ctrls[i], ctrls[j]).nugap)


def test_wnc_failure_is_exact_one():
    C0, C1 = example("wnc_fail_C0.json"), example("wnc_fail_C1.json")
    C2 = tf([-1.0], [1.0, 7.0])
    t = gap_table([C0, C1, C2], ids=["a", "b", "c"])
    assert t.nugap[0, 1] == 1.0 and t.exact[0, 1] and t.wnc[0, 1] == 0
    assert t.kappa_grid[0, 1] < 0.25  # κ-sup alone would have been small
    assert t.wnc[1, 2] == 1 and not t.exact[1, 2]  # a grid lower bound
    assert t.nugap[1, 2] <= t.exact_gap(1, 2).nugap_upper


def test_mimo_f100_corner_gaps_and_progress():
    ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    sub = [0, 8, 72, 80, 40]  # the four ±30 % corners, then the nominal
    calls = []
    t = gap_table(
        [ctrls[k] for k in sub],
        ids=[ids[k] for k in sub],
        plant=example("f100_plant.json"),
        progress=lambda d, n: calls.append((d, n)),
    )
    assert calls and calls[-1][0] == calls[-1][1]
    # DESIGN §5: unscaled gaps from the nominal to the ±30 % corners ≈ 0.026
    for k in range(4):
        exact = t.exact_gap(4, k).nugap
        assert exact == pytest.approx(0.026, abs=0.003)
        assert t.kappa_grid[4, k] <= exact * (1 + 1e-9)
    assert np.all(t.b_model > 0)


def test_scaled_table_matches_scaled_exact():
    C0, C1 = example("park_mimo_C0.json"), example("park_mimo_C1.json")
    W_i, W_o = np.diag([0.5, 2.0]), np.diag([3.0, 0.7])
    t = gap_table([C0, C1], W_i=W_i, W_o=W_o, n_omega=800)
    r = nugap(C0, C1, W_i=W_i, W_o=W_o)
    assert t.nugap[0, 1] <= r.nugap_upper
    assert t.nugap[0, 1] == pytest.approx(r.nugap, rel=1e-3)
    assert t.exact_gap(0, 1).nugap == pytest.approx(r.nugap, rel=1e-12)


def test_discrete_set_with_unit_circle_poles():
    ctrls = [tf([k, 0.0], [1.0, -1.0], 1.0) for k in (0.1, 0.2, 0.4)]
    ctrls.append(tf([0.3, 0.0], [1.0, 0.5], 1.0))
    t = gap_table(ctrls)
    for i, j in itertools.combinations(range(4), 2):
        r = nugap(ctrls[i], ctrls[j])
        assert t.nugap[i, j] <= r.nugap_upper + 1e-12
        assert (t.wnc[i, j] == 1) == r.wnc.holds


def _tiled(ctrls, plant, edges, omega):
    """The table assembled from square tiles (gap_block on the diagonal, gap_tile off it)."""
    data = controller_data(ctrls, omega, plant=plant)
    n = len(ctrls)
    V, E = np.full((n, n), np.nan), np.zeros((n, n), dtype=bool)
    W, S = np.zeros((n, n), dtype=np.int8), np.zeros((n, n), dtype=np.int8)
    for k, (r0, r1) in enumerate(edges):
        for c0, c1 in edges[k:]:
            if c0 == r0:
                b = gap_block(data[r0:r1], omega, rows=r1 - r0, n=r1, row_start=r0)
            else:
                b = gap_tile(data[r0:r1], data[c0:c1], omega, row_start=r0)
                assert b.shape == (r1 - r0, c1 - c0) and b.row_start == r0
            for X, x in ((V, b.nugap), (E, b.exact), (W, b.wnc), (S, b.wnc_source)):
                X[r0:r1, c0:c1] = x
                X[c0:c1, r0:r1] = x.T
    return V, E, W, S


def test_square_tiles_give_the_table_siso_bit_for_bit(park_siso):
    _ids, ctrls, plant, _t = park_siso
    t = gap_table(ctrls, plant=plant)  # the fixture's table is made exact in places by others
    edges = tile_edges(len(ctrls), 2, 1, target_entries=200)
    assert len(edges) >= 4 and edges[0][0] == 0 and edges[-1][1] == len(ctrls)
    V, E, W, S = _tiled(ctrls, plant, edges, t.omega)
    np.testing.assert_array_equal(V, t.nugap)
    np.testing.assert_array_equal(E, t.exact)
    np.testing.assert_array_equal(W, t.wnc)
    np.testing.assert_array_equal(S, t.wnc_source)
    assert (S == WNC_SRC_LEMMA).any() and (S == WNC_SRC_COUNTED).any()  # both paths ran


def test_square_tiles_give_the_mimo_table_to_rounding():
    _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant = example("f100_plant.json")
    sub = ctrls[::3]  # 27 of the 81, every corner region
    t = gap_table(sub, plant=plant)
    edges = tile_edges(len(sub), 10, 5, target_entries=42 * 40)
    assert len(edges) >= 4
    V, E, W, _S = _tiled(sub, plant, edges, t.omega)
    # other GEMM block shapes: the same values to rounding, the same flags and WNC outcomes
    np.testing.assert_allclose(V, t.nugap, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(E, t.exact)
    np.testing.assert_array_equal(W, t.wnc)


def test_tile_edges_are_equal_blocks_and_refuse_an_empty_table():
    assert tile_edges(10, 2, 1, target_entries=16) == [(0, 3), (3, 6), (6, 9), (9, 10)]
    # a large table: side √target, so a tile needs 2·2048 controllers, not n
    e = tile_edges(20_000, 2, 1)
    assert e[0] == (0, 2048) and e[-1][1] == 20_000
    assert all(b - a == 2048 for a, b in e[:-1])
    assert tile_edges(20_000, 10, 5)[0] == (0, 647)  # F100-style: weight 10
    # a small one still has min_blocks blocks for the workers
    assert len(tile_edges(100, 2, 1)) == 4
    assert tile_edges(1, 2, 1) == [(0, 1)]
    with pytest.raises(ValueError, match="n ≥ 1"):
        tile_edges(0, 2, 1)
    with pytest.raises(ValueError, match="at least one"):
        gap_tile([], [], np.array([0.1, 1.0]))


@pytest.mark.parametrize(
    "case", ["park, discrete", "continuous, PI controllers", "plant integrator", "dt = 0.1"]
)
def test_siso_pointwise_margin_from_graph_bases_equals_the_closed_loop_response(case, park_siso):
    """b(P̂, C)(ω) = |d_P M + n_P N| (the Lemma 3.3.1 data of the SISO table) against
    1/σ̄(T(P̂, C)(jω)) of the closed loop, ``b_margin_freq``."""
    if case == "park, discrete":
        _ids, ctrls, plant, _t = park_siso
    elif case == "continuous, PI controllers":
        plant = tf([1.0], [1.0, 2.0, 1.0])
        ctrls = [tf([kp, ki], [1.0, 0.0]) for kp in (0.5, 1.0, 3.0) for ki in (0.1, 1.0)]
    elif case == "plant integrator":
        plant = tf([1.0], [1.0, 0.0])
        ctrls = [tf([k], [1.0]) for k in (0.2, 1.0, 5.0)] + [tf([1.0, 1.0], [1.0, 3.0])]
    else:
        plant = tf([0.1], [1.0, -0.9], dt=0.1)
        ctrls = [tf([k, 0.0], [1.0, -0.5], dt=0.1) for k in (0.5, 2.0, 8.0)]
    omega = default_grid([*ctrls, plant], 256)
    stable = np.array([b_margin(plant, c).stable for c in ctrls])
    got = _b_freq(plant, ctrls, omega, stable)
    for k, c in enumerate(ctrls):
        if stable[k]:
            np.testing.assert_allclose(got[k], b_margin_freq(plant, c, omega), atol=1e-12)
        else:
            assert np.all(got[k] == -np.inf)
    assert stable.any()


@pytest.mark.parametrize("case", ["f100 5×5", "regan 2×2", "park 2×2 scaled", "2×3 unstable"])
def test_mimo_pointwise_margin_from_graph_bases_equals_the_closed_loop_response(case):
    """b(P̂, C)(ω) = σ_min(Q̃_Cᴴ J Q_P) (the Lemma 3.3.1 data of the MIMO table) against
    1/σ̄(T(P̂, C)(jω)) of the closed loop, ``b_margin_freq``."""
    W_i = W_o = None
    if case == "f100 5×5":
        _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
        ctrls, plant = ctrls[::20], example("f100_plant.json")
    elif case == "regan 2×2":
        _ids, ctrls = load_controller_set(EXAMPLES / "regan_2x2_controllers.yaml")
        ctrls, plant = ctrls[::6], example("regan_2x2_model.yaml")
    elif case == "park 2×2 scaled":
        ctrls = [example("park_mimo_C0.json"), example("park_mimo_C1.json")]
        plant = example("park_mimo_plant.json")
        W_i, W_o = np.diag([0.5, 2.0]), np.diag([3.0, 0.7])
    else:  # a 2-output, 3-input plant; one controller destabilizes it
        plant = ss(
            [[-1.0, 0.2], [0.0, -2.0]],
            [[1.0, 0.0, 0.5], [0.0, 1.0, 0.2]],
            np.eye(2),
            np.zeros((2, 3)),
        )
        ctrls = [
            ss([[-3.0]], [[1.0, 0.5]], [[1.0], [0.2], [0.1]], k * np.ones((3, 2)))
            for k in (0.1, -4.0)
        ]
    omega = default_grid([*ctrls, plant], 256)
    Ps = scale_plant(plant, W_i, W_o)
    scaled = [scale_controller(c, W_i, W_o) for c in ctrls]
    stable = np.array([b_margin(plant, c, W_i=W_i, W_o=W_o).stable for c in ctrls])
    got = _b_freq(Ps, scaled, omega, stable)
    for k, c in enumerate(scaled):
        if stable[k]:
            np.testing.assert_allclose(got[k], b_margin_freq(Ps, c, omega), atol=1e-12)
        else:
            assert np.all(got[k] == -np.inf)
    assert stable.any() and (case != "2×3 unstable" or not stable.all())


def test_the_triangle_rule_settles_only_pairs_whose_counted_wnc_holds(monkeypatch):
    """δν is a metric: δν⁺(C_k, C_i) + δν⁺(C_k, C_j) < 1 through a pivot k proves the WNC of
    (i, j) (a failed one would make δν(C_i, C_j) = 1).  With sign-flipped controllers in
    the set, whose WNC with the others fails, the table equals the counted one everywhere."""
    _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant = example("f100_plant.json")
    flipped = [StateSpace(c.A, c.B, -c.C, -c.D, c.dt) for c in ctrls[:3]]
    mixed = ctrls[::2] + flipped
    monkeypatch.setattr(table_wnc, "TRIANGLE_MIN_CONTROLLERS", 2)
    t = gap_table(mixed, plant=plant)
    monkeypatch.setattr(table_wnc, "TRIANGLE_MIN_CONTROLLERS", 10**9)
    counted = gap_table(mixed, plant=plant)
    by_triangle = t.wnc_source == WNC_SRC_TRIANGLE
    assert by_triangle.sum() > len(mixed) ** 2 // 2  # most pairs
    assert np.all(counted.wnc[by_triangle] == WNC_HOLDS)
    assert (counted.wnc == WNC_FAILS).any() and not (counted.wnc_source == WNC_SRC_TRIANGLE).any()
    np.testing.assert_array_equal(t.wnc, counted.wnc)  # the failures are still counted
    np.testing.assert_array_equal(t.nugap, counted.nugap)
    np.testing.assert_array_equal(t.exact, counted.exact)
    # the pivot's bounds are certified: each is ≥ the grid value of its row
    k = table_wnc.triangle_pivot(len(mixed))
    uppers = pivot_uppers(mixed, k)
    assert uppers[k] == 0.0 and np.all(uppers >= t.kappa_grid[k] - 1e-12)
    assert np.all(uppers[-3:] == 1.0)  # the flipped controllers' WNC with the pivot fails


def test_tiles_with_the_pivot_bounds_give_the_triangle_table(monkeypatch):
    """The tiles' WNC triangle rule (``uppers`` of their controllers) settles the pairs
    ``gap_table`` settles through the same pivot: the same table, flag for flag."""
    _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant = example("f100_plant.json")
    sub = ctrls[::3]
    monkeypatch.setattr(table_wnc, "TRIANGLE_MIN_CONTROLLERS", 2)
    t = gap_table(sub, plant=plant)
    assert (t.wnc_source == WNC_SRC_TRIANGLE).any()
    u = pivot_uppers(sub, table_wnc.triangle_pivot(len(sub)))
    data = controller_data(sub, t.omega, plant=plant)
    edges = tile_edges(len(sub), 10, 5, target_entries=42 * 40)
    for k, (r0, r1) in enumerate(edges):
        for c0, c1 in edges[k:]:
            if c0 == r0:
                b = gap_block(
                    data[r0:], t.omega, rows=r1 - r0, n=len(sub), row_start=r0, uppers=u[r0:]
                )
                block = np.s_[r0:r1, r0:]
            else:
                b = gap_tile(data[r0:r1], data[c0:c1], t.omega, uppers=np.r_[u[r0:r1], u[c0:c1]])
                block = np.s_[r0:r1, c0:c1]
            np.testing.assert_array_equal(b.wnc_source, t.wnc_source[block])
            np.testing.assert_array_equal(b.wnc, t.wnc[block])
            np.testing.assert_allclose(b.nugap, t.nugap[block], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="pivot bounds"):
        gap_tile(data[:2], data[2:4], t.omega, uppers=u[:3])
