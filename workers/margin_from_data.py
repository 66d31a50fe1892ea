"""b(P, C) from a closed-loop test record: ETFE, bounds, κ margins and warnings.

This is the pure function behind ``ccert estimate``.  It never returns a
margin silently when the data contradict the assumptions: growth over the
record (instability), leakage on the input, energy at non-excited bins
(nonlinearity or saturation), low SNR and inconsistent priors all produce
warnings, and a contradiction between the priors and the data sets the
guaranteed lower bound to 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .error_bounds import (
    MarginBound,
    Priors,
    deterministic_bound,
    element_radii,
    full_matrices,
    noise_bound_from_data,
    period_scatter,
    statistical_bound,
)
from .etfe import (
    ComplexArray,
    EstimationError,
    Etfe,
    FloatArray,
    estimate,
    estimate_through_controller,
)
from .excitation import ExcitationDesign
from .kappa_margins import KappaResult, input_sensitivity, kappa_summary

GROWTH_RATIO = 2.0
LEAKAGE_RTOL = 1e-6
LOW_SNR = 0.25


@dataclass(frozen=True)
class MarginEstimate:
    """Everything ``ccert estimate`` reports."""

    bound: MarginBound  # the primary bound (deterministic if all priors are priors)
    statistical: MarginBound | None
    etfe: Etfe
    priors: Priors | None
    kappa: KappaResult | None
    warnings: tuple[str, ...]
    growth_ratio: float


def q_sigma_max(design: ExcitationDesign) -> float:
    """σ̄(Q) (√n for the zippered column of ones).

    Parameters
    ----------
    design : ExcitationDesign
        The design whose experiment matrix Q (n_inputs × n_experiments) is used.

    Returns
    -------
    float
        The largest singular value of Q.
    """
    return float(np.linalg.svd(design.Q, compute_uv=False)[0])


def check_growth(measured: FloatArray, periods: int) -> float:
    """RMS of the last period (or quarter) over the first: ≫ 1 suggests instability.

    Parameters
    ----------
    measured : FloatArray
        (n_experiments, K·N, channels) float, the measured signals z.
    periods : int
        K; with fewer than 2 periods the record is cut in quarters instead.

    Returns
    -------
    float
        The ratio of the RMS of the last segment to the first (``inf`` for a diverging
        record, 1 for an all-zero one).
    """
    z = np.asarray(measured, dtype=float)
    L = z.shape[1]
    seg = L // periods if periods >= 2 else max(L // 4, 1)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging record is the point
        first = float(np.sqrt(np.mean(z[:, :seg] ** 2)))
        last = float(np.sqrt(np.mean(z[:, -seg:] ** 2)))
    if not math.isfinite(last):
        return math.inf
    return last / first if first > 0 else (math.inf if last > 0 else 1.0)


def _leakage(injected: FloatArray, design: ExcitationDesign) -> float:
    """Fraction of injected energy outside the excited bins of the record."""
    w = np.asarray(injected, dtype=float)
    Wf = np.abs(np.fft.rfft(w, axis=1)) ** 2
    K = design.periods
    exc = np.zeros(Wf.shape[1], dtype=bool)
    for b in design.excited_bins():
        exc[b * K] = True
    tot = float(Wf.sum())
    return float(Wf[:, ~exc, :].sum() / tot) if tot > 0 else 0.0


def _distortion_ratio(measured: FloatArray, design: ExcitationDesign) -> float | None:
    """Mean output power on periodic non-excited bins over that on noise-only bins."""
    K = design.periods
    z = np.asarray(measured, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        Zf = np.abs(np.fft.rfft(z, axis=1)) ** 2
    F = Zf.shape[1]
    exc = {b * K for b in design.excited_bins()}
    per = [i for i in range(1, F - 1) if i % K == 0 and i not in exc]
    if design.null_bins:
        per = sorted(set(per) | {b * K for b in design.null_bins})
    noise = [i for i in range(1, F - 1) if i % K != 0]
    if len(per) < 3:
        return None
    pn = float(Zf[:, noise, :].mean()) if noise else 0.0
    pp = float(Zf[:, per, :].mean())
    if pn <= 0:
        return math.inf if pp > 1e-20 * float(Zf.mean()) else None
    return pp / pn


def estimate_margin(
    injected: FloatArray,
    measured: FloatArray,
    design: ExcitationDesign,
    *,
    n_outputs: int,
    priors: Priors | None,
    confidence: float = 0.95,
    actuator_limit: float | None = None,
    kappa: bool = True,
    periodic: bool = True,
    controller_bins: ComplexArray | None = None,
) -> MarginEstimate:
    """ETFE (Park (4.18)), bound (Park Thm 4.3.1 or statistical), κ margins, warnings.

    ``priors=None``: only the statistical bound (needs ≥ 2 periods).
    ``priors.noise_bound=None``: V̄ estimated from non-excited bins at
    ``confidence``; the bound is then labelled statistical.  ``periodic=False``: Park's
    between-bin bound alone (for comparisons).

    Parameters
    ----------
    injected : FloatArray
        (n_experiments, K·N, p + m) float, the injected signals w = [r; d].
    measured : FloatArray
        (n_experiments, K·N, p + m) float, the measured signals z = [y; u].
    design : ExcitationDesign
        The design the record was taken with.
    n_outputs : int
        p, the number of plant outputs (z = [y (p); u (m)]).
    priors : Priors or None
        The priors (M̃, ρ̃, ū, u_max, noise bound), or ``None``.
    confidence : float, optional
        Confidence level of the statistical bounds (default 0.95).
    actuator_limit : float or None, optional
        The actuator limit, to warn about samples of u at it (default ``None``).
    kappa : bool, optional
        Also compute Regan's κ margins of the input sensitivity (default ``True``).
    periodic : bool, optional
        Use the periodic between-bin bound as well as Park's (default ``True``).
    controller_bins : ComplexArray or None, optional
        (n_bins, m, p) complex, the tested controller's C(e^{jθ_l}) at the design's bins:
        the rig ran exactly this C, and a record of fewer experiments than inputs is
        estimated through it as T̂ = X̂·[C, I]
        (:func:`~ccert.workers.etfe.estimate_through_controller`; m experiments of a
        standard design suffice).  The record must then show it: u − C(r − y) − d must be
        within the noise and transient terms (:func:`controller_residual_ratio`).  A record
        whose experiments separate T does not use it (Park (4.18) alone, the tighter of the
        two).  Default ``None``: the design's own experiments separate T (Park (4.18)).

    Returns
    -------
    MarginEstimate
        The primary bound, the secondary statistical bound, the ETFE, the priors, the κ
        margins, the warnings and the growth ratio.

    Raises
    ------
    EstimationError
        If the record has non-finite samples, the recorded amplitude exceeds the prior u_max,
        there are neither priors nor two periods, the ETFE fails
        (:func:`~ccert.workers.etfe.estimate`), or the record contradicts the controller it
        is estimated through.
    """
    warnings: list[str] = []
    w = np.asarray(injected, dtype=float)
    z = np.asarray(measured, dtype=float)
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(z))):
        raise EstimationError("the record contains non-finite samples")
    growth = check_growth(z, design.periods)
    if growth > GROWTH_RATIO:
        warnings.append(
            f"output growth: RMS of the last period is {growth:.3g}× the first; the loop may be "
            "unstable and the margin bound (which assumes stability) is not valid"
        )
    leak = _leakage(w, design)
    if leak > LEAKAGE_RTOL:
        warnings.append(
            f"leakage: {100 * leak:.3g}% of the injected energy is outside the "
            "excited bins (record not an integer number of periods?)"
        )
    dist = _distortion_ratio(z, design)
    if dist is not None and dist > 10.0:
        warnings.append(
            f"nonlinearity: output power on periodic non-excited bins is {dist:.3g}× "
            "the noise floor (saturation or distortion)"
        )
    if actuator_limit is not None:
        u = z[:, :, n_outputs:]
        frac = float(np.mean(np.abs(u) >= 0.999 * actuator_limit))
        if frac > 0:
            warnings.append(
                f"saturation: the plant input is at its limit ±{actuator_limit:g} in "
                f"{100 * frac:.3g}% of the samples; the loop was not linear"
            )
    if controller_bins is None or design.n_experiments >= design.n_inputs:
        e = estimate(w, z, design)  # the experiments separate T: C is not needed
    else:
        e = estimate_through_controller(w, z, design, controller_bins)
    qs = q_sigma_max(design)
    if priors is not None:
        amp = float(np.max(np.abs(w) / np.maximum(np.abs(design.Q.T[:, None, :]), 1e-300)))
        if amp > priors.u_max * (1 + 1e-9):
            raise EstimationError(
                f"prior u_max = {priors.u_max:g} is below the recorded per-channel amplitude "
                f"{amp:.6g}; the deterministic bound would not hold"
            )
    stat: MarginBound | None = None
    if design.periods >= 2:
        # the secondary statistical bound keeps Park's cones only (speed): the primary
        # bound below is the one decisions use
        stat = statistical_bound(
            e, confidence, priors=priors, q_sigma_max=qs, periodic=priors is None
        )
    if priors is not None:
        if priors.noise_bound is not None:
            bound = deterministic_bound(e, priors, qs, periodic=periodic)
        else:
            try:
                V, src = noise_bound_from_data(
                    z, e, design.null_bins, confidence, design.n_experiments
                )
            except ValueError as exc:  # no noise-only bins: this record cannot tell V̄
                raise EstimationError(f"V̄ from the data: {exc}") from None
            bound = deterministic_bound(
                e,
                priors,
                qs,
                noise_bound=V,
                noise_source=src,
                kind="statistical",
                confidence=confidence,
                periodic=periodic,
            )
        if e.through_controller:
            d = bound.details
            ratio = controller_residual_ratio(e, d["noise_bound"] + d["transient_bound"])
            if ratio > 1.0:
                raise EstimationError(
                    f"the record contradicts its controller: u − C(r − y) − d at the excited "
                    f"bins is {ratio:.3g}× what noise and transient allow; the rig did not run "
                    "the campaign's C (or the priors' noise bound is too small), so T cannot "
                    "be estimated through C"
                )
        if bound.interpolation_vacuous:
            warnings.append(
                "the guaranteed lower bound is limited by the impulse-response "
                "envelope (interpolation term too large): record longer periods "
                "or sharpen M̃, ρ̃"
            )
        if bound.b_upper < bound.b_lower:
            warnings.append(
                "the data contradict the priors (b_upper < b_lower): the lower bound "
                "is withdrawn (set to 0)"
            )
            bound = _withdraw(bound)
    elif stat is not None:
        bound = stat
    else:
        raise EstimationError(
            "no priors and a single period: no bound can be given "
            "(give priors or record at least 2 periods)"
        )
    kpk = int(np.argmax(bound.sigma_hat))
    noise_part = (
        bound.details.get("noise_bound", 0.0) / float(e.s_min_U[kpk])
        if "noise_bound" in bound.details
        else float(bound.eps[kpk])
    )
    if noise_part > LOW_SNR * float(bound.sigma_hat[kpk]):
        warnings.append(
            f"low SNR: the noise term at the peak is {noise_part:.3g}, "
            f"{100 * noise_part / float(bound.sigma_hat[kpk]):.3g}% of σ̄(T̂); "
            "raise the amplitude or record more periods"
        )
    kap: KappaResult | None = None
    if kappa:
        kap = _kappa(e, n_outputs, bound, confidence)
    return MarginEstimate(bound, stat, e, priors, kap, tuple(warnings), growth)


# The residual's allowance beyond noise and transient, relative to σ̄(𝕌): the drift of the
# controller's own state over the record (zero in periodic steady state) and rounding.
CONTROLLER_RESIDUAL_RTOL = 1e-6


def controller_residual_ratio(e: Etfe, error_bound: float) -> float:
    """How far a record is from u = C(r − y) + d: max over the bins of σ̄(residual) over
    what noise and transient allow.

    With the rig running C, the DFT residual 𝕌_u − C(𝕌_r − 𝕐_y) − 𝕌_d is [C, I] times the
    measurement noise, plus the controller state's drift over the record (0 in periodic
    steady state), so σ̄ ≤ σ̄([C, I])·(V̄ + β) + CONTROLLER_RESIDUAL_RTOL·σ̄(𝕌).  A ratio
    over 1 means the rig's controller is not C (a check, not a proof: a controller that
    differs from C by less than the noise passes).

    Parameters
    ----------
    e : Etfe
        An estimate through the controller (``e.through_controller``).
    error_bound : float
        V̄ + β, the bound on σ̄(𝔼) of Park (4.19).

    Returns
    -------
    float
        The largest ratio over the bins (≤ 1: consistent with C).
    """
    assert e.controller_residual is not None and e.controller_gain is not None
    allow = e.controller_gain * error_bound + CONTROLLER_RESIDUAL_RTOL * e.s_max_U
    return float(np.max(e.controller_residual / np.maximum(allow, 1e-300)))


def _withdraw(b: MarginBound) -> MarginBound:
    from dataclasses import replace

    return replace(b, b_lower=0.0, b_lower_bins=np.zeros_like(b.b_lower_bins))


def _kappa(e: Etfe, p: int, bound: MarginBound, confidence: float) -> KappaResult | None:
    """Regan κ margins of the input sensitivity; W from the period scatter if possible."""
    Tm, _ = full_matrices(e)
    S = input_sensitivity(Tm, p)
    if e.periods >= 2 and e.method == "standard":
        W = element_radii(period_scatter(e), confidence)[:, p:, p:]
        return kappa_summary(e.omega, S, W, kind="statistical", confidence=confidence)
    # deterministic element radius: every |E_ij| ≤ σ̄(E) ≤ ε_k
    W = np.broadcast_to(bound.eps[:, None, None], S.shape).astype(float)
    return kappa_summary(e.omega, S, W, kind=bound.kind, confidence=bound.confidence)
