"""Real-time frequency responses by recursive least squares on sines, Holzel & Morelli
(../shared/seeds/001_e87017a9656f8ddd.txt, §II and §V, eq. (14)).

A measured channel excited at the known frequencies ω_1 … ω_N (rad per sample) is modelled
as y(k) = Σ_l β_l cos(ω_l k) − γ_l sin(ω_l k) + v(k), so that its phasor at ω_l is
Y_l = β_l + jγ_l = a_l e^{jφ_l} (a_l cos(ω k + φ_l) = β cos ω k − γ sin ω k).  The
regressors are known sines, so :class:`~ccert.workers.rls.RecursiveLS` estimates β, γ and
their covariance per sample, with colored noise, and no wait for whole periods (the sines are
not orthogonal between period ends, so the covariance's cross terms are kept).

From β̂, γ̂ and their covariance (§V): â = |Ŷ|, φ̂ = atan2(γ̂, β̂),
P(â) ≈ P(β̂) + P(γ̂) (taking â unbiased), and

    P(φ̂) ≈ (β²/a⁴) P(γ̂) + (γ²/a⁴) P(β̂) − 2 (γβ/a⁴) cov(γ̂, β̂)                  (14)

with the estimates in place of the true values.  A frequency response against a known
input phasor B_l = b_l e^{jη_l} is Ŷ_l / B_l, with P(â/b) = P(â)/b².

Bound kind: statistical (2σ of an estimated covariance), never deterministic.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .lti import ComplexArray, FloatArray
from .rls import LSEstimate, RecursiveLS


def sine_regressors(omega: FloatArray, k: FloatArray) -> FloatArray:
    """The regressors of the phasor model (module docstring).

    Parameters
    ----------
    omega : FloatArray
        (N,) the excited frequencies, rad per sample.
    k : FloatArray
        Sample indices (any shape).

    Returns
    -------
    FloatArray
        (*k.shape, 2N): x(k) = [cos ω_1 k, −sin ω_1 k, …, cos ω_N k, −sin ω_N k], so that
        θ = [β_1, γ_1, …] holds the phasors β_l + jγ_l.
    """
    w = np.asarray(omega, dtype=float)
    kk = np.asarray(k, dtype=float)
    ph = np.multiply.outer(kk, w)
    X = np.empty((*kk.shape, 2 * w.size))
    X[..., 0::2] = np.cos(ph)
    X[..., 1::2] = -np.sin(ph)
    return X


@dataclass(frozen=True)
class PhasorEstimate:
    """One channel's phasors at the design frequencies and their statistics (§V).

    ``phasor`` Ŷ_l = β̂_l + jγ̂_l; ``var_beta``, ``var_gamma``, ``cov`` the 2×2 covariance
    of (β̂_l, γ̂_l); ``magnitude`` â_l, ``magnitude_var`` P(β̂) + P(γ̂); ``phase`` φ̂_l
    (rad), ``phase_var`` eq. (14); ``n`` samples."""

    phasor: ComplexArray
    var_beta: FloatArray
    var_gamma: FloatArray
    cov: FloatArray
    magnitude: FloatArray
    magnitude_var: FloatArray
    phase: FloatArray
    phase_var: FloatArray
    n: int


def phasors(est: LSEstimate) -> PhasorEstimate:
    """The phasors, magnitudes and phases of a sine-regressor estimate, with eq. (14).

    Parameters
    ----------
    est : LSEstimate
        The estimate of θ = [β_1, γ_1, …] (``sine_regressors`` order).

    Returns
    -------
    PhasorEstimate
        Per frequency: Ŷ, the covariance of (β̂, γ̂), â with P(â) and φ̂ with P(φ̂).
    """
    beta, gamma = est.theta[0::2], est.theta[1::2]
    P = est.covariance
    # variances are ≥ 0; a noise-free fit leaves rounding of either sign (eq. (10) subtracts)
    vb = np.maximum(np.diag(P)[0::2], 0.0)
    vg = np.maximum(np.diag(P)[1::2], 0.0)
    cov = np.array([P[2 * m, 2 * m + 1] for m in range(beta.size)])
    a2 = beta**2 + gamma**2
    a4 = np.where(a2 > 0, a2**2, np.inf)  # a = 0: the phase is undetermined (variance ∞)
    phase_var = np.where(
        a2 > 0,
        np.maximum((beta**2 * vg + gamma**2 * vb - 2.0 * gamma * beta * cov) / a4, 0.0),
        np.inf,
    )
    return PhasorEstimate(
        phasor=beta + 1j * gamma,
        var_beta=vb,
        var_gamma=vg,
        cov=cov,
        magnitude=np.sqrt(a2),
        magnitude_var=vb + vg,
        phase=np.arctan2(gamma, beta),
        phase_var=phase_var,
        n=est.n,
    )


@dataclass(frozen=True)
class FrequencyResponseEstimate:
    """Ĝ_l = Ŷ_l / B_l per channel and frequency, with the 1σ of |Ĝ| (√P(â)/b) and of its
    phase (√P(φ̂), eq. (14)); ``n`` samples."""

    response: ComplexArray  # (channels, N)
    magnitude_sigma: FloatArray  # (channels, N)
    phase_sigma: FloatArray  # (channels, N), rad
    n: int


class RecursiveFRF:
    """Per-sample frequency responses of several measured channels (e.g. y and u of a loop)
    against one known injected phasor per frequency (one :class:`RecursiveLS` over the
    channels: the regressors, hence Γ and Λ, are shared).

    Parameters
    ----------
    omega : sequence of float
        The excited frequencies ω_l, rad per sample (0 < ω < π).
    input_phasor : sequence of complex
        B_l, the injected signal's phasor at each ω_l (``b cos(ω k + η)`` is b e^{jη}).
    channels : int
        Measured channels.
    s : int
        Noise autocorrelation lags beyond 0 (Holzel–Morelli's s).
    """

    def __init__(
        self, omega: Sequence[float], input_phasor: Sequence[complex], channels: int, s: int
    ) -> None:
        self.omega = np.asarray(omega, dtype=float)
        self.input_phasor = np.asarray(input_phasor, dtype=complex)
        if self.omega.ndim != 1 or self.omega.size == 0:
            raise ValueError("omega: need at least one frequency")
        if not np.all((self.omega > 0) & (self.omega < np.pi)):
            raise ValueError("omega: every frequency must lie in (0, π) rad per sample")
        if self.input_phasor.shape != self.omega.shape or np.any(self.input_phasor == 0):
            raise ValueError("input_phasor: one nonzero phasor per frequency")
        self.fit = RecursiveLS(2 * self.omega.size, s, channels)  # one Γ for all channels
        self.channels = channels
        self.k = 0

    def update(self, samples: Sequence[float]) -> None:
        """Add the next sample of every channel (index k = 0, 1, …)."""
        if len(samples) != self.channels:
            raise ValueError(f"expected {self.channels} channel samples, got {len(samples)}")
        x = sine_regressors(self.omega, np.array(float(self.k)))
        self.fit.update(x, np.asarray(samples, dtype=float))
        self.k += 1

    def update_block(self, samples: FloatArray) -> None:
        """Add the next samples (n, channels), as n :meth:`update` calls to rounding
        (:meth:`RecursiveLS.update_block`)."""
        Z = np.asarray(samples, dtype=float)
        if Z.ndim != 2 or Z.shape[1] != self.channels:
            raise ValueError(f"expected (n, {self.channels}) channel samples, got {Z.shape}")
        X = sine_regressors(self.omega, np.arange(self.k, self.k + Z.shape[0], dtype=float))
        self.fit.update_block(X, Z)
        self.k += Z.shape[0]

    @property
    def started(self) -> bool:
        return self.fit.started

    def channel_estimate(self, channel: int) -> PhasorEstimate:
        """One channel's phasors with their statistics (``phasors``)."""
        return phasors(self.fit.estimate(channel))

    def estimate(self) -> FrequencyResponseEstimate:
        """Ĝ = Ŷ/B with its 1σ magnitude and phase (statistical; ValueError before the
        sines are separable, i.e. before about one sample per regressor)."""
        est = [self.channel_estimate(c) for c in range(self.channels)]
        b = np.abs(self.input_phasor)
        return FrequencyResponseEstimate(
            response=np.array([e.phasor / self.input_phasor for e in est]),
            magnitude_sigma=np.array([np.sqrt(e.magnitude_var) / b for e in est]),
            phase_sigma=np.array([np.sqrt(e.phase_var) for e in est]),
            n=self.k,
        )
