"""Excitation design for closed-loop tests of T(P, C) (docs/design.md §2.5).

Two designs, both periodic with every excited frequency on a DFT bin of one
period of N samples:

* Park's *standard test signal* (Park Def. 4.2.1, Thm 4.2.2): one scalar
  multisine u(t) with a pre-experiment of N_r samples, u(t) = u(t + N) on
  [−N_r, −1] (Park (4.10)), applied in q experiments as q_i·u(t).  Q =
  [q_1 … q_q] is a true Hadamard matrix where one of that order is known
  (Sylvester, Paley I/II and their Kronecker products), else a scaled
  orthogonal (Hartley) matrix.  Park's 6×6 "Hadamard" matrix of §4.5 is not
  one (docs/design.md §0); any well-conditioned Q works, and cond(Q) is reported.
* Regan's single-experiment *zippered* multisine (Regan §2.1): disjoint
  interleaved bin sets per input, null bins between them, Schroeder phases
  (Regan (2.4) with p_l, not p_l², docs/design.md §0), optionally a low-peak-factor
  phase optimizer (iterative clipping), peak factor reported.

Channel j of experiment i is ``Q[j, i] · s_j(t)`` with
``s_j(t) = Σ_k a_jk cos(2π l_jk t / N + φ_jk)``.  For the standard design all
s_j are the same signal; for the zippered design Q is a column of ones.

Pure functions; invalid designs raise :class:`DesignError` with a reason.

One concept, one module (about 940 lines with its numpydoc): excitation design, its
validation and the signals it generates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class DesignError(ValueError):
    """An excitation design is refused; the message says why."""


# --------------------------------------------------------------------------- Q matrices


def _is_prime(p: int) -> bool:
    if p < 2:
        return False
    return all(p % d for d in range(2, int(p**0.5) + 1))


def _jacobsthal(p: int) -> NDArray[np.int64]:
    """Q_ij = χ(j − i) for the quadratic character χ mod a prime p."""
    squares = {(x * x) % p for x in range(1, p)}
    chi = np.array([0] + [1 if a in squares else -1 for a in range(1, p)], dtype=np.int64)
    idx = (np.arange(p)[None, :] - np.arange(p)[:, None]) % p
    return np.asarray(chi[idx], dtype=np.int64)


def _paley1(p: int) -> NDArray[np.int64]:
    """Paley construction I, order p + 1 for a prime p ≡ 3 (mod 4)."""
    Qj = _jacobsthal(p)
    n = p + 1
    S = np.zeros((n, n), dtype=np.int64)
    S[0, 1:] = 1
    S[1:, 0] = -1
    S[1:, 1:] = Qj
    return S + np.eye(n, dtype=np.int64)


def _paley2(p: int) -> NDArray[np.int64]:
    """Paley construction II, order 2(p + 1) for a prime p ≡ 1 (mod 4)."""
    Qj = _jacobsthal(p)
    n = p + 1
    S = np.zeros((n, n), dtype=np.int64)
    S[0, 1:] = 1
    S[1:, 0] = 1
    S[1:, 1:] = Qj
    A = np.array([[1, -1], [-1, -1]], dtype=np.int64)
    B = np.array([[1, 1], [1, -1]], dtype=np.int64)
    out = np.zeros((2 * n, 2 * n), dtype=np.int64)
    for i in range(n):
        for j in range(n):
            blk = B if S[i, j] == 0 else S[i, j] * A
            out[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = blk
    return out


def hadamard(n: int) -> NDArray[np.int64] | None:
    """A Hadamard matrix of order n (HᵀH = nI, entries ±1), or None if none is known here.

    Constructions: Sylvester (2^k), Paley I (p + 1, p ≡ 3 mod 4 prime), Paley II
    (2(p + 1), p ≡ 1 mod 4 prime) and Kronecker products of these.

    Parameters
    ----------
    n : int
        The order.

    Returns
    -------
    NDArray[np.int64] or None
        (n, n) int, H with HᵀH = nI, or ``None``.
    """
    if n == 1:
        return np.ones((1, 1), dtype=np.int64)
    if n == 2:
        return np.array([[1, 1], [1, -1]], dtype=np.int64)
    if n % 4 != 0:
        return None
    p = n - 1
    if _is_prime(p) and p % 4 == 3:
        return _paley1(p)
    if n % 2 == 0:
        p2 = n // 2 - 1
        if _is_prime(p2) and p2 % 4 == 1:
            return _paley2(p2)
    for a in range(2, n // 2 + 1):
        if n % a == 0:
            Ha, Hb = hadamard(a), hadamard(n // a)
            if Ha is not None and Hb is not None:
                return np.kron(Ha, Hb)
    return None


@dataclass(frozen=True)
class QMatrix:
    """The experiment matrix Q (Park Thm 4.2.2) and its condition number."""

    Q: FloatArray
    kind: str  # "hadamard" | "orthogonal" | "ones"
    cond: float
    sigma_max: float
    sigma_min: float


def experiment_matrix(n: int) -> QMatrix:
    """Q for n inputs: Hadamard if the order allows, else a scaled Hartley matrix.

    The Hartley matrix cas(2πjk/n) = cos + sin is orthogonal up to scale
    (HᵀH = nI), so cond(Q) = 1; it is scaled to max |Q_ij| = 1 so that no
    channel exceeds the signal amplitude.

    Parameters
    ----------
    n : int
        The number of inputs (and experiments), n ≥ 1.

    Returns
    -------
    QMatrix
        The (n, n) float Q, its kind ("hadamard" or "orthogonal"), cond(Q), σ̄(Q) and
        σ_min(Q).

    Raises
    ------
    DesignError
        If n < 1.
    """
    if n < 1:
        raise DesignError(f"number of inputs must be at least 1, got {n}")
    H = hadamard(n)
    if H is not None:
        Q = H.astype(float)
        kind = "hadamard"
    else:
        jk = np.outer(np.arange(n), np.arange(n)) * 2 * np.pi / n
        Q = np.cos(jk) + np.sin(jk)
        Q = Q / np.max(np.abs(Q))
        kind = "orthogonal"
    s = np.linalg.svd(Q, compute_uv=False)
    return QMatrix(Q, kind, float(s[0] / s[-1]), float(s[0]), float(s[-1]))


# --------------------------------------------------------------------------- designs


@dataclass(frozen=True)
class ExcitationDesign:
    """A periodic excitation, all frequencies on bins of one period of N samples.

    ``bins[j]``, ``amplitudes[j]``, ``phases[j]``: the multisine s_j of input
    channel j.  ``Q`` (n_inputs × n_experiments): experiment i injects
    Q[j, i]·s_j(t) on channel j, for t ∈ [−N_r, K·N − 1]; samples 0 … K·N − 1
    are recorded.  ``null_bins``: bins left empty on every channel (zippered).
    """

    method: str  # "standard" | "zippered"
    dt: float
    n_period: int
    periods: int
    n_pre: int
    channel_names: tuple[str, ...]
    bins: tuple[tuple[int, ...], ...]
    amplitudes: tuple[tuple[float, ...], ...]
    phases: tuple[tuple[float, ...], ...]
    Q: FloatArray
    q_kind: str
    cond_Q: float
    null_bins: tuple[int, ...]
    peak_factor: tuple[float, ...]
    u_max: tuple[float, ...]

    @property
    def n_inputs(self) -> int:
        return len(self.bins)

    @property
    def n_experiments(self) -> int:
        return int(self.Q.shape[1])

    @property
    def n_record(self) -> int:
        """Recorded samples per experiment, K·N."""
        return self.n_period * self.periods

    def excited_bins(self) -> tuple[int, ...]:
        """All bins (of one period) excited on some channel, ascending.

        Returns
        -------
        tuple of int
            The excited bin indices l.
        """
        return tuple(sorted({b for bs in self.bins for b in bs}))

    def omega(self, bins: object) -> FloatArray:
        """Bin indices of one period to rad/s: ω = 2π l / (N dt).

        Parameters
        ----------
        bins : object
            Array-like of bin indices l (any shape).

        Returns
        -------
        FloatArray
            ω in rad/s, the shape of ``bins``.
        """
        return np.asarray(bins, dtype=float) * 2 * np.pi / (self.n_period * self.dt)


def multisine(
    bins: IntArray, amps: FloatArray, phases: FloatArray, n_period: int, t: IntArray
) -> FloatArray:
    """Σ_k a_k cos(2π l_k t / N + φ_k) at integer times t (any sign).

    Parameters
    ----------
    bins : IntArray
        (n,) int, the bins l_k, with 0 < l_k < N/2.
    amps : FloatArray
        (n,) float, the amplitudes a_k.
    phases : FloatArray
        (n,) float, the phases φ_k in rad.
    n_period : int
        N, the period in samples.
    t : IntArray
        (T,) int, the sample times (the signal is N-periodic).

    Returns
    -------
    FloatArray
        (T,) float, the multisine at t.
    """
    if len(bins) == 0:
        return np.zeros(len(t))
    X = np.zeros(n_period // 2 + 1, dtype=np.complex128)
    b = np.asarray(bins, dtype=np.int64)
    np.add.at(
        X,
        b,
        0.5
        * n_period
        * np.asarray(amps, dtype=float)
        * np.exp(1j * np.asarray(phases, dtype=float)),
    )
    one = np.fft.irfft(X, n=n_period)
    return np.asarray(one[np.mod(np.asarray(t, dtype=np.int64), n_period)], dtype=float)


def channel_signal(design: ExcitationDesign, j: int, t: IntArray) -> FloatArray:
    """s_j(t), the base multisine of channel j.

    Parameters
    ----------
    design : ExcitationDesign
        The design.
    j : int
        The channel index (from 0).
    t : IntArray
        (T,) int, the sample times.

    Returns
    -------
    FloatArray
        (T,) float, s_j(t) (before the factor Q[j, i] of experiment i).
    """
    return multisine(
        np.asarray(design.bins[j], dtype=np.int64),
        np.asarray(design.amplitudes[j], dtype=float),
        np.asarray(design.phases[j], dtype=float),
        design.n_period,
        t,
    )


def signals(design: ExcitationDesign, *, include_pre: bool = True) -> FloatArray:
    """Injected signals, shape (n_experiments, N_r + K·N, n_inputs) (or without the pre part).

    Because every s_j has period N, u(t) = u(t + N) on [−N_r, −1] holds by
    construction (Park (4.10)).

    Parameters
    ----------
    design : ExcitationDesign
        The design.
    include_pre : bool, optional
        Start at t = −N_r (the default) or at t = 0.

    Returns
    -------
    FloatArray
        (n_experiments, N_r + K·N, n_inputs) float, or (n_experiments, K·N, n_inputs)
        without the pre-experiment: Q[j, i]·s_j(t) for experiment i, channel j.
    """
    start = -design.n_pre if include_pre else 0
    t = np.arange(start, design.n_record, dtype=np.int64)
    S = np.stack([channel_signal(design, j, t) for j in range(design.n_inputs)], axis=1)
    # experiment i, channel j: Q[j, i] s_j(t)
    return np.asarray(S[None, :, :] * design.Q.T[:, None, :], dtype=float)


def schroeder_phases(n: int) -> FloatArray:
    """Schroeder phases φ_l = −π l (l − 1)/n, l = 1 … n.

    Regan (2.4) with p_l (docs/design.md §0).

    Parameters
    ----------
    n : int
        The number of excited bins.

    Returns
    -------
    FloatArray
        (n,) float, φ_1, …, φ_n in rad.
    """
    k = np.arange(1, n + 1, dtype=float)
    return np.asarray(-np.pi * k * (k - 1) / n, dtype=float)


def peak_factor(x: FloatArray) -> float:
    """Crest factor max|x| / rms(x) (√2 for a single sine).

    Parameters
    ----------
    x : FloatArray
        A signal.

    Returns
    -------
    float
        max|x| / rms(x), ``inf`` for a zero signal.
    """
    rms = float(np.sqrt(np.mean(np.asarray(x, dtype=float) ** 2)))
    return float(np.max(np.abs(x)) / rms) if rms > 0 else float("inf")


def optimize_phases(
    bins: IntArray, amps: FloatArray, phases: FloatArray, n_period: int, iterations: int = 200
) -> FloatArray:
    """Lower the peak factor by iterative clipping (Van der Ouderaa et al.).

    Clip the time signal at a fraction of its peak, keep the phases of its DFT at
    the excited bins, restore the amplitudes; keep the best iterate.  Only the
    phases change, so the amplitude spectrum (and the design's SNR) is the same.

    Parameters
    ----------
    bins : IntArray
        (n,) int, the excited bins l_k.
    amps : FloatArray
        (n,) float, the amplitudes a_k.
    phases : FloatArray
        (n,) float, the starting phases (e.g. :func:`schroeder_phases`).
    n_period : int
        N, the period in samples.
    iterations : int, optional
        Number of clipping steps (default 200).

    Returns
    -------
    FloatArray
        (n,) float, the phases with the lowest peak factor found (the starting ones if none
        is lower).
    """
    t = np.arange(n_period, dtype=np.int64)
    best = np.asarray(phases, dtype=float).copy()
    x = multisine(bins, amps, best, n_period, t)
    best_pf = peak_factor(x)
    ph = best.copy()
    for _ in range(iterations):
        x = multisine(bins, amps, ph, n_period, t)
        lim = 0.9 * float(np.max(np.abs(x)))
        X = np.fft.rfft(np.clip(x, -lim, lim))
        ph = np.angle(X[bins])
        pf = peak_factor(multisine(bins, amps, ph, n_period, t))
        if pf < best_pf:
            best_pf, best = pf, ph.copy()
    return np.asarray(best, dtype=float)


def _band_bins(
    n_period: int, dt: float, band: tuple[float, float] | None, max_bins: int | None
) -> list[int]:
    """Bins 1 … N/2 − 1 inside the band (rad/s), thinned to at most max_bins."""
    nyq = n_period // 2
    w_bin = 2 * np.pi / (n_period * dt)
    if band is None:
        lo_b, hi_b = 1, nyq - 1 if n_period % 2 == 0 else nyq
    else:
        lo, hi = band
        if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0 or hi <= lo:
            raise DesignError(f"band must be 0 ≤ low < high, got ({lo}, {hi}) rad/s")
        if hi > np.pi / dt * (1 + 1e-12):
            raise DesignError(
                f"band upper edge {hi:g} rad/s is above the Nyquist frequency {np.pi / dt:g} rad/s"
            )
        lo_b = max(1, int(np.ceil(lo / w_bin - 1e-9)))
        hi_b = min(nyq - 1 if n_period % 2 == 0 else nyq, int(np.floor(hi / w_bin + 1e-9)))
    out = list(range(lo_b, hi_b + 1))
    if not out:
        raise DesignError(
            f"no DFT bin of the period (spacing {w_bin:g} rad/s) lies inside the band; "
            "lengthen the period or widen the band"
        )
    if max_bins is not None and len(out) > max_bins:
        idx = np.unique(np.round(np.linspace(0, len(out) - 1, max_bins)).astype(int))
        out = [out[i] for i in idx]
    return out


def _check_common(
    dt: float, n_period: int, periods: int, n_pre: int, n_inputs: int, amplitude: object
) -> FloatArray:
    if not (np.isfinite(dt) and dt > 0):
        raise DesignError(f"sample time must be positive, got {dt}")
    if n_period < 4:
        raise DesignError(f"period must have at least 4 samples, got {n_period}")
    if periods < 1:
        raise DesignError(f"periods must be at least 1, got {periods}")
    if n_pre < 0:
        raise DesignError(f"pre-experiment length must be ≥ 0, got {n_pre}")
    if n_inputs < 1:
        raise DesignError(f"number of inputs must be at least 1, got {n_inputs}")
    amp = np.broadcast_to(np.asarray(amplitude, dtype=float), (n_inputs,)).copy()
    if not np.all(np.isfinite(amp)) or np.any(amp <= 0):
        raise DesignError("amplitude per channel must be positive and finite")
    return amp


def _names(n: int, names: tuple[str, ...] | None) -> tuple[str, ...]:
    if names is None:
        return tuple(f"w{j + 1}" for j in range(n))
    if len(names) != n:
        raise DesignError(f"{len(names)} channel names for {n} inputs")
    return tuple(names)


def _scale_to_peak(
    bins: list[int], phases: FloatArray, n_period: int, peak: float
) -> tuple[FloatArray, float, float]:
    """Equal amplitudes scaled so max|s(t)| = peak; returns (amps, peak factor, max)."""
    b = np.asarray(bins, dtype=np.int64)
    ones = np.ones(len(bins))
    x = multisine(b, ones, phases, n_period, np.arange(n_period, dtype=np.int64))
    scale = peak / float(np.max(np.abs(x)))
    return ones * scale, peak_factor(x), peak


def standard_design(
    *,
    dt: float,
    n_inputs: int,
    n_period: int,
    periods: int = 1,
    n_pre: int = 0,
    amplitude: float | list[float] = 1.0,
    band: tuple[float, float] | None = None,
    max_bins: int | None = None,
    bins: list[int] | None = None,
    channel_names: tuple[str, ...] | None = None,
    optimize: bool = False,
) -> ExcitationDesign:
    """Park's standard test signal (Def. 4.2.1) with q = n_inputs experiments (Thm 4.2.2).

    A flat-spectrum multisine with Schroeder phases on the bins of the band
    (or the given ``bins``); channel j of experiment i is Q[j, i]·a_j·u(t) with
    max|u| = 1, so |injected_j| ≤ a_j (the amplitude).  Park's u^max for the
    scalar signal is 1 in units of a_j.

    Parameters
    ----------
    dt : float
        The sample time.
    n_inputs : int
        The number of input channels (p + m for T(P, C)).
    n_period : int
        N, the period in samples (≥ 4).
    periods : int, optional
        K, the number of recorded periods (default 1).
    n_pre : int, optional
        N_r, the pre-experiment in samples (default 0).
    amplitude : float or list of float, optional
        a_j, one for all channels or one per channel (default 1).
    band : tuple of float or None, optional
        (low, high) in rad/s, the excited band (default ``None``: every bin from 1 to below
        Nyquist).
    max_bins : int or None, optional
        Thin the band's bins to at most this many (default ``None``).
    bins : list of int or None, optional
        Explicit bins instead of a band (default ``None``).
    channel_names : tuple of str or None, optional
        Names of the channels (default w1, w2, …).
    optimize : bool, optional
        Lower the peak factor with :func:`optimize_phases` (default ``False``).

    Returns
    -------
    ExcitationDesign
        The standard design, Q from :func:`experiment_matrix`.

    Raises
    ------
    DesignError
        If a parameter is out of range, the band is invalid or holds no bin, or a bin is
        off the grid, at or above Nyquist, or listed twice.
    """
    amp = _check_common(dt, n_period, periods, n_pre, n_inputs, amplitude)
    if bins is None:
        bl = _band_bins(n_period, dt, band, max_bins)
    else:
        bl = _validate_bins(list(bins), n_period)
    ph = schroeder_phases(len(bl))
    if optimize:
        ph = optimize_phases(np.asarray(bl, dtype=np.int64), np.ones(len(bl)), ph, n_period)
    a1, pf, _ = _scale_to_peak(bl, ph, n_period, 1.0)
    qm = experiment_matrix(n_inputs)
    return ExcitationDesign(
        method="standard",
        dt=float(dt),
        n_period=n_period,
        periods=periods,
        n_pre=n_pre,
        channel_names=_names(n_inputs, channel_names),
        bins=tuple(tuple(bl) for _ in range(n_inputs)),
        amplitudes=tuple(tuple(float(x) for x in a1 * amp[j]) for j in range(n_inputs)),
        phases=tuple(tuple(float(x) for x in ph) for _ in range(n_inputs)),
        Q=qm.Q,
        q_kind=qm.kind,
        cond_Q=qm.cond,
        null_bins=(),
        peak_factor=tuple(pf for _ in range(n_inputs)),
        u_max=tuple(float(a) for a in amp),
    )


def _validate_bins(bins: list[int], n_period: int) -> list[int]:
    for b in bins:
        if isinstance(b, float) and not float(b).is_integer():
            raise DesignError(f"frequency bin {b} is off the DFT grid (not an integer bin)")
        if int(b) < 1:
            raise DesignError(f"bin {b}: DC (bin 0) and negative bins cannot be excited")
        if 2 * int(b) >= n_period:
            raise DesignError(f"bin {b} is at or above the Nyquist bin {n_period // 2}")
    out = sorted({int(b) for b in bins})
    if len(out) != len(bins):
        raise DesignError("a bin is listed twice")
    return out


def zippered_design(
    *,
    dt: float,
    n_inputs: int,
    n_period: int,
    periods: int = 2,
    n_pre: int = 0,
    amplitude: float | list[float] = 1.0,
    band: tuple[float, float] | None = None,
    null_every: int = 1,
    optimize: bool = True,
    channel_names: tuple[str, ...] | None = None,
) -> ExcitationDesign:
    """Regan's single-experiment zippered multisine (Regan §2.1).

    The band's bins are dealt round-robin to the inputs; after every
    ``null_every`` rounds one bin is left empty on every channel (a null bin,
    Regan §2.2) to measure the noise.  Schroeder phases per channel,
    optionally improved by :func:`optimize_phases`; each channel is scaled so
    max|s_j| equals its amplitude and the peak factor is reported.

    Parameters
    ----------
    dt : float
        The sample time.
    n_inputs : int
        The number of input channels.
    n_period : int
        N, the period in samples (≥ 4).
    periods : int, optional
        K, the number of recorded periods (default 2).
    n_pre : int, optional
        N_r, the pre-experiment in samples (default 0).
    amplitude : float or list of float, optional
        The peak amplitude, one for all channels or one per channel (default 1).
    band : tuple of float or None, optional
        (low, high) in rad/s (default ``None``: every bin from 1 to below Nyquist).
    null_every : int, optional
        Rounds between null bins, 0 for none (default 1).
    optimize : bool, optional
        Lower the peak factor with :func:`optimize_phases` (default ``True``).
    channel_names : tuple of str or None, optional
        Names of the channels (default w1, w2, …).

    Returns
    -------
    ExcitationDesign
        The zippered design (one experiment, Q a column of ones).

    Raises
    ------
    DesignError
        If a parameter is out of range, the band is invalid or too narrow, or a channel
        gets no bin.
    """
    amp = _check_common(dt, n_period, periods, n_pre, n_inputs, amplitude)
    if null_every < 0:
        raise DesignError("null_every must be ≥ 0 (0: no null bins)")
    allb = _band_bins(n_period, dt, band, None)
    per_ch: list[list[int]] = [[] for _ in range(n_inputs)]
    nulls: list[int] = []
    k = 0
    rounds = 0
    while k < len(allb):
        for j in range(n_inputs):
            if k < len(allb):
                per_ch[j].append(allb[k])
                k += 1
        rounds += 1
        if null_every and rounds % null_every == 0 and k < len(allb):
            nulls.append(allb[k])
            k += 1
    return make_design(
        method="zippered",
        dt=dt,
        n_period=n_period,
        periods=periods,
        n_pre=n_pre,
        bins=per_ch,
        amplitude=list(amp),
        null_bins=nulls,
        optimize=optimize,
        channel_names=channel_names,
    )


def make_design(
    *,
    method: str,
    dt: float,
    n_period: int,
    periods: int,
    n_pre: int,
    bins: list[list[int]],
    amplitude: list[float],
    null_bins: list[int] | None = None,
    optimize: bool = False,
    channel_names: tuple[str, ...] | None = None,
    phases: list[list[float]] | None = None,
) -> ExcitationDesign:
    """A design from explicit bins per channel; refuses off-bin, above-Nyquist, overlap.

    ``method="standard"``: all channels must share the same bins (Park);
    ``"zippered"``: bin sets must be disjoint between channels and from the null bins.

    Parameters
    ----------
    method : str
        "standard" or "zippered".
    dt : float
        The sample time.
    n_period : int
        N, the period in samples (≥ 4).
    periods : int
        K, the number of recorded periods.
    n_pre : int
        N_r, the pre-experiment in samples.
    bins : list of list of int
        The excited bins of each channel.
    amplitude : list of float
        The peak amplitude max|s_j| of each channel.
    null_bins : list of int or None, optional
        Bins left empty on every channel (zippered only; default ``None``).
    optimize : bool, optional
        Lower the peak factor with :func:`optimize_phases` (default ``False``); not used when
        ``phases`` is given.
    channel_names : tuple of str or None, optional
        Names of the channels (default w1, w2, …).
    phases : list of list of float or None, optional
        Explicit phases per channel, one per bin (default ``None``: Schroeder phases).

    Returns
    -------
    ExcitationDesign
        The design.

    Raises
    ------
    DesignError
        If a parameter is out of range, a bin is off the grid, at or above Nyquist or
        repeated, a channel has no bin, the bins break the method's rule, the method is
        unknown, or the phases do not match the bins.
    """
    n = len(bins)
    amp = _check_common(dt, n_period, periods, n_pre, n, amplitude)
    bl = [_validate_bins(list(b), n_period) for b in bins]
    if any(len(b) == 0 for b in bl):
        raise DesignError("every input channel needs at least one excited bin")
    nulls = _validate_bins(list(null_bins or []), n_period) if null_bins else []
    if method == "standard":
        if any(b != bl[0] for b in bl):
            raise DesignError("standard design: every channel must use the same bins")
        if nulls:
            raise DesignError("standard design has no null bins (use more periods instead)")
        qm = experiment_matrix(n)
    elif method == "zippered":
        seen: dict[int, int] = {}
        for j, b in enumerate(bl):
            for x in b:
                if x in seen:
                    raise DesignError(
                        f"bin {x} is excited on both channel {seen[x] + 1} and channel {j + 1}: "
                        "zippered bin sets must be disjoint"
                    )
                seen[x] = j
        for x in nulls:
            if x in seen:
                raise DesignError(f"null bin {x} is also excited on channel {seen[x] + 1}")
        Qo = np.ones((n, 1))
        s = np.linalg.svd(Qo, compute_uv=False)
        qm = QMatrix(Qo, "ones", 1.0, float(s[0]), float(s[-1]))
    else:
        raise DesignError(f"unknown method {method!r} (expected standard or zippered)")
    amps: list[tuple[float, ...]] = []
    phs: list[tuple[float, ...]] = []
    pfs: list[float] = []
    for j, b in enumerate(bl):
        if phases is not None:
            ph = np.asarray(phases[j], dtype=float)
            if ph.shape != (len(b),):
                raise DesignError(f"channel {j + 1}: {ph.size} phases for {len(b)} bins")
        else:
            ph = schroeder_phases(len(b))
            if optimize:
                ph = optimize_phases(np.asarray(b, dtype=np.int64), np.ones(len(b)), ph, n_period)
        a1, pf, _ = _scale_to_peak(b, ph, n_period, float(amp[j]))
        amps.append(tuple(float(x) for x in a1))
        phs.append(tuple(float(x) for x in ph))
        pfs.append(pf)
    return ExcitationDesign(
        method=method,
        dt=float(dt),
        n_period=n_period,
        periods=periods,
        n_pre=n_pre,
        channel_names=_names(n, channel_names),
        bins=tuple(tuple(b) for b in bl),
        amplitudes=tuple(amps),
        phases=tuple(phs),
        Q=qm.Q,
        q_kind=qm.kind,
        cond_Q=qm.cond,
        null_bins=tuple(nulls),
        peak_factor=tuple(pfs),
        u_max=tuple(float(a) for a in amp),
    )


def frequencies_to_bins(
    freqs_rad_s: list[float], n_period: int, dt: float, rtol: float = 1e-9
) -> list[int]:
    """Map frequencies (rad/s) to bins of the period; refuse off-bin or above-Nyquist ones.

    Parameters
    ----------
    freqs_rad_s : list of float
        Frequencies ω in rad/s.
    n_period : int
        N, the period in samples.
    dt : float
        The sample time.
    rtol : float, optional
        Relative tolerance for being on a bin (default 1e-9).

    Returns
    -------
    list of int
        The bins l = ω N dt / (2π).

    Raises
    ------
    DesignError
        If a frequency is at or above the Nyquist frequency π/dt or off the DFT grid.
    """
    w_bin = 2 * np.pi / (n_period * dt)
    out = []
    for w in freqs_rad_s:
        if w >= np.pi / dt:
            raise DesignError(
                f"frequency {w:g} rad/s is at or above the Nyquist frequency {np.pi / dt:g} rad/s"
            )
        x = w / w_bin
        if abs(x - round(x)) > rtol * max(1.0, abs(x)):
            raise DesignError(
                f"frequency {w:g} rad/s is off the DFT grid: it is {x:.4f} bins "
                f"(bin spacing {w_bin:g} rad/s); the record would leak"
            )
        out.append(round(x))
    return out


def design_from_spec(
    *,
    method: str,
    dt: float,
    n_period: int,
    periods: int,
    n_pre: int,
    channel_names: tuple[str, ...],
    bins: list[list[int]],
    amplitudes: list[list[float]],
    phases: list[list[float]],
    Q: FloatArray,
    q_kind: str,
    null_bins: list[int],
    peak_factor: tuple[float, ...],
    u_max: tuple[float, ...],
) -> ExcitationDesign:
    """A stored design exactly as written (the ``excitation/1`` fields), validated.

    The bins, phases and null bins pass :func:`make_design`'s checks; Q must be
    non-singular with at least as many experiments as inputs (standard, Park §4.2), or the
    n×1 column of ones of a zippered design (one experiment, every channel on its own bins,
    Regan §2.1).  Raises :class:`DesignError`.

    Parameters
    ----------
    method : str
        "standard" or "zippered".
    dt : float
        The sample time.
    n_period : int
        N, the period in samples.
    periods : int
        K, the number of recorded periods.
    n_pre : int
        N_r, the pre-experiment in samples.
    channel_names : tuple of str
        Names of the channels.
    bins : list of list of int
        The excited bins of each channel.
    amplitudes : list of list of float
        The amplitude of each bin of each channel.
    phases : list of list of float
        The phase of each bin of each channel.
    Q : FloatArray
        (n_inputs, n_experiments) float, the experiment matrix.
    q_kind : str
        The kind of Q, as stored.
    null_bins : list of int
        The null bins.
    peak_factor : tuple of float
        The peak factor of each channel, as stored.
    u_max : tuple of float
        The amplitude bound of each channel, as stored.

    Returns
    -------
    ExcitationDesign
        The design with the stored amplitudes, phases and Q.

    Raises
    ------
    DesignError
        If the bins or phases fail :func:`make_design`'s checks or Q is not valid for the
        method.
    """
    d = make_design(
        method=method,
        dt=dt,
        n_period=n_period,
        periods=periods,
        n_pre=n_pre,
        bins=bins,
        amplitude=[max(a) if a else 1.0 for a in amplitudes],
        null_bins=null_bins,
        channel_names=channel_names,
        phases=phases,
    )
    Q = np.asarray(Q, dtype=float)
    s = np.linalg.svd(Q, compute_uv=False)
    if method == "zippered":
        if Q.shape[1] != 1 or not np.all(Q == 1.0):
            raise DesignError("a zippered design has one experiment: Q must be a column of ones")
    elif s[-1] <= 1e-12 * s[0]:
        # fewer experiments than inputs is a partial design: a record of the first m
        # experiments, which only an estimate through the controller can use
        raise DesignError("Q is singular: its experiments are not independent")
    return ExcitationDesign(
        method=method,
        dt=dt,
        n_period=n_period,
        periods=periods,
        n_pre=n_pre,
        channel_names=d.channel_names,
        bins=d.bins,
        amplitudes=tuple(tuple(a) for a in amplitudes),
        phases=tuple(tuple(ph) for ph in phases),
        Q=Q,
        q_kind=q_kind,
        cond_Q=float(s[0] / s[-1]),
        null_bins=tuple(null_bins),
        peak_factor=peak_factor,
        u_max=u_max,
    )
