"""Holzel–Morelli recursive least squares (workers/rls.py): the recursion equals the batch
least-squares estimate and covariance on the same samples, and its 2σ bounds cover the truth
at the stated rate with colored noise (their Example 2)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ccert.workers.rls import RecursiveLS, batch_ls

RUNS = 500  # seeded runs of the coverage check (Holzel–Morelli use 10,000 for Fig. 3)
TWO_SIGMA = 0.9545  # P(|N(0, 1)| ≤ 2)


def ma3_noise(rng: np.random.Generator, n: int, var_w: float = 10.0) -> np.ndarray:
    """Example 2's colored noise v(k) = 0.2w(k) + 0.1w(k−1) − 0.02w(k−2) − 0.01w(k−3)."""
    w = rng.normal(0.0, np.sqrt(var_w), n + 3)
    return 0.2 * w[3:] + 0.1 * w[2:-1] - 0.02 * w[1:-2] - 0.01 * w[:-3]


def schroeder(n: int, N: int = 20, T: int = 200) -> np.ndarray:
    """Example 2's Schroeder-phased input u(k) = Σ_i cos(2πik/T − πi²/N)."""
    k = np.arange(n)
    i = np.arange(1, N + 1)
    return np.cos(np.multiply.outer(k, 2 * np.pi * i / T) - np.pi * i**2 / N).sum(axis=1)


def example2(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regressors x(k) = [u(k) … u(k−3)], z = θx + v with θ = [1, −0.7, 0.3, −0.1]."""
    theta = np.array([1.0, -0.7, 0.3, -0.1])
    u = schroeder(n + 3)
    X = np.stack([u[3 - d : n + 3 - d] for d in range(4)], axis=1)
    return X, X @ theta + ma3_noise(rng, n), theta


@pytest.mark.parametrize("s", [0, 3, 6])
def test_the_recursion_equals_batch_least_squares(s: int) -> None:
    rng = np.random.default_rng(7 + s)
    X, z, _ = example2(rng, 300)
    rls = RecursiveLS(4, s)
    for k in range(300):
        rls.update(X[k], z[k])
        if k + 1 in (60, 120, 300):
            got, ref = rls.estimate(), batch_ls(X[: k + 1], z[: k + 1], s)
            assert got.n == ref.n == k + 1
            # both are rounding-limited by the conditioning of X Xᵀ (early on the lagged
            # Schroeder input is nearly collinear): compare to that rounding
            cond = float(np.linalg.cond(X[: k + 1].T @ X[: k + 1]))
            rtol = max(1e-10, 1e-14 * cond)
            big = float(np.max(np.abs(ref.theta)))
            np.testing.assert_allclose(got.theta, ref.theta, rtol=rtol, atol=rtol * big)
            # eq. (10) subtracts running sums of size mean(z²): rounding relative to that
            scale = float(np.mean(z[: k + 1] ** 2))
            np.testing.assert_allclose(
                got.autocorrelation, ref.autocorrelation, rtol=rtol, atol=1e-9 * scale
            )
            np.testing.assert_allclose(
                got.covariance, ref.covariance, rtol=10 * rtol, atol=1e-9 * scale / (k + 1)
            )
    assert rls.started


@pytest.mark.parametrize("s", [0, 3, 6])
def test_block_updates_equal_the_per_sample_recursion_and_batch_least_squares(s: int) -> None:
    """Blocks of uneven sizes (1 sample, shorter and longer than s, the start inside a
    block) give the per-sample recursion's estimate, covariance and autocorrelation."""
    rng = np.random.default_rng(11 + s)
    X, z, _ = example2(rng, 300)
    Z = np.stack([z, 0.5 * z + rng.standard_normal(300)], axis=1)  # two channels
    one, block = RecursiveLS(4, s, channels=2), RecursiveLS(4, s, channels=2)
    one.update_many(X, Z)
    edges = [0, 1, 3, 10, 11, 50, 97, 160, 161, 300]
    for a, b in itertools.pairwise(edges):
        block.update_block(X[a:b], Z[a:b])
    assert block.n == one.n == 300 and block.started
    for ch in (0, 1):
        got, ref, lsq = block.estimate(ch), one.estimate(ch), batch_ls(X, Z[:, ch], s)
        for want in (ref, lsq):
            np.testing.assert_allclose(got.theta, want.theta, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(got.autocorrelation, want.autocorrelation, rtol=1e-8)
            np.testing.assert_allclose(got.covariance, want.covariance, rtol=1e-7, atol=1e-15)
    with pytest.raises(ValueError, match="need X of shape"):
        block.update_block(X[:3, :2], Z[:3])


def test_it_starts_once_the_regressors_are_separable() -> None:
    rls = RecursiveLS(3, 1)
    x = np.array([1.0, 0.0, 0.0])
    for _ in range(5):  # one direction only: X Xᵀ stays singular
        rls.update(x, 1.0)
    assert not rls.started
    with pytest.raises(ValueError, match="still singular or ill-conditioned"):
        rls.estimate()
    rls.update(np.array([0.0, 1.0, 0.0]), 2.0)
    rls.update(np.array([0.0, 0.0, 1.0]), 3.0)
    assert rls.started
    np.testing.assert_allclose(rls.estimate().theta, [1.0, 2.0, 3.0], atol=1e-12)
    with pytest.raises(ValueError, match="p ≥ 1, s ≥ 0 and channels ≥ 1"):
        RecursiveLS(0, 1)
    with pytest.raises(ValueError, match="1 measurements"):
        rls.update(np.ones(3), np.ones(2))


def test_channels_sharing_the_regressors_are_each_their_own_fit() -> None:
    """Two channels in one RecursiveLS give each channel's single-channel estimate."""
    rng = np.random.default_rng(3)
    X, z1, _ = example2(rng, 200)
    z2 = X @ np.array([0.2, 0.1, -0.4, 0.3]) + ma3_noise(rng, 200, var_w=2.0)
    both = RecursiveLS(4, 3, channels=2)
    both.update_many(X, np.stack([z1, z2], axis=1))
    for c, z in enumerate((z1, z2)):
        one = RecursiveLS(4, 3)
        one.update_many(X, z)
        got, ref = both.estimate(c), one.estimate()
        # equal to rounding (matrix and vector products round differently; cond(XXᵀ) at the
        # start is up to 1e6)
        np.testing.assert_allclose(got.theta, ref.theta, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-8, atol=1e-14)


def test_autocorrelation_of_example_2_approaches_the_true_one() -> None:
    """Holzel–Morelli Example 2: R_vv = σ_w² [0.0505, 0.0182, −0.0050, −0.0020, 0, …]."""
    rng = np.random.default_rng(11)
    X, z, _ = example2(rng, 20_000)
    rls = RecursiveLS(4, 5)
    rls.update_many(X, z)
    R = rls.autocorrelation()
    truth = 10.0 * np.array([0.0505, 0.0182, -0.0050, -0.0020, 0.0, 0.0])
    np.testing.assert_allclose(R, truth, atol=0.02)


@pytest.mark.slow  # 500 runs of 400 samples, twice: about 18 s
def test_two_sigma_bounds_cover_the_truth_at_the_stated_rate() -> None:
    """Over RUNS seeded runs of Example 2 (colored noise, 2 periods of the input), each
    coefficient's θ̂ ± 2√P̂ covers the truth in 95.45 % ± 3σ of the sampling error; with
    the white-noise covariance (s = 0) the bounds are too narrow for this colored noise."""
    n = 400
    hit = np.zeros((2, 4))
    for run in range(RUNS):
        rng = np.random.default_rng(20261222 + run)
        X, z, theta = example2(rng, n)
        for row, s in enumerate((3, 0)):
            rls = RecursiveLS(4, s)
            rls.update_many(X, z)
            est = rls.estimate()
            hit[row] += np.abs(est.theta - theta) <= 2 * np.sqrt(np.diag(est.covariance))
    rate = hit / RUNS
    sd = np.sqrt(TWO_SIGMA * (1 - TWO_SIGMA) / RUNS)
    assert np.all(np.abs(rate[0] - TWO_SIGMA) <= 3 * sd), rate[0]
    assert np.mean(rate[1]) < TWO_SIGMA - 3 * sd, rate[1]  # white-noise P̂ undercovers
