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
* Through the known controller (:func:`estimate_through_controller`): T = X·[C, I] with
  X = T·[0; I] (Park (2.4)), and every experiment measures X at v = C·r + d, so any m
  experiments (m plant inputs) whose 𝕍 = C·𝕌_r + 𝕌_d is invertible give T̂ = 𝕐𝕍⁻¹·[C, I].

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
    ``through_controller``: T̂ = X̂·[C, I] (:func:`estimate_through_controller`); its
    ``s_min_U`` is then σ_min(𝕍)/σ̄([C, I]), the divisor of the same error bound, and
    ``controller_residual`` is σ̄(𝕌_u − C(𝕌_r − 𝕐_y) − 𝕌_d) at each bin (K·N-record DFT).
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
    through_controller: bool = False
    controller_residual: FloatArray | None = None
    controller_gain: FloatArray | None = None  # σ̄([C, I]) at each bin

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
        if Um.shape[2] < Um.shape[1]:
            raise EstimationError(
                f"{Um.shape[2]} experiments for {Um.shape[1]} injected channels: the input "
                "DFT matrix 𝕌 is not invertible (a partial record is estimated only through "
                "the controller, estimate_through_controller)"
            )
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


def estimate_through_controller(
    injected: FloatArray,
    measured: FloatArray,
    design: ExcitationDesign,
    controller_bins: ComplexArray,
) -> Etfe:
    """T̂ = X̂·[C, I] at a standard design's bins from m or more of its experiments.

    With u = C(r − y) + d (docs/design.md §1), [y; u] = X·(C·r + d) for X = [P; I](I + CP)⁻¹
    = T·[0; I], so T = X·[C, I] (Park (2.4)).  At bin l the experiments' input DFTs give
    𝕍 = C(e^{jθ_l})·𝕌_r + 𝕌_d (m × q) and 𝕐 = X·𝕍 + 𝔼, 𝔼 the noise and transient DFTs of
    Park (4.19); with 𝕍 of full row rank, X̂ = 𝕐𝕍⁺ and

        T̂ − T = 𝔼·𝕍⁺·[C, I],   σ̄(T̂ − T) ≤ σ̄(𝔼)·σ̄([C, I]) / σ_min(𝕍),

    so Park's bound holds with σ_min(𝕌) replaced by σ_min(𝕍)/σ̄([C, I]) (``s_min_U``).
    It needs only m experiments of the p + m a standard design runs, and holds only if the
    rig ran exactly this C: ``controller_residual`` (what u − C(r − y) − d leaves at the
    bins, noise and transient only when it did) lets the caller check that.

    Parameters
    ----------
    injected : FloatArray
        (q, K·N, p + m) float, the injected signals w = [r; d] of q ≥ m experiments.
    measured : FloatArray
        (q, K·N, p + m) float, the measured signals z = [y; u].
    design : ExcitationDesign
        The standard design the record was taken with (its Q has the q recorded columns).
    controller_bins : ComplexArray
        (n_bins, m, p) complex, C(e^{jθ_l}) at the design's bins (``design.bins[0]``) on
        the record's sample time.

    Returns
    -------
    Etfe
        T̂ at the bins with ``through_controller`` set, the divisor σ_min(𝕍)/σ̄([C, I])
        (of the K·N-record DFT) and the controller residual.

    Raises
    ------
    EstimationError
        If the design is not a standard one, the shapes do not match, or 𝕍 is singular at
        an excited bin (fewer than m experiments, or C cancels the injection there).
    """
    w = np.asarray(injected, dtype=float)
    z = np.asarray(measured, dtype=float)
    if design.method != "standard":
        raise EstimationError("an estimate through the controller needs a standard design")
    if w.ndim != 3 or w.shape != z.shape or w.shape[2] != design.n_inputs:
        raise EstimationError(
            f"injected {w.shape} and measured {z.shape} must be (experiments, samples, "
            f"{design.n_inputs})"
        )
    if w.shape[0] != design.n_experiments:
        raise EstimationError(f"{w.shape[0]} experiments, design has {design.n_experiments}")
    bins = np.asarray(design.bins[0], dtype=np.int64)
    Cb = np.asarray(controller_bins, dtype=np.complex128)
    nb, n_in = bins.size, design.n_inputs
    if Cb.ndim != 3 or Cb.shape[0] != nb or Cb.shape[1] + Cb.shape[2] != n_in:
        raise EstimationError(
            f"controller response {Cb.shape} must be (bins, m, p) = ({nb}, m, p), p + m = {n_in}"
        )
    m, p = Cb.shape[1], Cb.shape[2]
    N, K = design.n_period, design.periods
    Wb = period_dfts(w, N, K)[:, :, bins, :]  # (q, K, nb, p + m)
    Zb = period_dfts(z, N, K)[:, :, bins, :]
    Um = np.transpose(Wb.mean(axis=1), (1, 2, 0))  # (nb, p + m, q)
    Zm = np.transpose(Zb.mean(axis=1), (1, 2, 0))
    Vm = Cb @ Um[:, :p, :] + Um[:, p:, :]  # (nb, m, q)
    s = np.linalg.svd(Vm, compute_uv=False)
    if Vm.shape[2] < m or np.any(s[:, -1] <= 1e-12 * s[:, 0]):
        raise EstimationError(
            f"𝕍 = C·𝕌_r + 𝕌_d is singular at an excited bin: {Vm.shape[2]} experiments "
            f"cannot separate the {m} plant inputs there"
        )
    Vpinv = np.linalg.inv(Vm) if Vm.shape[1] == Vm.shape[2] else np.linalg.pinv(Vm)
    G = np.concatenate([Cb, np.broadcast_to(np.eye(m), (nb, m, m))], axis=2)  # [C, I]
    Y_per = np.transpose(Zb, (1, 2, 3, 0))  # (K, nb, p + m, q)
    T_per = (Y_per @ Vpinv[None]) @ G[None]
    T = T_per.mean(axis=0)
    g = sigma_max_bins(G)
    # the K·N-record DFT is √K × the period average (Park (4.15) with N → K·N)
    resid = Zm[:, p:, :] - Cb @ (Um[:, :p, :] - Zm[:, :p, :]) - Um[:, p:, :]
    return Etfe(
        "standard",
        bins,
        design.omega(bins),
        np.asarray(T, dtype=np.complex128),
        np.asarray(s[:, -1] * np.sqrt(K) / g, dtype=float),
        np.asarray(s[:, 0] * np.sqrt(K), dtype=float),
        None,
        np.asarray(T_per, dtype=np.complex128),
        N,
        K,
        design.n_pre,
        design.dt,
        N * K,
        design.n_experiments,
        through_controller=True,
        controller_residual=np.asarray(sigma_max_bins(resid) * np.sqrt(K), dtype=float),
        controller_gain=np.asarray(g, dtype=float),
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
