"""The ``campaign.estimate`` job: a test record's payload → its fact (:class:`EstimateOutcome`).

:func:`run_estimate_job` decodes the self-contained payload (record, priors, the campaign's
scaling, band edges, probe points), resolves the priors and calls the numerics of
:func:`ccert.workers.record_facts.estimate_record`; the coordinator is not needed to
compute it.  :func:`verify_record_fact` re-runs a job against a stored fact (``ccert verify``).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from ccert.schemas.documents import parse_system
from ccert.schemas.messages import EstimateJob, EstimateOutcome, SystemDoc
from ccert.schemas.record_upload import EstimatePriors, decode_record, record_bytes

from ..error_bounds import Priors, priors_from_model
from ..etfe import ComplexArray
from ..excitation import ExcitationDesign
from ..lti import freqresp
from ..margin import diag_scaling, scale_controller, scale_plant
from ..margin_from_data import MarginEstimate
from ..record_facts import FactNumbers, Status, estimate_record, trivial_numbers
from ..rig import true_loop


def job_priors(job: EstimateJob) -> tuple[Priors | None, str | None]:
    """The priors of an estimate job (derived from the scaled model loop when asked), or
    (None, why not)."""
    return loop_priors(job.priors, job.model, job.controller, job.W_i, job.W_o, job.dt)


def loop_priors(
    pr: EstimatePriors,
    model: SystemDoc | None,
    controller: SystemDoc,
    W_i: list[float] | None,
    W_o: list[float] | None,
    dt: float,
) -> tuple[Priors | None, str | None]:
    """The deterministic bound's priors for one tested loop: explicit M̃, ρ̃, or derived
    from the scaled model loop T(P̂, C) with the safety factor; or (None, why not).

    Parameters
    ----------
    pr : EstimatePriors
        The resolved priors (ccert.service.record_priors.resolve_priors).
    model, controller : SystemDoc
        The campaign's P̂ (needed for an envelope from the model) and the tested C, unscaled.
    W_i, W_o : list of float or None
        The campaign's diagonal scalings.
    dt : float
        The sample time.

    Returns
    -------
    tuple
        (Priors, None), or (None, the reason there are none).
    """
    if pr.envelope == "explicit":
        assert pr.M is not None and pr.rho is not None
        return Priors(
            M=pr.M,
            rho=pr.rho,
            u_bar=pr.u_bar,
            u_max=pr.u_max,
            noise_bound=pr.noise_bound,
            source="request",
            noise_amplitude=pr.noise_amplitude,
        ), None
    if model is None or pr.safety is None:
        return None, "priors from the model: the job carries no model or safety factor"
    Wi, Wo = diag_scaling(W_i), diag_scaling(W_o)
    P = scale_plant(parse_system(model, "model"), Wi, Wo)
    ctrl = scale_controller(parse_system(controller, "controller"), Wi, Wo)
    try:
        return priors_from_model(
            true_loop(P, ctrl, dt),
            safety=pr.safety,
            u_max=pr.u_max,
            u_bar=pr.u_bar,
            noise_bound=pr.noise_bound,
            noise_amplitude=pr.noise_amplitude,
        ), None
    except ValueError as exc:
        return None, f"no priors for this loop: {exc}"


def run_estimate_job(job: EstimateJob) -> EstimateOutcome:
    """The ``campaign.estimate`` job: the record's fact, a pure function of the payload."""
    rec = decode_record(job.record)
    design = rec.meta.design.to_design()
    if abs(design.dt - job.dt) > 1e-12 * job.dt:
        raise ValueError(f"record dt {design.dt:g} differs from the campaign's {job.dt:g}")
    edges = np.array([float(x) for x in job.band_edges], dtype=float)
    points = np.asarray(job.points, dtype=float)
    p = len(rec.meta.output_names)
    priors, why = job_priors(job)
    if priors is None:
        t = trivial_numbers(edges, points)
        return _outcome(t, "no_priors", why, (), None, None, None, None)
    r = estimate_record(
        rec.injected,
        rec.measured,
        design,
        n_outputs=p,
        priors=priors,
        band_edges=edges,
        points=points,
        statistical=job.priors.confidence is not None,
        confidence=job.priors.confidence or 0.95,
        looks=job.priors.looks,
        actuator_limit=rec.meta.actuator_limit,
        controller_bins=controller_at_bins(job.controller, design)
        if job.through_controller
        else None,
    )
    return _outcome(
        r.numbers, r.status, r.reason, r.warnings, r.growth_ratio, r.frf, r.estimate, priors
    )


def controller_at_bins(controller: SystemDoc, design: ExcitationDesign) -> ComplexArray:
    """C(e^{jθ_l}) at a standard design's bins, (n_bins, m, p): what a record is estimated
    through (:func:`~ccert.workers.etfe.estimate_through_controller`), unscaled like the
    record.

    Parameters
    ----------
    controller : SystemDoc
        The tested controller, discrete on the design's sample time.
    design : ExcitationDesign
        The record's design.

    Returns
    -------
    ComplexArray
        The controller's frequency response at ω_l = 2πl/(N·dt).

    Raises
    ------
    ValueError
        If the controller is not discrete on the design's sample time.
    """
    C = parse_system(controller, "controller")
    if C.dt is None or abs(C.dt - design.dt) > 1e-12 * design.dt:
        raise ValueError(
            f"an estimate through the controller needs C discrete at the record's dt = "
            f"{design.dt:g} s, C has dt = {C.dt}"
        )
    return freqresp(C, design.omega(np.asarray(design.bins[0])))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _outcome(
    n: FactNumbers,
    status: Status,
    reason: str | None,
    warnings: tuple[str, ...],
    growth_ratio: float | None,
    frf: ComplexArray | None,
    est: MarginEstimate | None,
    priors: Priors | None,
) -> EstimateOutcome:
    b = None if est is None else est.bound
    if frf is not None and not np.all(np.isfinite(frf)):
        frf = None  # a near-singular T₂₂: no plant response to rank with
    return EstimateOutcome(
        b_lower=n.b_lower,
        b_upper=n.b_upper,
        bound_kind=n.kind,
        confidence=n.confidence,
        stable=n.stable,
        band_lower=[float(x) for x in n.band_lower],
        points=[float(x) for x in n.points],
        point_upper=[float(x) for x in n.point_upper],
        plant_frf_re=None if frf is None else frf.real.tolist(),
        plant_frf_im=None if frf is None else frf.imag.tolist(),
        status=status,
        reason=reason,
        warnings=list(warnings),
        growth_ratio=growth_ratio,
        b_nominal=None if b is None else _finite(b.b_nominal),
        omega_peak=None if b is None else _finite(b.omega_peak),
        estimate_b_lower=None if b is None else _finite(b.b_lower),
        estimate_b_upper=None if b is None else _finite(b.b_upper),
        n_bins=None if b is None else int(b.omega.size),
        interpolation=None if b is None or status != "ok" else b.interpolation,
        band_interpolation=list(n.band_interpolation),
        priors_used=None
        if priors is None
        else {
            "M": priors.M,
            "rho": priors.rho,
            "u_bar": priors.u_bar,
            "u_max": priors.u_max,
            "noise_bound": priors.noise_bound,
            "noise_amplitude": priors.noise_amplitude,
            "source": priors.source,
            "safety": priors.safety,
            "rho_model": priors.rho_model,
            "lipschitz": priors.lipschitz,
            "hinf_cap": priors.hinf_cap,
        },
    )


# --------------------------------------------------------------------------- verification


def verify_record_fact(
    stored: dict[str, object], job: EstimateJob, rtol: float = 1e-6, atol: float = 1e-12
) -> list[str]:
    """Re-run an estimate job and compare with a stored fact; the mismatches (empty: OK).

    ``stored`` has the fact's ``stable``, ``kind``, ``b_lower``, ``b_upper``, ``band_lower``,
    ``point_upper`` (as a certificate lists them).  The record's sha256 is checked against
    its canonical bytes.  The priors themselves are assumptions of the bound (data cannot
    prove them); what is checked is that the stored numbers follow from record and priors.
    """
    tid = str(stored.get("test_id", job.test_id))
    msgs: list[str] = []
    sha = hashlib.sha256(record_bytes(job.record)).hexdigest()
    if sha != job.sha256:
        msgs.append(f"{tid}: the record's sha256 is {sha}, not the stated {job.sha256}")
    try:
        again = run_estimate_job(job)
    except (ValueError, TypeError, KeyError) as exc:
        return [*msgs, f"{tid}: cannot re-run the estimate: {type(exc).__name__}: {exc}"]

    def close(a: float, b: float) -> bool:
        return abs(a - b) <= atol + rtol * max(abs(a), abs(b))

    if "stable" in stored and bool(stored["stable"]) != again.stable:
        msgs.append(f"{tid}: stable {stored['stable']} vs {again.stable} re-run")
    if "kind" in stored and stored["kind"] != again.bound_kind:
        msgs.append(f"{tid}: kind {stored['kind']!r} vs {again.bound_kind!r} re-run")
    if "confidence" in stored and stored["confidence"] != again.confidence:
        msgs.append(f"{tid}: confidence {stored['confidence']!r} vs {again.confidence!r} re-run")
    for name in ("b_lower", "b_upper"):
        x = stored.get(name)
        y = float(getattr(again, name))
        if isinstance(x, int | float) and not close(float(x), y):
            msgs.append(f"{tid}: {name} {x!r} vs {y!r} re-run")
    src = stored.get("derived_from")
    used = src.get("priors_used") if isinstance(src, dict) else None
    if isinstance(used, dict) and again.priors_used is not None:
        # the resolved M̃, ρ̃ (from the model with the stated safety, or explicit) must be
        # the ones the certificate states: the numbers alone may not show a changed prior
        for key in ("M", "rho", "u_max", "u_bar", "noise_bound"):
            px, py = used.get(key), again.priors_used.get(key)
            if isinstance(px, int | float) and isinstance(py, int | float):
                if not close(float(px), float(py)):
                    msgs.append(f"{tid}: prior {key} {px!r} vs {py!r} re-derived")
            elif (px is None) != (py is None):
                msgs.append(f"{tid}: prior {key} {px!r} vs {py!r} re-derived")
    if (
        isinstance(src, dict)
        and "band_interpolation" in src
        and list(src["band_interpolation"]) != list(again.band_interpolation)
    ):
        msgs.append(f"{tid}: band_interpolation differs from the re-run's")
    for name in ("band_lower", "point_upper"):
        xs = stored.get(name)
        ys = [float(v) for v in getattr(again, name)]
        if xs is None:
            continue
        if not isinstance(xs, list) or len(xs) != len(ys):
            msgs.append(f"{tid}: {name} does not have the re-run's {len(ys)} entries")
            continue
        for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
            if not close(float(x), y):
                msgs.append(f"{tid}: {name}[{k}] {x!r} vs {y!r} re-run")
    return msgs
