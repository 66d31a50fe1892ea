"""A closed-loop test while it runs: the statistical frequency response per sample, the
deterministic bound at every completed period, and the stop rules.

:class:`LiveTest` takes a running single-experiment test's recorded samples (injected w and
measured z, in time order, without the pre-roll) as they arrive:

* every sample updates Holzel & Morelli's recursive estimate of the measured channels'
  phasors at the design's bins (:class:`~ccert.workers.rls_frf.RecursiveFRF`), hence each
  T̂(P, C)(ω_l) column the bin's injecting channel excites, with statistical 1σ;
* every completed period k recomputes the batch path's bound on the first k periods
  (:func:`~ccert.workers.margin_from_data.estimate_margin`, Park Thm 4.3.1 with the periodic
  interpolation); the output growth is watched phase-aligned (:func:`periodic_growth`).

:func:`stop_rule` turns that state into a decision for the lab: ``unsafe`` (output growth,
or a margin certainly or very probably under a floor), ``decided`` (the deterministic bound
already settles what the test was run to settle), or ``continue``.  :func:`useless_rule`
says when the planned length cannot reach a bound that settles anything
(:func:`predict_full_length`), and what test would.

Single-experiment designs whose bins are each injected on one channel (a zippered design,
or one injected channel) get the statistical estimate, a column of T̂ per bin, and a bound
at every period.  Multi-experiment designs (Park's standard design) are streamed one
experiment after the other; their bound comes at every period of the last experiment, or,
estimated through the known controller (T = X·[C, I], Park (2.4)), at every period from
experiment m on (m plant inputs): a record of the first e ≥ m experiments cut at k periods.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .error_bounds import Priors, deterministic_bound, look_level, noise_bound_from_amplitude
from .etfe import ComplexArray, EstimationError, Etfe
from .excitation import ExcitationDesign
from .lti import FloatArray
from .margin_from_data import (
    GROWTH_RATIO,
    MarginEstimate,
    check_growth,
    estimate_margin,
    q_sigma_max,
)
from .rls_frf import FrequencyResponseEstimate, RecursiveFRF

DEFAULT_LAGS = 10  # Holzel–Morelli's s in their flight-test example


@dataclass(frozen=True)
class PeriodBound:
    """The batch bound on the record of the first ``experiments`` experiments cut at
    ``periods`` periods (``end``: the stream's samples at that point), or why there is none."""

    periods: int
    estimate: MarginEstimate | None
    error: str | None
    growth_ratio: float
    experiments: int = 1
    end: int = 0

    def where(self) -> str:
        """ "k periods", or "k periods of e experiments" when it is not every experiment."""
        return f"{self.periods} periods" + (
            f" of {self.experiments} experiments" if self.through() else ""
        )

    def through(self) -> bool:
        """Whether the bound was estimated through the controller."""
        return self.estimate is not None and self.estimate.etfe.through_controller


def record_cut(design: ExcitationDesign, needed: int, samples: int) -> tuple[int, int]:
    """(experiments e, periods k) of the record a stream of ``samples`` samples keeps.

    Experiments are streamed one after the other, K·N samples each.  The record is the
    first e experiments cut at k whole periods, for the latest such cut with e ≥ ``needed``
    (every experiment, or m when estimated through the controller): the running
    experiment's whole periods, else the previous experiments whole; (0, 0) if there is
    none yet.

    Parameters
    ----------
    design : ExcitationDesign
        The streamed design (E experiments of K periods of N samples).
    needed : int
        The experiments a record needs, 1 ≤ needed ≤ E.
    samples : int
        The stream's samples so far (or at the cut).

    Returns
    -------
    tuple of int
        (e, k), or (0, 0).
    """
    N, K, E = design.n_period, design.periods, design.n_experiments
    whole = samples // (K * N)
    if whole >= E:
        return E, K
    k = (samples - whole * K * N) // N
    if k >= 1 and whole + 1 >= needed:
        return whole + 1, k
    if whole >= needed:
        return whole, K
    return 0, 0


def experiments_needed(design: ExcitationDesign, n_outputs: int, through_controller: bool) -> int:
    """The experiments a record of the design needs: all E, or m (the plant inputs) of a
    standard design when it is estimated through the controller (T = X·[C, I]).

    Parameters
    ----------
    design : ExcitationDesign
        The streamed design.
    n_outputs : int
        p, the plant outputs (the design injects p + m channels).
    through_controller : bool
        Whether records are estimated through the known controller.

    Returns
    -------
    int
        min(E, m) through the controller on a standard design of E > 1 experiments, else E.
    """
    E = design.n_experiments
    if not through_controller or E == 1 or design.method != "standard":
        return E
    return min(E, design.n_inputs - n_outputs)


def look_count(design: ExcitationDesign, n_outputs: int, through_controller: bool) -> int:
    """L, the cuts of a live test at which a bound is computed (and a stop rule looks):
    every period of every experiment from the first one the bound needs on.

    Parameters
    ----------
    design : ExcitationDesign
        The streamed design.
    n_outputs : int
        p, the plant outputs.
    through_controller : bool
        Whether records are estimated through the known controller.

    Returns
    -------
    int
        (E − e₀ + 1)·K with e₀ = :func:`experiments_needed`.
    """
    needed = experiments_needed(design, n_outputs, through_controller)
    return (design.n_experiments - needed + 1) * design.periods


def cut_end(design: ExcitationDesign, experiments: int, periods: int) -> int:
    """The stream's samples at the end of period ``periods`` of experiment ``experiments``.

    Parameters
    ----------
    design : ExcitationDesign
        The streamed design (experiments of K·N samples, one after the other).
    experiments, periods : int
        The cut (e, k), experiments counted from 1.

    Returns
    -------
    int
        (e − 1)·K·N + k·N.
    """
    return (experiments - 1) * design.n_record + periods * design.n_period


@dataclass(frozen=True)
class LiveStatus:
    """What is known after ``samples`` recorded samples (``periods`` complete)."""

    samples: int
    periods: int
    statistical: FrequencyResponseEstimate | None  # None until the sines are separable
    bound: PeriodBound | None  # the latest completed period's
    growth_ratio: float  # phase-aligned (periodic_growth; 1 before N + N/8 samples)
    early_growth: float = 1.0  # within the first period: latest N/8 over the first N/8


class LiveTest:
    """A running test (module docstring).

    Single-experiment designs whose bins are each injected on one channel (zippered) get
    the recursive statistical estimate and a bound at every period.  Designs of E > 1
    experiments (Park's standard design: Q mixes the channels) are streamed experiment
    after experiment, K·N samples each; their bound needs every experiment, so it comes
    at each completed period k of the last one, on the first k periods of all of them
    (a record cut at k periods), and they have no statistical estimate.

    Parameters
    ----------
    design : ExcitationDesign
        The test's design.
    n_outputs : int
        p, the plant outputs (z = [y (p); u (m)]).
    priors : Priors or None
        The priors of the deterministic bound (None: statistical only, from 2 periods).
        With ``noise_bound=None`` and ``noise_amplitude=None`` (V̄ estimated from the data)
        ``confidence`` is needed.
    confidence : float or None
        Priors with V̄ from the data: the confidence c the stream's bounds are claimed at
        over all its looks; each cut's bound is computed at :meth:`look_confidence` (c).
    lags : int
        Noise autocorrelation lags of the recursive covariance (Holzel–Morelli's s).
    controller_bins : ComplexArray or None
        (n_bins, m, p) complex, the tested C(e^{jθ_l}) at a standard design's bins: records
        of the first e ≥ m experiments are estimated through it
        (:func:`~ccert.workers.etfe.estimate_through_controller`), so bounds come from
        experiment m on.  None: every experiment is needed.
    """

    def __init__(
        self,
        design: ExcitationDesign,
        *,
        n_outputs: int,
        priors: Priors | None,
        lags: int = DEFAULT_LAGS,
        controller_bins: ComplexArray | None = None,
        confidence: float | None = None,
    ) -> None:
        self.design, self.n_outputs, self.priors = design, n_outputs, priors
        from_data = (
            priors is not None and priors.noise_bound is None and priors.noise_amplitude is None
        )
        if from_data != (confidence is not None):
            raise ValueError("a confidence goes with priors whose V̄ comes from the data")
        self.confidence = confidence
        self.controller_bins = controller_bins
        E = design.n_experiments
        self.needed = experiments_needed(design, n_outputs, controller_bins is not None)
        if self.needed < E:
            assert controller_bins is not None
            _check_first_experiments(design, controller_bins, n_outputs, self.needed)
        K = design.periods
        self.cuts = [(e, k) for e in range(self.needed, E + 1) for k in range(1, K + 1)]
        assert len(self.cuts) == look_count(design, n_outputs, controller_bins is not None)
        self.bins = np.array(design.excited_bins())
        self._frf: RecursiveFRF | None = None
        self.channel: np.ndarray | None = None
        if E == 1:
            channel = []
            phasor = []
            for b in self.bins:
                on = [
                    j for j in range(design.n_inputs) if b in design.bins[j] and design.Q[j, 0] != 0
                ]
                if len(on) != 1:
                    raise ValueError(
                        f"bin {b} is injected on {len(on)} channels: a live estimate of one "
                        "experiment needs one injecting channel per bin (a zippered design)"
                    )
                j = on[0]
                k = design.bins[j].index(b)
                phasor.append(
                    design.Q[j, 0] * design.amplitudes[j][k] * np.exp(1j * design.phases[j][k])
                )
                channel.append(j)
            self.channel = np.array(channel)  # the column of T each bin excites
            omega = 2 * np.pi * self.bins / design.n_period  # rad per sample
            self._frf = RecursiveFRF(omega.tolist(), phasor, channels=design.n_inputs, s=lags)
        elif np.linalg.matrix_rank(np.asarray(design.Q, dtype=float)) < design.n_inputs:
            raise ValueError("the design's Q is singular: its experiments do not separate T")
        self._w: list[list[FloatArray]] = [[] for _ in range(E)]  # by experiment
        self._z: list[list[FloatArray]] = [[] for _ in range(E)]
        self._n = 0
        self.bounds: list[PeriodBound] = []

    @property
    def samples(self) -> int:
        return self._n

    @property
    def n_total(self) -> int:
        """The samples of the whole test: E experiments of K·N."""
        return self.design.n_experiments * self.design.n_record

    def _done(self, n: int) -> int:
        """The cuts (record_cut) completed after n samples: what the bounds use."""
        return sum(cut_end(self.design, e, k) <= n for e, k in self.cuts)

    def add(self, injected: FloatArray, measured: FloatArray) -> list[PeriodBound]:
        """Add the next samples (n, channels) of w and z (experiments one after the other);
        returns the bounds of the periods this block completed."""
        w = np.asarray(injected, dtype=float)
        z = np.asarray(measured, dtype=float)
        ch = self.design.n_inputs
        if w.ndim != 2 or w.shape != z.shape or w.shape[1] != ch:
            raise ValueError(f"need injected and measured blocks of shape (n, {ch})")
        if self._n + w.shape[0] > self.n_total:
            raise ValueError(
                f"the design records {self.n_total} samples; {self._n + w.shape[0]} given"
            )
        done_before = self._done(self._n)
        if self._frf is not None:
            self._frf.update_block(z)  # Holzel–Morelli's recursion, a block at a time
        L, a = self.design.n_record, 0
        while a < w.shape[0]:  # split at the experiments' ends
            e = (self._n + a) // L
            b = min(w.shape[0], a + L - (self._n + a) % L)
            self._w[e].append(w[a:b])
            self._z[e].append(z[a:b])
            a = b
        self._n += w.shape[0]
        new = [self._period_bound(*cut) for cut in self.cuts[done_before : self._done(self._n)]]
        self.bounds.extend(new)
        return new

    def record(self, periods: int, experiments: int | None = None) -> tuple[FloatArray, FloatArray]:
        """(injected, measured) of the record of the first ``experiments`` (default all)
        experiments cut at ``periods``: (e, periods·N, channels)."""
        n = periods * self.design.n_period
        e = self.design.n_experiments if experiments is None else experiments
        w = np.stack([np.concatenate(x)[:n] for x in self._w[:e]])
        z = np.stack([np.concatenate(x)[:n] for x in self._z[:e]])
        return w, z

    def cut_design(self, experiments: int, periods: int) -> ExcitationDesign:
        """The design of the record cut at (experiments, periods): Q's first columns."""
        d = self.design
        return dataclasses.replace(d, periods=periods, Q=d.Q[:, :experiments])

    def _period_bound(self, e: int, k: int) -> PeriodBound:
        w, z = self.record(k, e)
        growth = check_growth(z, k)
        end = cut_end(self.design, e, k)
        try:
            est = estimate_margin(
                w,
                z,
                self.cut_design(e, k),
                n_outputs=self.n_outputs,
                priors=self.priors_for(k, e),
                confidence=0.95 if self.confidence is None else self.look_confidence(),
                kappa=False,
                controller_bins=self.controller_bins,
            )
        except EstimationError as exc:
            return PeriodBound(k, None, str(exc), growth, e, end)
        return PeriodBound(k, est, None, growth, e, end)

    def look_confidence(self, confidence: float | None = None) -> float:
        """The level of one look that keeps ``confidence`` (default: the stream's own) over
        the test's L cuts: 1 − (1 − c)/L
        (:func:`~ccert.workers.error_bounds.look_level`, Bonferroni over the looks)."""
        c = self.confidence if confidence is None else confidence
        if c is None:
            raise ValueError("no confidence: the stream's bounds are deterministic")
        return look_level(c, len(self.cuts))

    def statistical_bound(self, bound: PeriodBound, confidence: float) -> MarginEstimate | None:
        """The bound on the same cut as ``bound`` with V̄ estimated from the record's
        noise-only bins near each excited bin at ``confidence``
        (:func:`~ccert.workers.error_bounds.noise_bound_from_data`, as a record uploaded
        with ``noise_from_data`` is estimated), the other priors as given.  Statistical;
        None without priors, without noise-only bins (one period of a design without null
        bins) or where the estimate fails."""
        if self.priors is None:
            return None
        e, k = bound.experiments, bound.periods
        w, z = self.record(k, e)
        priors = dataclasses.replace(self.priors, noise_bound=None, noise_amplitude=None)
        try:
            return estimate_margin(
                w,
                z,
                self.cut_design(e, k),
                n_outputs=self.n_outputs,
                priors=priors,
                confidence=confidence,
                kappa=False,
                controller_bins=self.controller_bins,
            )
        except EstimationError:  # also a record without noise-only bins (estimate_margin)
            return None

    def priors_for(self, periods: int, experiments: int | None = None) -> Priors | None:
        """The priors of the bound on the first ``periods`` periods (of the first
        ``experiments``, default all): with an amplitude prior |v(t)| ≤ v,
        V̄ = √(p·q)·√(kN)·v of that record (the same V̄ the record cut there gets when it
        is uploaded), else as given."""
        pr = self.priors
        if pr is None or pr.noise_amplitude is None:
            return pr
        V = noise_bound_from_amplitude(
            pr.noise_amplitude,
            periods * self.design.n_period,
            self.design.n_inputs,
            self.design.n_experiments if experiments is None else experiments,
        )
        return dataclasses.replace(pr, noise_bound=V)

    def status(self) -> LiveStatus:
        """The state after the samples so far."""
        frf = self._frf
        stat = frf.estimate() if frf is not None and frf.started else None
        L = self.design.n_record
        e = min(self._n // L, self.design.n_experiments - 1)  # the running experiment
        in_exp = self._n - e * L
        if in_exp < self.design.n_period and e > 0:  # just started: the previous one, whole
            e, in_exp = e - 1, L
        growth = early = 1.0
        if in_exp >= 4:
            z = np.concatenate(self._z[e])[:in_exp]
            growth = periodic_growth(z, self.design.n_period)
            early = first_period_growth(z, self.design.n_period)
        return LiveStatus(
            samples=self._n,
            periods=self._n // self.design.n_period,
            statistical=stat,
            bound=self.bounds[-1] if self.bounds else None,
            growth_ratio=growth,
            early_growth=early,
        )

    def margin_upper_estimate(self, status: LiveStatus) -> float | None:
        """A statistical upper estimate of b(P, C): σ̄(T(ω)) ≥ ‖T(ω) e_j‖, so
        1 / max_l ‖T̂ column at ω_l‖ (the point estimate; None before the sines separate)."""
        if status.statistical is None:
            return None
        col = np.sqrt(np.sum(np.abs(status.statistical.response) ** 2, axis=0))  # per bin
        peak = float(np.max(col))
        return math.inf if peak == 0 else 1.0 / peak


def _check_first_experiments(
    design: ExcitationDesign, controller_bins: ComplexArray, n_outputs: int, m: int
) -> None:
    """Raise ValueError unless the design's first m experiments separate X at every bin:
    𝕍 = C·𝕌_r + 𝕌_d of the designed phasors, invertible (estimate_through_controller)."""
    if design.method != "standard":
        raise ValueError("an estimate through the controller needs a standard design")
    bins = list(design.bins[0])
    Cb = np.asarray(controller_bins, dtype=np.complex128)
    if Cb.shape != (len(bins), m, n_outputs):
        raise ValueError(
            f"controller response {Cb.shape}: need (bins, m, p) = ({len(bins)}, {m}, {n_outputs})"
        )
    amp = np.asarray(design.amplitudes, dtype=float)  # (p + m, bins)
    ph = (amp * np.exp(1j * np.asarray(design.phases, dtype=float))).T  # (bins, p + m)
    U = ph[:, :, None] * design.Q[None, :, :m]
    s = np.linalg.svd(Cb @ U[:, :n_outputs] + U[:, n_outputs:], compute_uv=False)
    if np.any(s[:, -1] <= 1e-9 * s[:, 0]):
        raise ValueError(
            f"the design's first {m} experiments do not separate the plant inputs at every "
            "bin through this controller (𝕍 = C·𝕌_r + 𝕌_d is singular)"
        )


# Within the first period of an experiment there is no earlier period to compare with: the
# RMS of the latest N/8 samples over the first N/8 stops the test only past this.  Over
# Park's stable loops (standard design, N = 128 … 1024) a multisine's own envelope gives up
# to 6.7×; a diverging loop passes 25× within a fraction of a period.
EARLY_GROWTH_RATIO = 25.0


def first_period_growth(measured: FloatArray, n_period: int) -> float:
    """The RMS of the latest N/8 samples over that of the first N/8, while the first period
    of an experiment runs (1 once it is complete: :func:`periodic_growth` takes over).

    Parameters
    ----------
    measured : FloatArray
        (n, channels) float, the measured z of the experiment so far.
    n_period : int
        N.

    Returns
    -------
    float
        The ratio (``inf`` for a diverging record; 1 before 2·N/8 samples or after N).
    """
    z = np.asarray(measured, dtype=float)
    N = int(n_period)
    seg = max(4, N // 8)
    n = z.shape[0]
    if n < 2 * seg or n > N:
        return 1.0
    return _rms_ratio(z[n - seg : n], z[:seg])


def _rms_ratio(cur: FloatArray, ref: FloatArray) -> float:
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging record is the point
        first = float(np.sqrt(np.mean(ref**2)))
        last = float(np.sqrt(np.mean(cur**2)))
    if not math.isfinite(last):
        return math.inf
    return last / first if first > 0 else (math.inf if last > 0 else 1.0)


def periodic_growth(measured: FloatArray, n_period: int) -> float:
    """Output growth of a running experiment, phase-aligned: the RMS of the latest samples
    over the RMS of the same phase of the first period.

    In periodic steady state every period repeats, so the ratio is 1 up to noise and the
    decaying transient; a diverging loop makes it grow without bound.  Comparing a part of
    a period with the same part of the first one (rather than quarters of the record, as the
    batch path's :func:`~ccert.workers.margin_from_data.check_growth` does on whole records)
    is what keeps a multisine's uneven envelope from looking like growth.

    Parameters
    ----------
    measured : FloatArray
        (n, channels) float, the measured z of the experiment so far, n > N.
    n_period : int
        N.

    Returns
    -------
    float
        The ratio (``inf`` for a diverging record, or output after an all-zero first
        period; 1 with fewer than N + N/8 samples).
    """
    z = np.asarray(measured, dtype=float)
    N = int(n_period)
    n = z.shape[0]
    k, r = divmod(n, N)
    if n < N + max(4, N // 8):
        return 1.0
    if r >= max(4, N // 8):
        cur, ref = z[k * N : n], z[:r]  # the running period against the first's same part
    else:
        cur, ref = z[(k - 1) * N : k * N], z[:N]  # the last whole period against the first
    return _rms_ratio(cur, ref)


StopKind = Literal["continue", "decided", "unsafe", "useless"]


@dataclass(frozen=True)
class StopDecision:
    stop: bool
    rule: StopKind
    reason: str


def stop_rule(
    test: LiveTest,
    status: LiveStatus,
    *,
    certify_at: float | None = None,
    reject_at: float | None = None,
    margin_floor: float | None = None,
    growth_limit: float = GROWTH_RATIO,
) -> StopDecision:
    """Stop the test now, and why.

    Parameters
    ----------
    test : LiveTest
        The running test.
    status : LiveStatus
        Its state (``test.status()``).
    certify_at : float or None
        A deterministic b⁻ at or above which the test has settled all it can certify (the
        scheduler's need; None: no certification target).
    reject_at : float or None
        A deterministic b⁺ at or below which it has settled all it can reject.
    margin_floor : float or None
        The campaign's safety floor on the live margin (None: no floor).
    growth_limit : float
        The output-growth ratio that stops the test (default: the batch path's warning).

    Returns
    -------
    StopDecision
        ``unsafe`` (growth, or the margin under the floor: the deterministic b⁺, or the
        statistical upper estimate), ``decided`` (the latest deterministic bound settles
        the target), or ``continue``.
    """
    if status.growth_ratio > growth_limit:
        return StopDecision(
            True,
            "unsafe",
            f"output growth: the RMS of the latest samples is {status.growth_ratio:.3g}× that "
            "of the same part of the first period (the loop may be unstable)",
        )
    if status.early_growth > EARLY_GROWTH_RATIO:
        return StopDecision(
            True,
            "unsafe",
            f"output growth within the first period: the RMS of the latest N/8 samples is "
            f"{status.early_growth:.3g}× the first N/8's (the loop may be unstable)",
        )
    bound = status.bound.estimate if status.bound is not None else None
    det = bound.bound if bound is not None and bound.bound.kind == "deterministic" else None
    if margin_floor is not None:
        if det is not None and det.b_upper < margin_floor:
            return StopDecision(
                True,
                "unsafe",
                f"the deterministic b⁺ = {det.b_upper:.4g} is under the floor {margin_floor:g}",
            )
        est = test.margin_upper_estimate(status)
        if est is not None and est < margin_floor:
            return StopDecision(
                True,
                "unsafe",
                f"the live margin estimate {est:.4g} (statistical) is under the floor "
                f"{margin_floor:g}",
            )
    if det is not None and status.bound is not None:
        k = status.bound.where()
        if certify_at is not None and det.b_lower >= certify_at:
            return StopDecision(
                True,
                "decided",
                f"after {k} the deterministic b⁻ = {det.b_lower:.4g} ≥ {certify_at:g}",
            )
        if reject_at is not None and det.b_upper <= reject_at:
            return StopDecision(
                True,
                "decided",
                f"after {k} the deterministic b⁺ = {det.b_upper:.4g} ≤ {reject_at:g}",
            )
    return StopDecision(False, "continue", "not settled yet")


@dataclass(frozen=True)
class LengthPrediction:
    """The deterministic bound predicted for the whole planned record (a prediction).

    The bound of Park Thm 4.3.1 (with the periodic interpolation) is recomputed, by the same
    :func:`~ccert.workers.error_bounds.deterministic_bound`, for the estimate T̂ measured now
    with the error terms of a K-period record: σ_min(𝕌^l) grows like √(K/k) (K copies of one
    period, 1/√(KN) DFT), the transient term of Park (4.19) is that of K·N samples, and V̄ is
    the one the K-period record gets (:meth:`LiveTest.priors_for`: from an amplitude prior it
    grows like √(KN), so its term stays; a V̄ given as a number stays, so its term falls).
    What is assumed is that T̂ stays where it is: this predicts, it bounds nothing.
    """

    periods: int  # K, the planned periods
    b_lower: float
    b_upper: float
    sigma_peak: float  # max_l σ̄(T̂(ω_l)) now


def _etfe_at_length(e: Etfe, k: int, K: int) -> Etfe:
    """The estimate of a k-period record with a K-period record's error terms: σ(𝕌) of
    the K·N DFT grows like √(K/k) (the predictions of ``LengthPrediction``)."""
    grow = math.sqrt(K / k)
    return dataclasses.replace(
        e,
        s_min_U=e.s_min_U * grow,
        s_max_U=e.s_max_U * grow,
        periods=K,
        n_record=e.n_record // k * K,
    )


def _noise_prior_at_length(test: LiveTest, est: MarginEstimate) -> Priors | None:
    """The priors of the whole planned record for a length prediction: the noise prior's
    (``priors_for(K)``), or for a stream whose V̄ comes from the data the cut's V̄ (the
    noise level per bin of a normalized DFT does not change with the record's length,
    as in :func:`predict_full_length_statistical`).  None if there is neither."""
    pr = test.priors_for(test.design.periods)
    if pr is None:
        return None
    if pr.noise_bound is not None:
        return pr
    if test.confidence is None or est.bound.kind != "statistical":
        return None
    return dataclasses.replace(pr, noise_bound=float(est.bound.details["noise_bound"]))


def _bound_at_length(test: LiveTest, est: MarginEstimate, k: int, noise_scale: float) -> Any:
    """The bound of the current estimate with a K-period record's error terms and the noise
    bound (:func:`_noise_prior_at_length`) scaled by ``noise_scale`` (``LengthPrediction``)."""
    K = test.design.periods
    eK = _etfe_at_length(est.etfe, k, K)
    pr = _noise_prior_at_length(test, est)
    assert pr is not None and pr.noise_bound is not None
    pr = dataclasses.replace(
        pr,
        noise_bound=pr.noise_bound * noise_scale,
        noise_amplitude=None if pr.noise_amplitude is None else pr.noise_amplitude * noise_scale,
    )
    return deterministic_bound(eK, pr, q_sigma_max(test.design))


def predict_full_length(test: LiveTest, bound: PeriodBound) -> LengthPrediction | None:
    """The bound a record of the design's planned length is predicted to give (class
    :class:`LengthPrediction`), from the deterministic bound at ``bound.periods``.

    Parameters
    ----------
    test : LiveTest
        The running test (its design gives K).
    bound : PeriodBound
        A completed period's bound.

    Returns
    -------
    LengthPrediction or None
        None when there is nothing to predict from: no estimate, or a bound that is neither
        deterministic from the noise prior nor, for a stream whose V̄ comes from the data
        (``LiveTest.confidence``), statistical (then the cut's V̄ is kept: the prediction
        is statistical at the look's level).
    """
    est = bound.estimate
    if est is None:
        return None
    prior = est.bound.kind == "deterministic" and est.bound.noise_source == "prior"
    if not prior and not (test.confidence is not None and est.bound.kind == "statistical"):
        return None
    if _noise_prior_at_length(test, est) is None:
        return None
    mb = _bound_at_length(test, est, bound.periods, 1.0)
    return LengthPrediction(
        periods=test.design.periods,
        b_lower=float(mb.b_lower),
        b_upper=float(mb.b_upper),
        sigma_peak=float(np.max(est.bound.sigma_hat)),
    )


def predict_full_length_statistical(
    test: LiveTest, bound: PeriodBound, confidence: float
) -> LengthPrediction | None:
    """The statistical bound a record of the planned length is predicted to give: the cut's
    V̄ from the data (:meth:`LiveTest.statistical_bound`; the noise level per bin of a
    normalized DFT does not change with the record's length) with a K-period record's
    error terms, as :func:`predict_full_length` predicts the deterministic one.

    Parameters
    ----------
    test : LiveTest
        The running test (its design gives K).
    bound : PeriodBound
        A completed period's cut.
    confidence : float
        The look's confidence (:meth:`LiveTest.look_confidence`).

    Returns
    -------
    LengthPrediction or None
        None where the cut has no statistical bound (one period without null bins).
    """
    st = test.statistical_bound(bound, confidence)
    if st is None or test.priors is None:
        return None
    K = test.design.periods
    eK = _etfe_at_length(st.etfe, bound.periods, K)
    pr = dataclasses.replace(
        test.priors, noise_bound=float(st.bound.details["noise_bound"]), noise_amplitude=None
    )
    mb = deterministic_bound(eK, pr, q_sigma_max(test.cut_design(bound.experiments, K)))
    return LengthPrediction(
        periods=K,
        b_lower=float(mb.b_lower),
        b_upper=float(mb.b_upper),
        sigma_peak=float(np.max(st.bound.sigma_hat)),
    )


def useless_rule(
    test: LiveTest,
    bound: PeriodBound,
    *,
    certify_level: float,
    reject_level: float,
    statistical_confidence: float | None = None,
) -> StopDecision | None:
    """``useless`` when the whole planned record is predicted to settle nothing.

    A test of C_i certifies a controller only with b⁻(P, C_i) > a_c (Park (2.16): the lower
    bound inferred for C_j is at most C_i's, frequency-wise too) and rejects one only with
    b⁺(P, C_i) < a_r (Park (2.14)).  When the prediction for the planned K periods
    (:func:`predict_full_length`) has b⁻ ≤ a_c and b⁺ ≥ a_r, the rest of the test is
    useless.  The reason says what test would certify: the largest noise amplitude (or V̄)
    at which a record of this design is predicted to, or that none is (the estimate σ̄(T̂)
    is over 1/a_c, or the transient and interpolation terms alone are too large).  A
    stream whose V̄ comes from the data (``LiveTest.confidence``) is predicted with its
    cut's V̄, a statistical prediction at the look's level.

    Parameters
    ----------
    test : LiveTest
        The running test.
    bound : PeriodBound
        The latest completed period's bound.
    certify_level, reject_level : float
        The campaign's a_c and a_r.
    statistical_confidence : float or None
        Where the campaign allows statistical bounds: the looks' confidence.  The test is
        then useless only if the statistical bound of the planned length
        (:func:`predict_full_length_statistical`) is predicted to settle nothing too, and
        not before a cut has a statistical bound (default ``None``: deterministic only).

    Returns
    -------
    StopDecision or None
        ``useless`` with the reason and what test would do, or None (the test may settle
        something).
    """
    if bound.periods >= test.design.periods:
        return None  # the test is over anyway
    if bound.experiments < test.design.n_experiments:
        return None  # an estimate through the controller: not predicted (docs/live-tests.md)
    pred = predict_full_length(test, bound)
    if pred is None or pred.b_lower > certify_level or pred.b_upper < reject_level:
        return None
    if statistical_confidence is not None:
        sp = predict_full_length_statistical(test, bound, statistical_confidence)
        if sp is None or sp.b_lower > certify_level or sp.b_upper < reject_level:
            return None
    assert bound.estimate is not None
    K = pred.periods
    head = (
        f"after {bound.periods} of {K} periods the whole record is predicted to give "
        f"b⁻ = {pred.b_lower:.4g} (≤ a_c = {certify_level:g}) and b⁺ = {pred.b_upper:.4g} "
        f"(≥ a_r = {reject_level:g}): it cannot certify or reject anything"
    )
    if certify_level <= 0 or pred.sigma_peak >= 1.0 / certify_level:
        return StopDecision(
            True,
            "useless",
            head + f"; the estimate itself, max σ̄(T̂) = {pred.sigma_peak:.4g}, is at or over "
            f"1/a_c: no test of this loop is predicted to certify it",
        )

    def certifies(scale: float) -> bool:
        assert bound.estimate is not None
        return bool(
            _bound_at_length(test, bound.estimate, bound.periods, scale).b_lower > certify_level
        )

    if not certifies(0.0):
        return StopDecision(
            True,
            "useless",
            head + "; even without noise the transient and interpolation terms keep b⁻ under "
            "a_c: a longer pre-experiment or period would",
        )
    lo, hi = 0.0, 1.0  # certifies(lo), not certifies(hi)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if certifies(mid) else (lo, mid)
    pr = test.priors
    assert pr is not None
    if pr.noise_amplitude is not None:
        what = (
            f"a noise amplitude under {lo * pr.noise_amplitude:.3g} (now "
            f"{pr.noise_amplitude:.3g}), or an excitation {1 / max(lo, 1e-300):.3g}× larger, "
            "would"
        )
    else:
        what = f"a noise bound V̄ {1 / max(lo, 1e-300):.3g}× smaller would"
    return StopDecision(True, "useless", head + f"; with this design {what}")
