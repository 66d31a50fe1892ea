"""Excitation designs: Park's standard test signal and Regan's zippered multisine."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.workers.excitation import (
    DesignError,
    experiment_matrix,
    frequencies_to_bins,
    hadamard,
    make_design,
    peak_factor,
    signals,
    standard_design,
    zippered_design,
)


@pytest.mark.parametrize("n", [1, 2, 4, 8, 12, 16, 20, 24, 28, 36])
def test_true_hadamard_where_the_order_allows(n: int) -> None:
    H = hadamard(n)
    assert H is not None
    assert set(np.unique(H)) <= {-1, 1}
    np.testing.assert_array_equal(H.T @ H, n * np.eye(n, dtype=np.int64))


@pytest.mark.parametrize("n", [3, 5, 6, 10])
def test_orthogonal_fallback_is_perfectly_conditioned(n: int) -> None:
    q = experiment_matrix(n)
    assert q.kind == "orthogonal"
    assert q.cond == pytest.approx(1.0, abs=1e-10)
    assert np.max(np.abs(q.Q)) == pytest.approx(1.0)


def test_park_6x6_matrix_is_not_hadamard_and_ours_is_orthogonal() -> None:
    Park = np.ones((6, 6))
    for i in range(1, 6):
        Park[i, i] = -1
    G = Park.T @ Park
    assert not np.allclose(G, 6 * np.eye(6))  # DESIGN §0: Park's §4.5 slip
    assert np.linalg.cond(Park) > 1.5
    assert experiment_matrix(6).cond == pytest.approx(1.0)


def test_standard_signal_pre_experiment_is_periodic_park_4_10() -> None:
    d = standard_design(dt=0.1, n_inputs=2, n_period=128, periods=2, n_pre=40, max_bins=20)
    s = signals(d)
    pre, rec = s[:, :40], s[:, 40:]
    # u(t) = u(t + N) for t ∈ [−N_r, −1]
    np.testing.assert_allclose(pre, rec[:, 128 - 40 : 128], atol=1e-12)
    assert d.q_kind == "hadamard" and d.cond_Q == pytest.approx(1.0)
    assert np.max(np.abs(s)) <= 1.0 + 1e-12
    # energy only at excited bins
    W = np.abs(np.fft.rfft(rec[0, :128, 0]))
    exc = np.zeros(W.size, bool)
    exc[list(d.bins[0])] = True
    assert np.max(W[~exc]) < 1e-9 * np.max(W)


def test_zippered_sets_disjoint_with_null_bins_and_peak_factor() -> None:
    d = zippered_design(
        dt=0.01,
        n_inputs=3,
        n_period=2000,
        periods=2,
        band=(2 * np.pi * 0.5, 2 * np.pi * 10),
        null_every=1,
    )
    sets = [set(b) for b in d.bins]
    assert not (sets[0] & sets[1] or sets[1] & sets[2] or sets[0] & sets[2])
    assert d.null_bins and not (set(d.null_bins) & set().union(*sets))
    assert d.n_experiments == 1
    s = signals(d, include_pre=False)[0]
    for j in range(3):
        pf = peak_factor(s[:2000, j])
        assert pf == pytest.approx(d.peak_factor[j], rel=1e-9)
        assert pf < 2.0  # Schroeder / optimized phases: low peak factor
        assert np.max(np.abs(s[:, j])) == pytest.approx(1.0)


def test_phase_optimizer_does_not_raise_peak_factor() -> None:
    a = zippered_design(dt=0.01, n_inputs=2, n_period=1000, optimize=False)
    b = zippered_design(dt=0.01, n_inputs=2, n_period=1000, optimize=True)
    assert max(b.peak_factor) <= max(a.peak_factor) + 1e-12


def test_bad_designs_are_refused_with_a_reason() -> None:
    with pytest.raises(DesignError, match="off the DFT grid"):
        frequencies_to_bins([1.234], n_period=100, dt=0.1)
    with pytest.raises(DesignError, match="Nyquist"):
        frequencies_to_bins([40.0], n_period=100, dt=0.1)
    with pytest.raises(DesignError, match="Nyquist"):
        standard_design(dt=0.1, n_inputs=2, n_period=100, band=(0.0, 100.0))
    with pytest.raises(DesignError, match="disjoint"):
        make_design(
            method="zippered",
            dt=1.0,
            n_period=64,
            periods=1,
            n_pre=0,
            bins=[[1, 2], [2, 3]],
            amplitude=[1.0, 1.0],
        )
    with pytest.raises(DesignError, match="Nyquist"):
        make_design(
            method="standard", dt=1.0, n_period=64, periods=1, n_pre=0, bins=[[32]], amplitude=[1.0]
        )
    with pytest.raises(DesignError, match="off the DFT grid"):
        make_design(
            method="standard",
            dt=1.0,
            n_period=64,
            periods=1,
            n_pre=0,
            bins=[[2.5]],
            amplitude=[1.0],
        )  # type: ignore[list-item]
    assert frequencies_to_bins([2 * np.pi * 3 / (100 * 0.1)], 100, 0.1) == [3]
