"""Real-time frequency responses (workers/rls_frf.py): exact on noise-free sines before a
whole period, and 2σ bounds that cover the truth at the stated rate with colored noise
(Holzel–Morelli §V, eq. (14))."""

from __future__ import annotations

import numpy as np
import pytest

from ccert.workers.rls_frf import RecursiveFRF, sine_regressors
from tests.workers.test_rls import TWO_SIGMA, ma3_noise

PERIOD = 50
OMEGA = 2 * np.pi * np.array([1, 2, 4, 7, 11]) / PERIOD  # rad per sample
INPUT = np.exp(-1j * np.pi * np.arange(1, 6) ** 2 / 5)  # Schroeder phases, unit amplitude
# a loop's two channels (y and u) as seen from the injection, at the five frequencies
TRUTH = np.array(
    [
        [0.8 - 0.3j, 0.5 + 0.1j, 0.2 - 0.4j, -0.1 - 0.2j, 0.05 + 0.02j],
        [0.3 + 0.2j, -0.4 + 0.1j, 0.6 + 0.0j, 0.3 - 0.3j, 0.1 - 0.05j],
    ]
)


def outputs(n: int, noise: np.ndarray | None = None) -> np.ndarray:
    """(n, 2): Re Σ_l G_c(ω_l) B_l e^{jω_l k} per channel, plus ``noise``."""
    k = np.arange(n)
    e = np.exp(1j * np.multiply.outer(k, OMEGA))  # (n, N)
    y = np.real(e @ (TRUTH * INPUT).T)
    return y if noise is None else y + noise


def test_noise_free_sines_give_the_response_exactly_before_a_period() -> None:
    frf = RecursiveFRF(OMEGA, INPUT, channels=2, s=2)
    y = outputs(37)  # three quarters of the fundamental period
    for row in y:
        frf.update(row)
    assert frf.started and frf.k == 37
    est = frf.estimate()
    np.testing.assert_allclose(est.response, TRUTH, atol=1e-10)
    assert np.all(est.magnitude_sigma < 1e-6)  # no noise: no spread


def test_blocks_of_samples_give_the_per_sample_estimate() -> None:
    rng = np.random.default_rng(3)
    y = outputs(230, np.stack([ma3_noise(rng, 230), ma3_noise(rng, 230)], axis=1) * 0.05)
    one, block = RecursiveFRF(OMEGA, INPUT, 2, s=3), RecursiveFRF(OMEGA, INPUT, 2, s=3)
    for row in y:
        one.update(row)
    for a in range(0, 230, 23):
        block.update_block(y[a : a + 23])
    a, b = one.estimate(), block.estimate()
    assert block.k == one.k == 230
    np.testing.assert_allclose(b.response, a.response, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b.magnitude_sigma, a.magnitude_sigma, rtol=1e-7)
    np.testing.assert_allclose(b.phase_sigma, a.phase_sigma, rtol=1e-7)
    with pytest.raises(ValueError, match="channel samples"):
        block.update_block(y[:3, :1])


def test_the_regressors_are_the_phasor_model() -> None:
    k = np.arange(10)
    X = sine_regressors(OMEGA, k)
    theta = np.empty(2 * OMEGA.size)
    Y = TRUTH[0] * INPUT
    theta[0::2], theta[1::2] = Y.real, Y.imag
    np.testing.assert_allclose(X @ theta, outputs(10)[:, 0], atol=1e-12)


@pytest.mark.slow  # 500 runs
def test_two_sigma_bounds_of_real_imaginary_and_phase_cover_at_the_stated_rate() -> None:
    """500 seeded runs of 10.5 periods with Holzel–Morelli's colored noise: β̂ ± 2σ and
    γ̂ ± 2σ cover in 95.45 % ± 3σ of the sampling error at every frequency and channel, as
    does φ̂ ± 2√P(φ̂) (eq. (14)); â ± 2√(P(β̂) + P(γ̂)) covers at least as often (the
    paper's magnitude variance is conservative)."""
    # 10.5 periods, not a whole number (the sines are not orthogonal): at 4.5 periods the
    # paper's covariance (1/n residual autocorrelation, no loss of degrees of freedom)
    # still undercovers, 93 % for 95.45 %; after a few periods it holds, as they observe
    runs, n = 500, 525
    Y = TRUTH * INPUT  # (2, N) output phasors
    hits = {"beta": 0.0, "gamma": 0.0, "phase": 0.0, "magnitude": 0.0}
    for run in range(runs):
        rng = np.random.default_rng(777 + run)
        noise = np.stack([ma3_noise(rng, n, var_w=0.5), ma3_noise(rng, n, var_w=0.5)], axis=1)
        frf = RecursiveFRF(OMEGA, INPUT, channels=2, s=3)
        for row in outputs(n, noise):
            frf.update(row)
        for c in range(2):
            ph = frf.channel_estimate(c)
            hits["beta"] += np.mean(np.abs(ph.phasor.real - Y[c].real) <= 2 * np.sqrt(ph.var_beta))
            hits["gamma"] += np.mean(
                np.abs(ph.phasor.imag - Y[c].imag) <= 2 * np.sqrt(ph.var_gamma)
            )
            dphi = np.angle(np.exp(1j * (ph.phase - np.angle(Y[c]))))
            hits["phase"] += np.mean(np.abs(dphi) <= 2 * np.sqrt(ph.phase_var))
            hits["magnitude"] += np.mean(
                np.abs(ph.magnitude - np.abs(Y[c])) <= 2 * np.sqrt(ph.magnitude_var)
            )
    trials = runs * 2  # channels; each rate averages the 5 frequencies
    rate = {k: v / trials for k, v in hits.items()}
    # the sampling error of one frequency's rate over `trials` runs (the average of 5 is no
    # noisier than one of them)
    sd = np.sqrt(TWO_SIGMA * (1 - TWO_SIGMA) / trials)
    for key in ("beta", "gamma", "phase"):
        assert abs(rate[key] - TWO_SIGMA) <= 3 * sd, rate
    assert rate["magnitude"] >= TWO_SIGMA - 3 * sd, rate


def test_bad_designs_are_refused() -> None:
    with pytest.raises(ValueError, match=r"in \(0, π\)"):
        RecursiveFRF([0.0, 1.0], [1, 1], channels=1, s=0)
    with pytest.raises(ValueError, match="one nonzero phasor per frequency"):
        RecursiveFRF([0.5, 1.0], [1], channels=1, s=0)
    frf = RecursiveFRF([0.5], [1], channels=2, s=0)
    with pytest.raises(ValueError, match="expected 2 channel samples, got 1"):
        frf.update([1.0])
