"""A closed-loop test record → the campaign fact it proves (pure; the ``campaign.estimate`` job).

:func:`estimate_record` is what happens after the experiment, whether the record comes from
the simulated rig (:class:`ccert.service.rig_lab.RigLab`) or is uploaded by a test team
(``POST /campaigns/{id}/tests`` with a raw record): the MIMO ETFE (Park (4.18)), Park's
deterministic bound (Park (4.19), Cor. 4.2.1, Thm 4.3.1, in
:func:`ccert.workers.margin_from_data.estimate_margin`), and the frequency-wise numbers the
engine uses.  The job (:func:`ccert.workers.runtime.estimate_job.run_estimate_job`) is a
pure function of its self-contained payload (record, priors, the campaign's scaling, band
edges, probe points); the coordinator is not needed to compute it.

What each number is, and why it holds whenever the priors hold (M̃, ρ̃: σ̄(H(n)) ≤ M̃ρ̃ⁿ
for the tested discrete loop; u_max, ū; V̄ ≥ σ̄(𝕍^l)):

* ``b_lower``/``b_upper``: the estimate's guaranteed bounds (Park Thm 4.3.1).
* ``band_lower[k]`` ≤ inf over band k of b(ω).  At each excited bin θ_l = ω_l·dt,
  σ̄(T(θ_l)) ≤ σ̂_l + ε_l (Park (4.19)); σ̄(T(e^{jθ})) is Λ-Lipschitz in θ with
  Λ = M̃ρ̃/(1 − ρ̃)² (Park (4.20)), even in θ and 2π-periodic, and ≤ M̃/(1 − ρ̃).
  Hence on the band's θ-set Θ_k (folded into [0, π])
  sup_{θ∈Θ_k} σ̄(T) ≤ min(M̃/(1−ρ̃), sup_{θ∈Θ_k} min_l (σ̂_l + ε_l + Λ|θ − φ_l|)),
  φ_l ranging over θ_l, −θ_l and 2π − θ_l.  The inner sup is computed exactly
  (min of a rising and a falling line on each gap between centres), and
  band_lower[k] = min(1, 1/that) (b(ω) ≤ 1 always), never below ``b_lower``.
  For a standard design the periodic-interpolation envelope
  (:mod:`ccert.workers.periodic_interpolation`) bounds the same sup too; the band takes
  the smaller of the two and ``band_interpolation[k]`` records which ("periodic",
  "lipschitz" or "cap").
* ``point_upper[k]`` ≥ b(points[k]): by the same Lipschitz bound from below,
  σ̄(T(θ)) ≥ max_l (σ̂_l − ε_l − Λ|θ − φ_l|), or the periodic envelope's
  σ̄(P̂(θ)) − L(θ) − 2M̃ρ̃ᴺ/(1 − ρ̃) evaluated exactly at the point (the larger of the two),
  and σ̄(T) ≥ 1 always, so b(θ) ≤ 1/max(1, ·).  If that leaves nothing, the value is the
  trivial 1.0.
* ``stable``: data cannot prove stability (docs/design.md §2.5).  Convention: a growth warning ⇒
  ``stable=False``, b_lower = 0, band_lower = 0; b_upper and point_upper stay (valid when
  the loop is stable, trivially so when it is not, b = 0).

Only trivial bounds (b ∈ [0, 1], not known stable) are returned, with the reason, when the
estimate cannot be formed, when the data contradict the priors (the estimate withdraws its
lower bound: some prior is false, so no number of the test can be trusted), when the
recorded plant input sat at the actuator limit (the loop was not linear), or when the
injected signal is not periodic on the design's bins (leakage: Park Thm 4.2.2 assumes the
standard test signal).

Every bound is on the sampled loop T_d(e^{jω·dt}) the record measures.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .error_bounds import MarginBound, Priors, look_level
from .etfe import ComplexArray, EstimationError, FloatArray
from .excitation import ExcitationDesign
from .margin_from_data import MarginEstimate, estimate_margin

# relative allowance on the cone sums (a few roundings; the bin radii already
# carry the ETFE's own rounding allowance)
CONE_RTOL = 1e-10
THETA_ATOL = 1e-14  # |θ_l − 2πl/N| from rounding ω_l·dt, times Λ
TWO_PI = 2 * math.pi

Kind = Literal["deterministic", "statistical"]
Status = Literal["ok", "estimation_failed", "withdrawn", "saturated", "leakage", "no_priors"]


# --------------------------------------------------------------------------- frequency geometry


def fold_interval(ta: float, tb: float) -> list[tuple[float, float]]:
    """The θ-intervals in [0, π] that [ta, tb] (θ ≥ 0, tb may be inf) covers modulo 2π and ±.

    Parameters
    ----------
    ta, tb : float
        The interval [ta, tb] of θ = ω·dt in rad/sample, 0 ≤ ta ≤ tb (tb may be ``inf``).

    Returns
    -------
    list of tuple of float
        Up to four intervals (a, b) within [0, π] whose union is the folded [ta, tb]; the
        whole [0, π] when tb − ta ≥ 2π or tb is infinite.

    Raises
    ------
    ValueError
        If tb < ta.
    """
    if tb < ta:
        raise ValueError(f"empty interval [{ta}, {tb}]")
    if not math.isfinite(tb) or tb - ta >= TWO_PI:
        return [(0.0, math.pi)]
    k = math.floor(ta / TWO_PI)
    x, y = ta - TWO_PI * k, tb - TWO_PI * k  # 0 ≤ x < 2π, y < x + 2π < 4π
    out: list[tuple[float, float]] = []
    for j in range(4):
        lo, hi = max(x, j * math.pi), min(y, (j + 1) * math.pi)
        if lo > hi:
            continue
        if j % 2 == 0:
            a, b = lo - j * math.pi, hi - j * math.pi
        else:
            a, b = (j + 1) * math.pi - hi, (j + 1) * math.pi - lo
        out.append((max(0.0, a), min(math.pi, b)))
    return out


def fold_point(theta: float) -> float:
    """θ folded into [0, π] (σ̄(T(e^{jθ})) is even and 2π-periodic).

    Parameters
    ----------
    theta : float
        θ in rad/sample.

    Returns
    -------
    float
        The point of [0, π] with the same σ̄(T(e^{jθ})).
    """
    t = math.fmod(abs(theta), TWO_PI)
    return TWO_PI - t if t > math.pi else t


def _mirrored(theta: FloatArray, val: FloatArray) -> tuple[FloatArray, FloatArray]:
    phi = np.concatenate([theta, -theta, TWO_PI - theta])
    v = np.concatenate([val, val, val])
    order = np.argsort(phi, kind="stable")
    return phi[order], v[order]


def sup_upper_cones(
    theta: FloatArray, top: FloatArray, lam: float, intervals: list[tuple[float, float]]
) -> float:
    """sup over the intervals of g(θ) = min_l (top_l + Λ|θ − φ_l|), centres mirrored.

    Between two consecutive centres, the cones centred left of θ are rising
    lines and those right of it falling lines, so g = min(Λθ + A, −Λθ + B)
    with A, B prefix/suffix minima; its max on a sub-interval is at the
    clipped crossing (B − A)/(2Λ).  Exact up to rounding.

    Parameters
    ----------
    theta : FloatArray
        (n_bins,) float, the bin centres θ_l in rad/sample; φ_l ranges over θ_l, −θ_l and
        2π − θ_l.
    top : FloatArray
        (n_bins,) float, σ̂_l + ε_l at each bin.
    lam : float
        Λ, the Lipschitz constant in θ.
    intervals : list of tuple of float
        The θ-intervals, within [0, π] (:func:`fold_interval`).

    Returns
    -------
    float
        The sup of g over the union of the intervals (``inf`` when there is no bin or no
        interval meets a segment).
    """
    phi, v = _mirrored(np.asarray(theta, dtype=float), np.asarray(top, dtype=float))
    n = phi.size
    A = np.minimum.accumulate(v - lam * phi)  # A[i] = min_{c ≤ i} (v_c − Λφ_c)
    B = np.minimum.accumulate((v + lam * phi)[::-1])[::-1]  # B[i] = min_{c ≥ i}
    # segment s (s = 0 … n) is [φ_{s−1}, φ_s] with φ_{−1} = −∞, φ_n = +∞
    seg_lo = np.concatenate([[-np.inf], phi])
    seg_hi = np.concatenate([phi, [np.inf]])
    seg_A = np.concatenate([[np.inf], A])
    seg_B = np.concatenate([B, [np.inf]])
    best = -np.inf
    for a, b in intervals:
        lo = np.maximum(seg_lo, a)
        hi = np.minimum(seg_hi, b)
        ok = lo <= hi
        if not np.any(ok):
            continue
        sA, sB, lo, hi = seg_A[ok], seg_B[ok], lo[ok], hi[ok]
        with np.errstate(invalid="ignore"):
            star = (sB - sA) / (2 * lam)
        star = np.where(np.isnan(star), lo, star)
        t = np.clip(star, lo, hi)
        g = np.minimum(lam * t + sA, -lam * t + sB)
        best = max(best, float(np.max(g)))
    if n == 0 or not math.isfinite(best):
        return math.inf
    return float(best)


def lower_cone_at(theta: FloatArray, low: FloatArray, lam: float, point: float) -> float:
    """max_l (low_l − Λ|θ − φ_l|) at one folded point, centres mirrored (σ̄ from below).

    Parameters
    ----------
    theta : FloatArray
        (n_bins,) float, the bin centres θ_l in rad/sample.
    low : FloatArray
        (n_bins,) float, σ̂_l − ε_l at each bin.
    lam : float
        Λ, the Lipschitz constant in θ.
    point : float
        The point θ, folded into [0, π] (:func:`fold_point`).

    Returns
    -------
    float
        A lower bound of σ̄(T(e^{jθ})) at the point.
    """
    phi, v = _mirrored(np.asarray(theta, dtype=float), np.asarray(low, dtype=float))
    return float(np.max(v - lam * np.abs(point - phi)))


# --------------------------------------------------------------------------- fact numbers


@dataclass(frozen=True)
class FactNumbers:
    """The numbers of one test fact (the engine's ``TestFact`` without its ids)."""

    b_lower: float
    b_upper: float
    kind: Kind
    stable: bool
    confidence: float | None
    band_lower: FloatArray
    points: FloatArray
    point_upper: FloatArray
    # which between-bin bound gave each band_lower: "periodic", "lipschitz" or "cap"
    # (empty when no bound was used: trivial numbers, or an unstable record)
    band_interpolation: tuple[str, ...] = ()


def trivial_numbers(
    band_edges: FloatArray,
    points: FloatArray,
    kind: Kind = "deterministic",
    confidence: float | None = None,
) -> FactNumbers:
    """Bounds that hold whatever the truth: b ∈ [0, 1], not known stable.

    Parameters
    ----------
    band_edges : FloatArray
        (B+1,) float, the campaign's band edges in rad/s.
    points : FloatArray
        (P,) float, the probe points in rad/s.
    kind : {"deterministic", "statistical"}, optional
        The label of the fact (default "deterministic").
    confidence : float or None, optional
        Its confidence, for a statistical fact (default ``None``).

    Returns
    -------
    FactNumbers
        b_lower = 0, b_upper = 1, band_lower = 0 on the B bands, point_upper = 1 at the
        points, ``stable=False``.
    """
    return FactNumbers(
        0.0,
        1.0,
        kind,
        False,
        confidence,
        np.zeros(len(band_edges) - 1),
        np.asarray(points, dtype=float),
        np.ones(len(points)),
    )


def numbers_from_bound(
    b: MarginBound,
    pr: Priors,
    growth: bool,
    band_edges: FloatArray,
    points: FloatArray,
    kind: Kind = "deterministic",
) -> FactNumbers:
    """b bounds, band-wise lower and pointwise upper bounds of a bound (module docstring).

    Each band takes the tighter of Park's Lipschitz cones and the periodic-interpolation
    envelope (:mod:`ccert.workers.periodic_interpolation`, standard designs), and records
    which; each point takes the larger of the two lower bounds on σ̄(T).

    Parameters
    ----------
    b : MarginBound
        The estimate's bound (``details["dt"]`` gives the sample time).
    pr : Priors
        The priors M̃, ρ̃ the bound rests on (Λ and the cap M̃/(1 − ρ̃)).
    growth : bool
        Whether the record showed output growth (then ``stable=False``, b_lower = 0 and
        band_lower = 0).
    band_edges : FloatArray
        (B+1,) float, the campaign's band edges in rad/s.
    points : FloatArray
        (P,) float, the probe points in rad/s.
    kind : {"deterministic", "statistical"}, optional
        The label of the fact (default "deterministic").

    Returns
    -------
    FactNumbers
        b_lower, b_upper, the (B,) band lower bounds with their interpolation methods and
        the (P,) point upper bounds.
    """
    dt = float(b.details["dt"])
    lam = pr.lipschitz
    cap = pr.hinf_cap
    env = b.periodic
    theta = np.asarray(b.omega, dtype=float) * dt
    top = np.asarray(b.sigma_hat + b.eps, dtype=float)
    low = np.asarray(b.sigma_hat - b.eps, dtype=float)
    stable = not growth
    b_lower = 0.0 if growth else float(b.b_lower)
    bands = np.zeros(len(band_edges) - 1)
    methods: list[str] = []
    if stable:
        for k, (lo, hi) in enumerate(itertools.pairwise(band_edges)):
            intervals = fold_interval(lo * dt, hi * dt)
            sup = sup_upper_cones(theta, top, lam, intervals)
            s = sup * (1 + CONE_RTOL) + lam * THETA_ATOL
            method = "lipschitz" if s < cap else "cap"
            s = min(s, cap)
            if env is not None:
                s_per = env.sup_over(intervals)
                if s_per < s:
                    s, method = s_per, "periodic"
            bands[k] = max(b_lower, min(1.0, 1.0 / s))
            methods.append(method)
    pu = np.ones(len(points))
    for k, w in enumerate(points):
        th = fold_point(float(w) * dt)
        L = lower_cone_at(theta, low, lam, th) * (1 - CONE_RTOL) - lam * THETA_ATOL
        if env is not None:
            L = max(L, env.lower_at(th))
        pu[k] = 1.0 if L <= 1.0 else 1.0 / L
    return FactNumbers(
        b_lower,
        float(b.b_upper),
        kind,
        stable,
        b.confidence if kind == "statistical" else None,
        bands,
        np.asarray(points, dtype=float),
        pu,
        tuple(methods),
    )


def plant_frf(
    T: ComplexArray, omega: FloatArray, dt: float, points: FloatArray, p: int
) -> ComplexArray | None:
    """P̃ = T₁₂ T₂₂⁻¹ (T₁₂ = P S_i, T₂₂ = S_i) at the bin nearest each probe point; ranking only.

    Parameters
    ----------
    T : ComplexArray
        (n_bins, p+m, p+m) complex, T̂ at the excited bins.
    omega : FloatArray
        (n_bins,) float, the bin frequencies in rad/s.
    dt : float
        The sample time.
    points : FloatArray
        (P,) float, the probe points in rad/s.
    p : int
        The number of plant outputs.

    Returns
    -------
    ComplexArray or None
        (P, p, m) complex, P̃ at each point, or ``None`` if a T₂₂ is singular.
    """
    th = np.asarray(omega, dtype=float) * dt
    out = []
    for w in points:
        k = int(np.argmin(np.abs(th - fold_point(float(w) * dt))))
        T12, T22 = T[k, :p, p:], T[k, p:, p:]
        try:
            out.append(T12 @ np.linalg.inv(T22))
        except np.linalg.LinAlgError:
            return None
    return np.asarray(out, dtype=np.complex128)


def recorded_amplitude(injected: FloatArray, design: ExcitationDesign) -> float:
    """max_j,t |s_j(t)| of the record, injected_e,j(t) = Q[j, e]·s_j(t) (Park Thm 4.2.2).

    The deterministic bound needs u_max at least this (``estimate_margin`` refuses less).

    Parameters
    ----------
    injected : FloatArray
        (n_experiments, K·N, n_inputs) float, the injected signals.
    design : ExcitationDesign
        The design (its Q).

    Returns
    -------
    float
        The largest per-channel amplitude |s_j(t)| in the record.
    """
    w = np.asarray(injected, dtype=float)
    return float(np.max(np.abs(w) / np.maximum(np.abs(design.Q.T[:, None, :]), 1e-300)))


# --------------------------------------------------------------------------- the estimate


@dataclass(frozen=True)
class RecordEstimate:
    """A record's fact and how it was derived.

    ``status`` "ok": the numbers come from the bound; otherwise they are trivial and
    ``reason`` says why.  ``warnings`` are the estimate's own (``estimate_margin``).
    """

    numbers: FactNumbers
    status: Status
    reason: str | None
    warnings: tuple[str, ...]
    growth: bool
    growth_ratio: float | None
    frf: ComplexArray | None
    estimate: MarginEstimate | None


def estimate_record(
    injected: FloatArray,
    measured: FloatArray,
    design: ExcitationDesign,
    *,
    n_outputs: int,
    priors: Priors,
    band_edges: FloatArray,
    points: FloatArray,
    statistical: bool = False,
    confidence: float = 0.95,
    looks: int = 1,
    actuator_limit: float | None = None,
    controller_bins: ComplexArray | None = None,
) -> RecordEstimate:
    """ETFE, Park's bound and the fact numbers of one record (module docstring).

    ``statistical``: label the fact "statistical" at ``confidence`` (V̄ estimated from the
    data: ``priors.noise_bound`` is None).  A record a sequential stop chose among
    ``looks`` looks is estimated at :func:`~ccert.workers.error_bounds.look_level` and its
    fact still labelled ``confidence`` (Bonferroni over the looks).

    Parameters
    ----------
    injected : FloatArray
        (n_experiments, K·N, p + m) float, the injected signals w = [r; d].
    measured : FloatArray
        (n_experiments, K·N, p + m) float, the measured signals z = [y; u].
    design : ExcitationDesign
        The design the record was taken with.
    n_outputs : int
        p, the number of plant outputs.
    priors : Priors
        M̃, ρ̃, ū, u_max and V̄ (or ``noise_bound=None`` for a statistical fact).
    band_edges : FloatArray
        (B+1,) float, the campaign's band edges in rad/s.
    points : FloatArray
        (P,) float, the probe points in rad/s.
    statistical : bool, optional
        Label the fact "statistical" (default ``False``).
    confidence : float, optional
        The confidence level of statistical parts (default 0.95).
    looks : int, optional
        The looks at the data a sequential stop chose this record from (default 1).
    actuator_limit : float or None, optional
        The actuator limit, to detect saturation (default ``None``).
    controller_bins : ComplexArray or None, optional
        (n_bins, m, p) complex, the tested C(e^{jθ_l}) at the design's bins, for a record of
        fewer experiments than inputs estimated through the controller (default ``None``;
        :func:`~ccert.workers.margin_from_data.estimate_margin`).

    Returns
    -------
    RecordEstimate
        The fact numbers (trivial unless ``status`` is "ok"), the status and reason, the
        estimate's warnings, the growth flag and ratio, the plant FRF at the points and the
        estimate itself.
    """
    kind: Kind = "statistical" if statistical else "deterministic"
    conf = confidence if statistical else None
    trivial = trivial_numbers(band_edges, points, kind, conf)
    try:
        est = estimate_margin(
            injected,
            measured,
            design,
            n_outputs=n_outputs,
            priors=priors,
            confidence=look_level(confidence, looks) if statistical else confidence,
            actuator_limit=actuator_limit,
            kappa=False,
            controller_bins=controller_bins,
        )
    except EstimationError as exc:
        return RecordEstimate(trivial, "estimation_failed", str(exc), (), False, None, None, None)
    warnings = tuple(est.warnings)
    growth = any("output growth" in w for w in warnings)
    ratio = est.growth_ratio if math.isfinite(est.growth_ratio) else None
    b = est.bound
    status: Status = "ok"
    reason = None
    if b.b_lower == 0.0:
        status, reason = (
            "withdrawn",
            "the data contradict the priors (b_upper < b_lower): "
            "some prior is false, so no number of this test can be trusted",
        )
    elif any(w.startswith("saturation") for w in warnings):
        status, reason = (
            "saturated",
            "the plant input sat at the actuator limit: the loop "
            "was not linear, Park's bound does not apply",
        )
    elif any(w.startswith("leakage") for w in warnings):
        status, reason = (
            "leakage",
            "the injected signal is not periodic on the design's "
            "bins: Park Thm 4.2.2 needs the standard test signal",
        )
    if status != "ok":
        return RecordEstimate(trivial, status, reason, warnings, growth, ratio, None, est)
    numbers = numbers_from_bound(b, priors, growth, band_edges, points, kind)
    if statistical:  # computed at the looks' level, claimed at the overall confidence
        numbers = replace(numbers, confidence=confidence)
    frf = plant_frf(est.etfe.T, b.omega, design.dt, points, n_outputs)
    return RecordEstimate(numbers, "ok", None, warnings, growth, ratio, frf, est)
