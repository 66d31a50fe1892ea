"""How long a closed-loop test must be: predicted b⁻/b as a function of the design.

Given the priors (M̃, ρ̃, ū, u_max), a noise amplitude v (|v(t)| ≤ v on every measured
channel) and the margin b̂ = b(P̂, C) the model predicts, the deterministic bound of a test
with period N, pre-experiment N_r, K periods and amplitude a is predicted from the same
terms the estimate computes (Park (4.19), docs/estimation.md "Between the bins"):

* bin error ε = ε_tr + ε_v, ε_tr = σ̄(Q)(u_max + ū)M̃ρ̃^{N_r+1}(1 − ρ̃^{KN})/((1−ρ̃)²√(KN)·σ_min),
  ε_v = v·√(channels·experiments·K·N)/σ_min, σ_min = σ_min(Q)·√K·min_l |U_l| of the actual
  multisine (its DFT computed here);
* between the bins, the smaller of Park's ε + Λπ/N and the periodic bound's
  ≈ 2.5·ε_v + λ_N·ε_tr + 2M̃ρ̃ᴺ/(1−ρ̃) (λ_N ≈ (2/π)ln N + 1 the Lebesgue constant, 2.5·ε_v the
  uniform noise term plus the estimated DC and Nyquist bins);
* b⁻ ≈ 1/(1/b̂ + error).

This is a *prediction* for planning: the bound that certifies is the one computed from the
record.  Two facts shape the recommendation.  Under an amplitude prior the noise term does
not average over periods or bins (it is a worst case): ε_v grows like √(bins) for a fixed
peak amplitude, so a longer period costs noise margin and buys only a smaller aliasing and
interpolation term.  The transient term falls like ρ̃^{N_r}: the pre-experiment is what
removes it.

Pure functions; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .excitation import ExcitationDesign, channel_signal, experiment_matrix, standard_design

PERIODS = (1, 2, 4)
PRE_FRACTIONS = (0.0, 0.25, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class PlanPriors:
    """What the planner needs to know about the loop and the lab."""

    M: float  # M̃ of σ̄(H(n)) ≤ M̃ρ̃ⁿ
    rho: float  # ρ̃
    u_bar: float  # |s(t)| ≤ ū before the pre-experiment
    noise_amplitude: float  # |v(t)| ≤ v on every measured channel
    n_channels: int  # p + m measured (= injected) channels


@dataclass(frozen=True)
class DesignPrediction:
    n_period: int
    n_pre: int
    periods: int
    amplitude: float
    samples: int  # every experiment, pre-experiment included
    eps_transient: float
    eps_noise: float
    error: float  # predicted bound on the error in ‖T‖∞
    interpolation: str  # "periodic" | "lipschitz": which between-bin bound is predicted
    b_lower: float  # predicted b⁻
    ratio: float  # b_lower / b̂


def _min_bin_amplitude(N: int, amplitude: float, n_inputs: int) -> tuple[float, float, float]:
    """min_l |U_l| (1/√N DFT of one period), σ̄(Q), σ_min(Q) of Park's standard design."""
    d: ExcitationDesign = standard_design(
        dt=1.0, n_inputs=n_inputs, n_period=N, amplitude=amplitude
    )
    u = channel_signal(d, 0, np.arange(N))
    U = np.abs(np.fft.rfft(u) / math.sqrt(N))[np.asarray(d.bins[0])]
    q = experiment_matrix(n_inputs)
    return float(np.min(U)), q.sigma_max, q.sigma_min


def predict(
    pr: PlanPriors,
    b_model: float,
    *,
    n_period: int,
    n_pre: int,
    periods: int,
    amplitude: float,
    _bins: tuple[float, float, float] | None = None,
) -> DesignPrediction:
    """The predicted b⁻ of one standard design (module docstring).

    Parameters
    ----------
    pr : PlanPriors
        The priors M̃, ρ̃, ū, the noise amplitude v and the number of channels.
    b_model : float
        b̂ = b(P̂, C), the margin the model predicts, in (0, 1].
    n_period : int
        N, the period in samples.
    n_pre : int
        N_r, the pre-experiment in samples.
    periods : int
        K, the number of recorded periods.
    amplitude : float
        a, the per-channel amplitude of the multisine (also taken as u_max).
    _bins : tuple of float or None, optional
        Internal: precomputed (min_l |U_l|, σ̄(Q), σ_min(Q)) for this N and amplitude.

    Returns
    -------
    DesignPrediction
        The predicted error terms ε_tr and ε_v, the total error in ‖T‖∞, which between-bin
        bound is predicted, b⁻ and b⁻/b̂.

    Raises
    ------
    ValueError
        If M̃ ≤ 0, ρ̃ is not in (0, 1), or b̂ is not in (0, 1].
    """
    if not 0 < pr.rho < 1 or pr.M <= 0:
        raise ValueError("priors: need M̃ > 0 and 0 < ρ̃ < 1")
    if not 0 < b_model <= 1:
        raise ValueError(f"the model margin b(P̂, C) must be in (0, 1], got {b_model}")
    N, K, q = n_period, periods, pr.n_channels
    Umin, qmax, qmin = _bins or _min_bin_amplitude(N, amplitude, q)
    smin = qmin * math.sqrt(K) * Umin
    rho, M = pr.rho, pr.M
    u_max = amplitude
    eps_tr = (
        qmax
        * (u_max + pr.u_bar)
        * M
        * rho ** (n_pre + 1)
        * (1 - rho ** (K * N))
        / ((1 - rho) ** 2 * math.sqrt(K * N) * smin)
    )
    eps_v = pr.noise_amplitude * math.sqrt(q * q * K * N) / smin
    lam = M * rho / (1 - rho) ** 2
    park = eps_tr + eps_v + lam * math.pi / N
    lebesgue = 2 / math.pi * math.log(N) + 1
    periodic = 2.5 * eps_v + lebesgue * eps_tr + 2 * M * rho**N / (1 - rho)
    err = min(park, periodic, M / (1 - rho))
    b_lo = min(1.0, 1.0 / (1.0 / b_model + err))
    return DesignPrediction(
        N,
        n_pre,
        K,
        amplitude,
        q * (n_pre + K * N),
        eps_tr,
        eps_v,
        err,
        "periodic" if periodic < park else "lipschitz",
        b_lo,
        b_lo / b_model,
    )


@dataclass(frozen=True)
class Plan:
    """The shortest design that reaches the target, and the candidates considered."""

    target: str
    reached: bool
    best: DesignPrediction
    candidates: tuple[DesignPrediction, ...]


def plan_test(
    pr: PlanPriors,
    b_model: float,
    *,
    amplitude: float = 1.0,
    target_ratio: float | None = 0.95,
    alpha: float | None = None,
    margin: float = 0.02,
    max_period: int = 16384,
) -> Plan:
    """The shortest standard design (fewest samples) whose predicted b⁻ reaches the target.

    Target: ``b⁻ ≥ target_ratio·b̂`` or, with ``alpha``, "certifies at α whenever the true
    b ≥ α + margin" (the predicted b⁻ for b = α + margin is at least α).  Without a design
    that reaches it, ``best`` is the one with the largest predicted ratio.

    Parameters
    ----------
    pr : PlanPriors
        The priors M̃, ρ̃, ū, the noise amplitude v and the number of channels.
    b_model : float
        b̂ = b(P̂, C), the margin the model predicts, in (0, 1].
    amplitude : float, optional
        The per-channel multisine amplitude (default 1).
    target_ratio : float or None, optional
        The target b⁻/b̂ in (0, 1) (default 0.95); not used when ``alpha`` is given.
    alpha : float or None, optional
        α in [0, 1): plan to certify at α instead (default ``None``).
    margin : float, optional
        The true b ≥ α + margin at which certification at α is planned (default 0.02).
    max_period : int, optional
        The largest period N tried; N runs over powers of two from 64 (default 16384).

    Returns
    -------
    Plan
        The target, whether it is reached, the best design and up to ten ranked candidates.

    Raises
    ------
    ValueError
        If ``alpha``, ``margin`` or ``target_ratio`` is out of range, or the priors are not
        valid (:func:`predict`).
    """
    if alpha is not None:
        if not 0 <= alpha < 1 or not 0 < alpha + margin <= 1:
            raise ValueError("alpha must be in [0, 1) and alpha + margin in (0, 1]")
        b_ref, goal = alpha + margin, alpha
        target = f"certifies at α = {alpha:g} when b ≥ {alpha + margin:g}"
    else:
        if target_ratio is None or not 0 < target_ratio < 1:
            raise ValueError("target_ratio must be in (0, 1)")
        b_ref, goal = b_model, target_ratio * b_model
        target = f"b⁻ ≥ {target_ratio:g}·b(P̂, C) = {goal:.4g}"
    out: list[DesignPrediction] = []
    N = 64
    while N <= max_period:
        bins = _min_bin_amplitude(N, amplitude, pr.n_channels)
        for K in PERIODS:
            for f in PRE_FRACTIONS:
                out.append(
                    predict(
                        pr,
                        b_ref,
                        n_period=N,
                        n_pre=int(f * N),
                        periods=K,
                        amplitude=amplitude,
                        _bins=bins,
                    )
                )
        N *= 2
    ok = [c for c in out if c.b_lower >= goal]
    if ok:
        best = min(ok, key=lambda c: (c.samples, -c.b_lower))
    else:
        best = max(out, key=lambda c: (c.b_lower, -c.samples))
    ranked = (
        sorted(ok, key=lambda c: c.samples)[:10]
        if ok
        else sorted(out, key=lambda c: -c.b_lower)[:10]
    )
    return Plan(target, bool(ok), best, tuple(ranked))
