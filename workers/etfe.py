"""MIMO empirical transfer function estimate of T(P, C) from test data (Park §4.2.4).

Data layout (one test record): ``injected`` w = [r; d] and ``measured``
z = [y; u], arrays of shape (n_experiments, K·N, channels), recorded from
t = 0 after a pre-experiment of N_r samples.

* Standard design (Park Thm 4.2.2): at each excited bin l the matrix DFTs
  𝕐 = [Y_1 … Y_q], 𝕌 = [U_1 … U_q] give T̂ = 𝕐 𝕌⁻¹ (Park (4.18)); with more
  experiments than inputs the pseudo-inverse is used.  The DFTs are averaged
  over the K periods (Steinert (3.18)); the ratio of the averages equals the
  ETFE of the whole K·N record, so Park's bound with N → K·N applies.
* Zippered design (Regan §2.1): one experiment; at a bin of channel j only
  column j of T is seen: T̂[:, j] = Z / W_j.

DFTs use Park's normalization 1/√N (Park (4.3)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .excitation import ExcitationDesign

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]


class EstimationError(ValueError):
    """The data cannot give an estimate (shapes, singular input DFT …)."""


@dataclass(frozen=True)
class Etfe:
    """T̂ at the excited bins of one period.

    ``T``: (n_bins, n_out, n_in).  Standard design: the full matrix at each
    bin.  Zippered: ``column[k]`` says which column bin k measures; only that
    column of ``T[k]`` is filled (the rest is 0).
    ``s_min_U``: σ_min(𝕌^l) of the K·N-record DFT (standard), or |W_j^l|
    (zippered) — the divisor in Park (4.19).
    ``T_periods``: per-period estimates (K, n_bins, n_out, n_in), for scatter.
    """

    method: str
    bins: IntArray
    omega: FloatArray
    T: ComplexArray
    s_min_U: FloatArray
    s_max_U: FloatArray
    column: IntArray | None
    T_periods: ComplexArray
    n_period: int
    periods: int
    n_pre: int
    dt: float
    n_record: int
    n_experiments: int = 1

    @property
    def theta(self) -> FloatArray:
        """Bin frequencies in rad/sample, θ = 2π l / N."""
        return np.asarray(2 * np.pi * self.bins / self.n_period, dtype=float)


def period_dfts(x: FloatArray, n_period: int, periods: int) -> ComplexArray:
    """Per-period DFTs with 1/√N: shape (n_exp, K, N//2 + 1, channels).

    Parameters
    ----------
    x : FloatArray
        (n_exp, K·N, channels) float, a record of K periods of N samples.
    n_period : int
        N, the period length in samples.
    periods : int
        K, the number of periods.

    Returns
    -------
    ComplexArray
        (n_exp, K, N//2 + 1, channels) complex, the DFT of each period (Park (4.3)).

    Raises
    ------
    EstimationError
        If the record length is not K·N.
    """
    n_exp, L, ch = x.shape
    if L != n_period * periods:
        raise EstimationError(
            f"record has {L} samples, the design needs K·N = "
            f"{periods}·{n_period} = {n_period * periods}"
        )
    xr = x.reshape(n_exp, periods, n_period, ch)
    return np.asarray(np.fft.rfft(xr, axis=2) / np.sqrt(n_period), dtype=np.complex128)


def estimate(injected: FloatArray, measured: FloatArray, design: ExcitationDesign) -> Etfe:
    """MIMO ETFE at the design's excited bins, averaged over periods (Park (4.18)).

    Parameters
    ----------
    injected : FloatArray
        (n_experiments, K·N, n_in) float, the injected signals w = [r; d].
    measured : FloatArray
        (n_experiments, K·N, n_out) float, the measured signals z = [y; u].
    design : ExcitationDesign
        The design the record was taken with (standard or zippered).

    Returns
    -------
    Etfe
        T̂ at the excited bins (n_bins, n_out, n_in), with σ_min and σ̄ of the input DFT and
        the per-period estimates.

    Raises
    ------
    EstimationError
        If the shapes do not match the design, the input DFT matrix 𝕌 is singular at an
        excited bin (standard), an excited bin carries no input energy (zippered), or the
        design method is unknown.
    """
    w = np.asarray(injected, dtype=float)
    z = np.asarray(measured, dtype=float)
    if w.ndim != 3 or z.ndim != 3 or w.shape[:2] != z.shape[:2]:
        raise EstimationError(
            f"injected {w.shape} and measured {z.shape} must be "
            "(experiments, samples, channels) with equal leading sizes"
        )
    if w.shape[2] != design.n_inputs:
        raise EstimationError(f"{w.shape[2]} injected channels, design has {design.n_inputs}")
    if w.shape[0] != design.n_experiments:
        raise EstimationError(f"{w.shape[0]} experiments, design has {design.n_experiments}")
    N, K = design.n_period, design.periods
    Wf = period_dfts(w, N, K)  # (e, K, F, nin)
    Zf = period_dfts(z, N, K)
    if design.method == "standard":
        bins = np.asarray(design.bins[0], dtype=np.int64)
        Wb = Wf[:, :, bins, :]  # (e, K, nb, nin)
        Zb = Zf[:, :, bins, :]
        Um = np.transpose(Wb.mean(axis=1), (1, 2, 0))  # (nb, nin, e)
        Ym_per = np.transpose(Zb, (1, 2, 3, 0))  # (K, nb, nout, e)
        s = np.linalg.svd(Um, compute_uv=False)
        if np.any(s[:, -1] <= 1e-12 * s[:, 0]):
            raise EstimationError("the input DFT matrix 𝕌 is singular at an excited bin")
        # square 𝕌 (q = n_inputs experiments): a plain inverse; more experiments: pinv
        Upinv = np.linalg.inv(Um) if Um.shape[1] == Um.shape[2] else np.linalg.pinv(Um)
        T_per = Ym_per @ Upinv[None]
        T = T_per.mean(axis=0)
        # σ(𝕌) of the K·N-record DFT = √K × per-period (Park (4.15) with N → K·N)
        smin = s[:, -1] * np.sqrt(K)
        smax = s[:, 0] * np.sqrt(K)
        column = None
    elif design.method == "zippered":
        if design.n_experiments != 1:
            raise EstimationError("zippered design has one experiment")
        bl: list[int] = []
        cl: list[int] = []
        for j, bs in enumerate(design.bins):
            bl.extend(bs)
            cl.extend([j] * len(bs))
        order = np.argsort(bl)
        bins = np.asarray(bl, dtype=np.int64)[order]
        col = np.asarray(cl, dtype=np.int64)[order]
        Wj = Wf[0][:, bins, col]  # (K, nb)
        Zb = Zf[0][:, bins, :]  # (K, nb, nout)
        Wm = Wj.mean(axis=0)
        if np.any(np.abs(Wm) <= 1e-12 * np.max(np.abs(Wm))):
            raise EstimationError("an excited bin has no energy in the injected signal")
        colest = Zb / Wm[None, :, None]  # (K, nb, nout)
        nout, nin = z.shape[2], w.shape[2]
        T_per = np.zeros((K, len(bins), nout, nin), dtype=np.complex128)
        T_per[:, np.arange(len(bins)), :, col] = np.transpose(colest, (1, 0, 2))
        T = T_per.mean(axis=0)
        smin = np.abs(Wm) * np.sqrt(K)
        smax = smin.copy()
        column = col
    else:
        raise EstimationError(f"unknown design method {design.method!r}")
    omega = design.omega(bins)
    return Etfe(
        design.method,
        bins,
        omega,
        np.asarray(T, dtype=np.complex128),
        np.asarray(smin, dtype=float),
        np.asarray(smax, dtype=float),
        column,
        np.asarray(T_per, dtype=np.complex128),
        N,
        K,
        design.n_pre,
        design.dt,
        N * K,
        design.n_experiments,
    )


def naive_etfe(
    injected: FloatArray, measured: FloatArray, design: ExcitationDesign
) -> ComplexArray:
    """Reference: Park (4.18) with one explicit DFT sum per bin (standard design only).

    Slow on purpose (the benchmark's baseline); same result as :func:`estimate`.

    Parameters
    ----------
    injected : FloatArray
        (n_experiments, K·N, n_in) float, the injected signals w = [r; d].
    measured : FloatArray
        (n_experiments, K·N, n_out) float, the measured signals z = [y; u].
    design : ExcitationDesign
        A standard design.

    Returns
    -------
    ComplexArray
        (n_bins, n_out, n_in) complex, T̂ at the design's excited bins.
    """
    w = np.asarray(injected, dtype=float)
    z = np.asarray(measured, dtype=float)
    L = w.shape[1]
    t = np.arange(L)
    out = []
    for b in design.bins[0]:
        e = np.exp(-2j * np.pi * b * design.periods * t / L) / np.sqrt(L)
        U = (w.transpose(0, 2, 1) @ e).T  # (nin, e)
        Y = (z.transpose(0, 2, 1) @ e).T
        out.append(Y @ np.linalg.pinv(U))
    return np.asarray(out, dtype=np.complex128)


def sigma_max_bins(T: ComplexArray | FloatArray) -> FloatArray:
    """σ̄ of each matrix in a stack (n, a, b): √λ_max of the smaller Gram matrix.

    The largest eigenvalue of TᴴT is perturbed by at most a few ulps of ‖T‖² (Weyl), so
    √λ_max has a relative error of a few ulps: well inside the bounds' rounding allowance.
    It is about 1.5× faster than a batched SVD for the small matrices here.

    Parameters
    ----------
    T : ComplexArray or FloatArray
        (n, a, b), a stack of matrices (a non-finite matrix falls back to the SVD).

    Returns
    -------
    FloatArray
        (n,) float, σ̄ of each matrix.
    """
    T = np.asarray(T, dtype=np.complex128)
    if T.shape[0] == 0:
        return np.zeros(0)
    scale = np.max(np.abs(T), axis=(1, 2))
    if not np.all(np.isfinite(scale)):  # a diverged record: let the SVD say what it can
        return np.asarray(np.linalg.svd(T, compute_uv=False)[:, 0], dtype=float)
    scale = np.where(scale > 0, scale, 1.0)  # scaled to max |T_ij| = 1: no overflow in TᴴT
    Ts = T / scale[:, None, None]
    Th = np.conj(np.swapaxes(Ts, 1, 2))
    gram = Th @ Ts if T.shape[2] <= T.shape[1] else Ts @ Th
    lam = np.maximum(np.linalg.eigvalsh(gram)[:, -1], 0.0)
    return np.asarray(scale * np.sqrt(lam), dtype=float)
