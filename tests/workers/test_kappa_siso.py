"""The SISO κ kernel (workers/kappa_siso.py) inside the gap tables: the ratio form against
the two products, and tiles against the table."""

from __future__ import annotations

import numpy as np
import scipy.signal as sig

from ccert.workers.gaptable import _kappa_block, gap_table, tile_edges
from ccert.workers.lti import default_grid, ss
from ccert.workers.nugap import graph_basis
from tests.workers.test_gaptable import _tiled


def tf(num, den, dt=None):
    A, B, C, D = sig.tf2ss(num, den)
    return ss(A, B, C, D, dt)


def test_the_siso_kernel_s_ratio_form_equals_the_two_products_where_a_vanishes():
    """κ_ij = |a_i b_j − b_i a_j| is evaluated as |a_i||a_j||b_j/a_j − b_i/a_i| wherever
    no a is too small; C = 0 (a ≡ 0) and C = (z − 1)/(z − 0.5) (a = 0 at ω = 0) take the
    products for their pairs.  Against the products on the whole grid: equal to a few ε,
    every pair; tiles equal to the table bit for bit with such controllers in them."""
    rng = np.random.default_rng(3)
    ctrls = [ss([[0.0]], [[0.0]], [[0.0]], [[0.0]], 1.0), tf([1.0, -1.0], [1.0, -0.5], 1.0)]
    ctrls += [tf([k, 0.0], [1.0, p], 1.0) for k, p in rng.uniform(-0.9, 0.9, (22, 2))]
    omega = default_grid(ctrls, 64)
    assert omega[0] == 0.0 and np.all(omega[1:] > 0)
    t = gap_table(ctrls, omega=omega)
    Q = np.stack([graph_basis(c, omega) for c in ctrls])  # (n, F, 2, 1)
    ref = np.zeros((len(ctrls), len(ctrls)))
    for f in range(omega.size):
        ref = np.maximum(ref, _kappa_block(Q[:, f], Q[:, f]))
    assert np.all(np.abs(Q[0, :, 0, 0]) < 1e-300)  # C = 0: a ≡ 0
    assert abs(Q[1, 0, 0, 0]) < 1e-15 < np.abs(Q[1, 1:, 0, 0]).min()  # C(1) = 0 only
    np.testing.assert_allclose(t.kappa_grid, ref, rtol=0, atol=8 * np.finfo(float).eps)
    assert np.abs(t.kappa_grid - ref).max() > 0  # the ratio form did run (other rounding)
    edges = tile_edges(len(ctrls), 2, 1, target_entries=40)
    V, E, _W, _S = _tiled(ctrls, None, edges, omega)
    np.testing.assert_array_equal(V, t.nugap)
    np.testing.assert_array_equal(E, t.exact)
