"""Gap-table engine: the blocked/chunked code paths against straightforward references.

No timings are asserted here (speed is measured in benchmarks/bench_gaptable.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import scipy.signal as sig

from ccert.schemas.documents import load_controller_set
from ccert.workers import gaptable as gt
from ccert.workers.coprime import right_graph_symbol
from ccert.workers.gaptable import WNC_SRC_COUNTED, WNC_SRC_LEMMA, GapTable, gap_table
from ccert.workers.lti import StateSpace, ss
from ccert.workers.margin import b_margin, b_margin_freq
from ccert.workers.nugap import kappa
from tests.conftest import EXAMPLES, example

FIELDS = ("nugap", "exact", "kappa_grid", "wnc", "wnc_source")


def park_family(n: int, seed: int) -> list[StateSpace]:
    """C(z) = ρ1 z/(z + ρ2), dt = 1, ρ1, ρ2 ~ U[−0.6, 0.6] (Park's SISO family)."""
    out = []
    for rho1, rho2 in np.random.default_rng(seed).uniform(-0.6, 0.6, size=(n, 2)):
        A, B, C, D = sig.tf2ss([rho1, 0.0], [1.0, rho2])
        out.append(ss(A, B, C, D, 1.0))
    return out


def assert_same_table(a: GapTable, b: GapTable, atol: float = 1e-12) -> None:
    np.testing.assert_array_equal(a.omega, b.omega)
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=f)
        else:
            np.testing.assert_array_equal(x, y, err_msg=f)
    if a.b_model is None:
        assert b.b_model is None
    else:
        np.testing.assert_array_equal(a.b_model, b.b_model)


def sample_pairs(n: int, k: int, seed: int) -> list[tuple[int, int]]:
    iu, ju = np.triu_indices(n, 1)
    sel = np.random.default_rng(seed).choice(iu.size, size=min(k, iu.size), replace=False)
    return [(int(iu[s]), int(ju[s])) for s in sel]


@pytest.fixture(scope="module")
def siso_set() -> tuple[list[StateSpace], StateSpace, GapTable]:
    ctrls = park_family(90, 11)
    plant = example("park_siso_plant_model.json")
    return ctrls, plant, gap_table(ctrls, plant=plant)


@pytest.fixture(scope="module")
def mimo_set() -> tuple[list[StateSpace], StateSpace, GapTable]:
    _, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    sub = [ctrls[k] for k in range(28, 45)]  # 17 controllers around the nominal (40)
    plant = example("f100_plant.json")
    return sub, plant, gap_table(sub, plant=plant, n_omega=96)


@pytest.mark.parametrize("which", ["siso_set", "mimo_set"])
def test_kappa_grid_matches_pointwise_kappa(which: str, request: Any) -> None:
    ctrls, _, t = request.getfixturevalue(which)
    for i, j in sample_pairs(len(ctrls), 25, 1):
        ref = float(np.max(kappa(ctrls[i], ctrls[j], t.omega)))
        assert t.kappa_grid[i, j] == pytest.approx(ref, abs=1e-12)
        assert t.kappa_grid[j, i] == t.kappa_grid[i, j]


@pytest.mark.parametrize("which", ["siso_set", "mimo_set"])
def test_small_blocks_give_the_same_table(which: str, request: Any) -> None:
    ctrls, plant, t = request.getfixturevalue(which)
    # max_block_bytes = 1: one row per κ block, one frequency per basis block,
    # single-row mirroring; wnc_chunk = 7: many WNC row blocks and batches
    small = gap_table(ctrls, plant=plant, omega=t.omega, max_block_bytes=1, wnc_chunk=7)
    assert_same_table(t, small)
    mid = gap_table(ctrls, plant=plant, omega=t.omega, max_block_bytes=64 * 1024)
    assert_same_table(t, mid)


def test_siso_kernel_matches_whole_set_loop(siso_set: Any) -> None:
    """The row-blocked SISO kernel (the ratio form |a_i||a_j||g_j − g_i|) equals the
    per-frequency whole-set closed form |a_i b_j − b_i a_j| to a few ε, every pair."""
    ctrls, _, t = siso_set
    symbols = [right_graph_symbol(c) for c in ctrls]
    Q, Qc = gt._graph_bases(symbols, t.omega)
    ref = np.zeros((len(ctrls), len(ctrls)))
    for f in range(t.omega.size):
        np.maximum(ref, gt._kappa_block(Q[:, f], Qc[:, f]), out=ref)
    iu = np.triu_indices(len(ctrls), 1)
    got, _ = gt._kappa_sup(symbols, t.omega, max_block_bytes=5_000)
    np.testing.assert_allclose(
        got[iu], np.minimum(ref, 1.0)[iu], rtol=0, atol=8 * np.finfo(float).eps
    )


@pytest.mark.parametrize("which", ["siso_set", "mimo_set"])
def test_lemma_matches_reference(which: str, request: Any) -> None:
    """Lemma 3.3.1 labels exactly the pairs with κ < b(P̂,C_i) or κ < b(P̂,C_j) on the grid."""
    ctrls, plant, t = request.getfixturevalue(which)
    stable = [b_margin(plant, c).stable for c in ctrls]
    bf = [b_margin_freq(plant, c, t.omega) for c in ctrls]
    pairs = sample_pairs(len(ctrls), 60 if which == "siso_set" else 10**6, 2)  # MIMO: all pairs
    n_lemma = 0
    for i, j in pairs:
        k = kappa(ctrls[i], ctrls[j], t.omega)
        # a 1e-9 margin keeps the reference away from rounding ties
        sure = (
            stable[i]
            and stable[j]
            and (bool(np.all(k < bf[i] - 1e-9)) or bool(np.all(k < bf[j] - 1e-9)))
        )
        never = not (stable[i] and stable[j]) or (
            bool(np.any(k >= bf[i] + 1e-9)) and bool(np.any(k >= bf[j] + 1e-9))
        )
        by_lemma = t.wnc_source[i, j] == WNC_SRC_LEMMA
        if sure and which == "siso_set":
            assert by_lemma, (i, j)  # SISO κ is exact at every ω, so nothing is lost
        if never:
            assert not by_lemma, (i, j)
            assert t.wnc_source[i, j] == WNC_SRC_COUNTED
        n_lemma += int(by_lemma)
    assert n_lemma > 0, "the plant should let Lemma 3.3.1 settle some sampled pairs"


def test_progress_is_monotone_and_completes(siso_set: Any, mimo_set: Any) -> None:
    for ctrls, plant, t in (siso_set, mimo_set):
        calls: list[tuple[int, int]] = []
        gap_table(
            ctrls,
            plant=plant,
            omega=t.omega,
            max_block_bytes=20_000,
            progress=lambda d, n, out=calls: out.append((d, n)),
        )
        done = [d for d, _ in calls]
        assert calls and done == sorted(done)
        assert calls[-1][0] == calls[-1][1] == t.omega.size + 1


def test_mirror_upper_in_blocks() -> None:
    X = np.random.default_rng(3).standard_normal((23, 23))
    ref = np.triu(X, 1) + np.triu(X, 1).T + np.diag(np.diag(X))
    gt._mirror_upper(X, max_block_bytes=100)
    np.testing.assert_array_equal(X, ref)


def test_single_controller_and_bad_block_size() -> None:
    C = park_family(1, 0)
    t = gap_table(C, plant=example("park_siso_plant_model.json"))
    assert t.nugap.shape == (1, 1) and t.nugap[0, 0] == 0.0 and t.exact[0, 0]
    with pytest.raises(ValueError, match="max_block_bytes"):
        gap_table(C, max_block_bytes=0)
