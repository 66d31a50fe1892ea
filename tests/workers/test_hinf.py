"""H∞ norms: verification and certification around AB13DD's weak spots."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.workers.hinf import NumericalError, hinf_norm, sigma_max
from ccert.workers.lti import ss


def dense_sup(G, hi):
    w = np.concatenate([[0.0], np.logspace(-4, np.log10(hi), 200_000)])
    return float(sigma_max(G, w).max())


def test_ab13dd_tight_tolerance_failure_is_caught():
    # A Ψ system from two PI controllers: AB13DD(tol=1e-10) returns σ̄(D) = 0.0905
    # while the true peak is 0.0934 near ω = 1.2; the verification must catch it.
    G = ss(
        [[-0.70710678, 0.0], [0.02361336, -0.51214752]],
        [[0.70710678], [0.61657104]],
        [[-0.73072015, 0.51214752]],
        [[0.09053575]],
    )
    h = hinf_norm(G)
    truth = dense_sup(G, 1e4)
    assert h.value == pytest.approx(truth, rel=1e-6)
    assert h.certified and h.upper >= truth


def test_peak_at_nyquist_is_certified():
    # discrete first-order high-pass: |G| peaks at z = −1 (ω = π/dt)
    # G(z) = (z − 1)/(z + 0.5): |G(−1)| = 4, the sup over the circle
    G = ss([[-0.5]], [[1.0]], [[-1.5]], [[1.0]], dt=0.1)
    h = hinf_norm(G)
    assert h.value == pytest.approx(4.0, rel=1e-9)
    assert h.certified and 4.0 <= h.upper <= 4.0 * (1 + 1e-3)
    assert h.omega_peak == pytest.approx(np.pi / 0.1)


def test_peak_at_infinity_continuous():
    # G(s) = (s + 2)/(s + 1): |G| rises to 1 at ω = ∞ (D = 1), equal to σ̄(D)
    G = ss([[-1.0]], [[1.0]], [[1.0]], [[1.0]])
    h = hinf_norm(G)
    assert h.value == pytest.approx(2.0, rel=1e-9)  # peak at ω = 0: G(0) = 2
    G2 = ss([[-1.0]], [[1.0]], [[-0.5]], [[1.0]])  # (s + 0.5)/(s + 1): sup = 1 at ∞
    h2 = hinf_norm(G2)
    assert h2.value == pytest.approx(1.0, rel=1e-9) and h2.certified and h2.upper >= 1.0


def test_rounding_level_norm_uses_hankel_bound():
    # G − G realized without cancellation: the true norm is 0
    A = np.array([[-1.0, 0.0], [0.0, -1.0]])
    G = ss(A, [[1.0], [1.0]], [[1.0, -1.0 + 1e-17]], [[0.0]])
    h = hinf_norm(G)
    assert h.certified and h.value <= 1e-12 and h.upper <= 1e-6


def test_unstable_system_refused():
    with pytest.raises(NumericalError, match="not stable"):
        hinf_norm(ss([[1.0]], [[1.0]], [[1.0]], [[0.0]]))


def test_lightly_damped_mode():
    # ζ = 1e-3 resonance: the peak is very narrow; a grid easily misses it
    wn, z = 10.0, 1e-3
    G = ss([[0.0, 1.0], [-(wn**2), -2 * z * wn]], [[0.0], [wn**2]], [[1.0, 0.0]], [[0.0]])
    h = hinf_norm(G)
    expected = 1 / (2 * z * np.sqrt(1 - z**2))  # exact resonant peak of a 2nd-order system
    assert h.value == pytest.approx(expected, rel=1e-8) and h.certified
    assert sigma_max(G, np.logspace(-1, 2, 300)).max() < h.value  # a coarse grid is below


@pytest.mark.parametrize(
    "lo,hi", [(0.0, 5.0), (5.0, 9.9), (9.0, 11.0), (11.0, np.inf), (20.0, 30.0)]
)
def test_band_sup_bounds_dense_grid_tightly(lo, hi):
    from ccert.workers.hinf import band_sup

    wn, z = 10.0, 1e-2
    G = ss([[0.0, 1.0], [-(wn**2), -2 * z * wn]], [[0.0], [wn**2]], [[1.0, 0.0]], [[0.0]])
    w = np.linspace(lo, min(hi, 1e4), 200_001)
    dense = sigma_max(G, w).max()
    ub = band_sup(G, lo, hi)
    assert dense <= ub <= dense * (1 + 1e-4) + 1e-12


def test_band_sup_discrete_below_sigma_of_d():
    from ccert.workers.hinf import band_sup

    # (z − 1)/(z + 0.5): small at low frequency, 4 at Nyquist (= σ̄ of the bilinear D)
    G = ss([[-0.5]], [[1.0]], [[-1.5]], [[1.0]], dt=0.1)
    for lo, hi in [(0.0, 10.0), (3.0, 20.0), (10.0, np.inf)]:
        w = np.linspace(lo, min(hi, np.pi / 0.1), 20_001)
        dense = sigma_max(G, w).max()
        assert dense <= band_sup(G, lo, hi) <= dense * (1 + 1e-4)
