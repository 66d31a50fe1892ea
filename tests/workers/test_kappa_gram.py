"""The Gram κ kernel (workers/kappa_gram.py) against the dense kernel and direct σ̄."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.schemas.documents import load_controller_set
from ccert.workers.gaptable import (
    WNC_SRC_LEMMA,
    controller_data,
    gap_block,
    gap_table,
    gap_tile,
)
from ccert.workers.kappa_gram import (
    gram_applies,
    gram_tolerance,
    projector_features,
    sigma_max_pairs,
)
from tests.conftest import EXAMPLES, example


def _bases(rng: np.random.Generator, n: int, q: int, c: int, spread: float) -> np.ndarray:
    """n complete unitary q×q factors near one another (spread 0: all equal)."""
    X0 = rng.normal(size=(q, q)) + 1j * rng.normal(size=(q, q))
    X = X0 + spread * (rng.normal(size=(n, q, q)) + 1j * rng.normal(size=(n, q, q)))
    full, _ = np.linalg.qr(X, mode="complete")
    return np.asarray(full)


@pytest.mark.parametrize("spread", [1e-6, 1e-3, 0.1, 3.0])
def test_the_gram_bound_is_the_frobenius_norm_and_bounds_sigma_max(spread):
    rng = np.random.default_rng(7)
    q, c = 10, 5
    full = _bases(rng, 40, q, c, spread)
    Q, Qc = full[..., :c], full[..., c:]
    phi = projector_features(Q)
    bound = c - phi @ phi.T
    M = np.einsum("jqr,iqc->ijrc", np.conj(Qc), Q)
    frob2 = np.sum(np.abs(M) ** 2, axis=(2, 3))
    tol = gram_tolerance(q, c)
    assert np.max(np.abs(bound - frob2)) < tol / 10  # the margin covers the rounding
    smax = np.linalg.svd(M, compute_uv=False)[..., 0]
    assert np.all(smax**2 <= bound + tol)


def test_sigma_max_of_pairs_is_the_largest_singular_value_whatever_the_batch():
    rng = np.random.default_rng(3)
    q, c = 10, 4
    full = _bases(rng, 30, q, c, 0.2)
    Q, QcH = full[..., :c], np.conj(np.swapaxes(full[..., c:], -1, -2))
    ii, jj = rng.integers(0, 30, 500), rng.integers(0, 30, 500)
    got = sigma_max_pairs(Q, QcH, ii, jj)
    want = np.linalg.svd(QcH[jj] @ Q[ii], compute_uv=False)[:, 0]
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    # a pair's value does not depend on the other pairs of its batch
    np.testing.assert_array_equal(sigma_max_pairs(Q, QcH, ii[7:9], jj[7:9]), got[7:9])


def test_the_gram_kernel_applies_only_where_sigma_max_is_not_the_frobenius_norm():
    assert gram_applies(10, 5) and gram_applies(4, 2)
    assert not gram_applies(2, 1) and not gram_applies(3, 1) and not gram_applies(3, 2)


def _compare(auto, dense):
    np.testing.assert_allclose(auto.nugap, dense.nugap, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(auto.kappa_grid, dense.kappa_grid, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(auto.exact, dense.exact)
    np.testing.assert_array_equal(auto.wnc, dense.wnc)
    # the dense kernel tests Lemma 3.3.1 on ‖M‖_F where it skipped σ̄, the Gram kernel on
    # σ̄ wherever its bound does not settle it: every pair the dense kernel settles by the
    # Lemma, the Gram kernel settles too
    assert np.all((dense.wnc_source != WNC_SRC_LEMMA) | (auto.wnc_source == WNC_SRC_LEMMA))


def test_f100_table_equals_the_dense_kernel():
    _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant = example("f100_plant.json")
    auto = gap_table(ctrls, plant=plant)
    dense = gap_table(ctrls, plant=plant, kernel="dense")
    _compare(auto, dense)
    np.testing.assert_array_equal(auto.wnc_source, dense.wnc_source)  # same provenance here


def test_regan_2x2_table_with_lemma_pairs_equals_the_dense_kernel():
    _ids, ctrls = load_controller_set(EXAMPLES / "regan_2x2_controllers.yaml")
    plant = example("regan_2x2_model.yaml")
    auto = gap_table(ctrls, plant=plant)
    dense = gap_table(ctrls, plant=plant, kernel="dense")
    _compare(auto, dense)
    iu = np.triu_indices(len(ctrls), 1)
    assert (auto.wnc_source[iu] == WNC_SRC_LEMMA).any()  # the Lemma pass ran and settled


def test_gram_tiles_and_chunks_equal_the_table():
    _ids, ctrls = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant = example("f100_plant.json")
    sub = ctrls[::2]
    n, h = len(sub), len(sub) // 2
    t = gap_table(sub, plant=plant)
    data = controller_data(sub, t.omega, plant=plant)
    tile = gap_tile(data[:h], data[h:], t.omega, max_block_bytes=200_000)  # many row blocks
    np.testing.assert_array_equal(tile.nugap, t.nugap[:h, h:])
    np.testing.assert_array_equal(tile.exact, t.exact[:h, h:])
    np.testing.assert_array_equal(tile.wnc, t.wnc[:h, h:])
    blk = gap_block(data[h:], t.omega, rows=n - h, n=n, row_start=h)
    np.testing.assert_array_equal(blk.nugap, t.nugap[h:, h:])
    np.testing.assert_array_equal(blk.wnc_source, t.wnc_source[h:, h:])


def test_an_unknown_kernel_is_refused():
    with pytest.raises(ValueError, match="kernel must be"):
        gap_table([example("park_mimo_C0.json")], kernel="fast")


@pytest.mark.slow
def test_f100_style_324_controllers_equal_the_dense_kernel():
    import sys

    sys.path.insert(0, str(EXAMPLES))
    from generate import f100_family  # type: ignore[import-not-found]

    from ccert.schemas.documents import parse_system

    ctrls = [parse_system(e["system"]) for e in f100_family(points=18)]
    plant = example("f100_plant.json")
    _compare(gap_table(ctrls, plant=plant), gap_table(ctrls, plant=plant, kernel="dense"))
