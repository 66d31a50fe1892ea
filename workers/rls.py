"""Recursive least squares with a covariance estimate for colored noise, Holzel & Morelli
(../shared/seeds/001_e87017a9656f8ddd.txt, §III–IV, eqs. (5)–(13)).

The linear model is z(t) = θ x(t) + v(t) with a known regressor x(t) ∈ ℝᵖ, a scalar
measurement z(t), the unknown row θ ∈ ℝ¹ˣᵖ and a stationary zero-mean colored noise v.
After n samples the least-squares estimate and its covariance are

    θ̂_n = Z_n X_nᵀ Γ_n,   Γ_n = (X_n X_nᵀ)⁻¹,
    P̂(θ̂_n) ≈ Γ_n [Σ_{i=0}^{s} R̂_n(iΔ) Λ_n(i)] Γ_n                              (8)

with the noise autocorrelation approximated by its first s + 1 lags, R̂_n(iΔ) = (1/n)
Σ_j v̂(t_j) v̂(t_{j+i}) from the residuals v̂ = z − θ̂_n x, and Λ_n(i) the lagged regressor
sums of (9).  :class:`RecursiveLS` updates all of it per sample: the gain (6), the estimate
(5), Γ (7), Λ (9) and the residual sums A, B, C of (10)–(13), so that R̂ and P̂ are exact
functions of the running sums (no pass over old data).  A measurement with several channels
(the y and u of a loop) is one ``RecursiveLS`` per channel on the same regressors.

The recursion needs Γ_n, so it starts once X_n X_nᵀ is invertible: the first samples are
accumulated and solved directly once well conditioned (``cond < 1e6``: an error made at the
start would persist in the recursion), then every further sample is the recursion.  The
estimates therefore equal the batch least-squares ones on the same samples to rounding
(tests/workers/test_rls.py), with no prior.

Bound kind: statistical (an estimated covariance under the noise model), never
deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lti import FloatArray

MAX_START_CONDITION = 1e6  # X Xᵀ is inverted at the start only once this well conditioned
NOT_STARTED = (
    f"not enough samples yet: X Xᵀ is still singular or ill-conditioned "
    f"(cond ≥ {MAX_START_CONDITION:g})"
)


@dataclass(frozen=True)
class LSEstimate:
    """θ̂ (p,), its estimated covariance P̂ (p, p) from eq. (8), the residual
    autocorrelation R̂(iΔ), i = 0 … s (eq. (10)), and the number of samples n."""

    theta: FloatArray
    covariance: FloatArray
    autocorrelation: FloatArray
    n: int


class RecursiveLS:
    """Holzel–Morelli recursive least squares (module docstring) on ``channels``
    measurement channels that share the regressors: Γ, Λ and the C sums are common, each
    channel has its θ̂ and its A, B sums (its own noise autocorrelation).

    Parameters
    ----------
    p : int
        The number of regressors.
    s : int
        Noise autocorrelation lags kept beyond lag 0 (the paper's s; 0: white noise).
    channels : int
        Measurement channels (default 1).
    """

    def __init__(self, p: int, s: int, channels: int = 1) -> None:
        if p < 1 or s < 0 or channels < 1:
            raise ValueError(
                f"need p ≥ 1, s ≥ 0 and channels ≥ 1, got p = {p}, s = {s}, channels = {channels}"
            )
        self.p, self.s, self.channels = p, s, channels
        self.n = 0
        self.theta: FloatArray | None = None  # θ̂_n (channels, p) once started
        self.gamma: FloatArray | None = None  # Γ_n once started
        self._xx = np.zeros((p, p))  # X Xᵀ until started
        self._zx = np.zeros((channels, p))  # Z Xᵀ until started
        self.lam = np.zeros((s + 1, p, p))  # Λ_n(i), eq. (9)
        self.a = np.zeros((s + 1, channels))  # A_n(i), eq. (11)
        self.b = np.zeros((s + 1, channels, p))  # B_n(i) as rows acting on θ, eq. (12)
        self.c = np.zeros((s + 1, p, p))  # C_n(i) as a matrix: Σ x_j x_{j+i}ᵀ, eq. (13)
        # the last s samples, newest first (row 0): x (s, p) and z (s, channels); m valid
        self._px = np.zeros((s, p))
        self._pz = np.zeros((s, channels))
        self._m = 0

    @property
    def started(self) -> bool:
        return self.gamma is not None

    def update(self, x: FloatArray, z: float | FloatArray) -> None:
        """Add one sample: regressor ``x`` (p,) and the measurement of every channel ``z``
        (a number for one channel)."""
        x = np.asarray(x, dtype=float)
        zc = np.atleast_1d(np.asarray(z, dtype=float))
        if x.shape != (self.p,) or zc.shape != (self.channels,):
            raise ValueError(
                f"need x of shape ({self.p},) and {self.channels} measurements, got "
                f"{x.shape} and {zc.shape}"
            )
        self.n += 1
        # lagged sums (9), (11)–(13): pairs (t_{n+1−i}, t_{n+1}), i = 0 … s
        xx = np.outer(x, x)
        self.lam[0] += xx
        self.a[0] += zc * zc
        self.b[0] += 2.0 * zc[:, None] * x[None, :]  # the two cross terms coincide at lag 0
        self.c[0] += xx
        m = self._m
        if m:
            xo, zo = self._px[:m], self._pz[:m]  # lags 1 … m
            cross = xo[:, :, None] * x[None, None, :]  # x_j x_{j+i}ᵀ, j the older sample
            self.lam[1 : m + 1] += cross + cross.transpose(0, 2, 1)
            self.a[1 : m + 1] += zo * zc[None, :]
            # z_j θ x_{j+i} + z_{j+i} θ x_j = θ · (z_j x_{j+i} + z_{j+i} x_j), per channel
            self.b[1 : m + 1] += (
                zo[:, :, None] * x[None, None, :] + zc[None, :, None] * xo[:, None, :]
            )
            self.c[1 : m + 1] += cross  # (θ x_j)(θ x_{j+i}) = θ (x_j x_{j+i}ᵀ) θᵀ
        if self.s:
            self._px[1:] = self._px[:-1].copy()
            self._pz[1:] = self._pz[:-1].copy()
            self._px[0], self._pz[0] = x, zc
            self._m = min(m + 1, self.s)
        if self.gamma is None or self.theta is None:
            self._xx += xx
            self._zx += zc[:, None] * x[None, :]
            if self.n >= self.p and np.linalg.cond(self._xx) < MAX_START_CONDITION:
                inv = np.asarray(np.linalg.inv(self._xx), dtype=float)
                self.gamma = 0.5 * (inv + inv.T)
                self.theta = self._zx @ self.gamma
            return
        g = self.gamma
        gx = g @ x
        k = gx / (1.0 + x @ gx)  # eq. (6): k = xᵀΓ / (1 + xᵀΓx) (Γ symmetric)
        self.theta = self.theta + np.outer(zc - self.theta @ x, k)  # eq. (5)
        g = g - np.outer(gx, k)  # eq. (7): Γ (I − x k)
        self.gamma = 0.5 * (g + g.T)

    def update_many(self, X: FloatArray, z: FloatArray) -> None:
        """Add samples in order, one :meth:`update` each: rows of ``X`` (n, p) with
        measurements ``z`` (n,) or (n, channels)."""
        Z = np.asarray(z, dtype=float).reshape(len(X), self.channels)
        for xk, zk in zip(np.asarray(X, dtype=float), Z, strict=True):
            self.update(xk, zk)

    def update_block(self, X: FloatArray, z: FloatArray) -> None:
        """Add a block of samples in order, with the same result as :meth:`update_many`
        to rounding, in matrix products instead of one rank-one step per sample.

        The lagged sums (9), (11)–(13) of the block's pairs (t_j, t_{j+i}), i = 0 … s, are
        one product per lag over the block preceded by the last s samples (zeros before
        the first sample add nothing).  The estimate is the block form of (5)–(7):
        with S = I + X Γ Xᵀ, θ ← θ + (Zᵀ − θ Xᵀ) S⁻¹ X Γ and Γ ← Γ − (X Γ)ᵀ S⁻¹ X Γ
        (Woodbury: Γ⁻¹ grows by XᵀX, exactly what the per-sample steps add).  Before the
        start, the block's XᵀX and ZᵀX are accumulated and the start is tried once at its
        end (so it may come a few samples later than per sample; the estimate is the
        least-squares one either way).

        Parameters
        ----------
        X : FloatArray
            (n, p) regressors, in time order.
        z : FloatArray
            (n,) or (n, channels) measurements.
        """
        X = np.asarray(X, dtype=float)
        n = X.shape[0] if X.ndim == 2 else -1
        if X.ndim != 2 or X.shape[1] != self.p or np.asarray(z).size != n * self.channels:
            raise ValueError(
                f"need X of shape (n, {self.p}) and n × {self.channels} measurements, got "
                f"{X.shape} and {np.shape(z)}"
            )
        if n == 0:
            return
        Z = np.asarray(z, dtype=float).reshape(n, self.channels)
        s = self.s
        # [the last s samples, oldest first; the block]: row s + b is the block's sample b
        Ex = np.concatenate([self._px[::-1], X])
        Ez = np.concatenate([self._pz[::-1], Z])
        xx = X.T @ X
        self.lam[0] += xx
        self.c[0] += xx
        self.a[0] += np.sum(Z * Z, axis=0)
        self.b[0] += 2.0 * Z.T @ X
        for i in range(1, s + 1):
            Xo, Zo = Ex[s - i : s - i + n], Ez[s - i : s - i + n]  # each sample's i-th older
            cross = Xo.T @ X  # Σ x_j x_{j+i}ᵀ, j the older sample
            self.lam[i] += cross + cross.T
            self.c[i] += cross
            self.a[i] += np.sum(Zo * Z, axis=0)
            self.b[i] += Zo.T @ X + Z.T @ Xo
        if s:
            self._px = Ex[-s:][::-1].copy()
            self._pz = Ez[-s:][::-1].copy()
            self._m = min(self._m + n, s)
        self.n += n
        if self.gamma is None or self.theta is None:
            self._xx += xx
            self._zx += Z.T @ X
            if self.n >= self.p and np.linalg.cond(self._xx) < MAX_START_CONDITION:
                inv = np.asarray(np.linalg.inv(self._xx), dtype=float)
                self.gamma = 0.5 * (inv + inv.T)
                self.theta = self._zx @ self.gamma
            return
        XG = X @ self.gamma  # (n, p)
        S = np.eye(n) + XG @ X.T
        K = np.linalg.solve(S, XG)  # S⁻¹ X Γ
        self.theta = self.theta + (Z.T - self.theta @ X.T) @ K
        g = self.gamma - XG.T @ K
        self.gamma = 0.5 * (g + g.T)

    def autocorrelation(self, channel: int = 0) -> FloatArray:
        """R̂_n(iΔ), i = 0 … s, of ``channel``'s residuals, eq. (10) (1/n normalization, as
        the paper defines it)."""
        if self.theta is None:
            raise ValueError(NOT_STARTED)
        th = self.theta[channel]
        quad = np.einsum("p,ipq,q->i", th, self.c, th)
        return np.asarray(
            (self.a[:, channel] - self.b[:, channel] @ th + quad) / self.n, dtype=float
        )

    def estimate(self, channel: int = 0) -> LSEstimate:
        """θ̂_n of ``channel`` and its estimated covariance, eq. (8)."""
        if self.theta is None or self.gamma is None:
            raise ValueError(NOT_STARTED)
        R = self.autocorrelation(channel)
        middle = np.tensordot(R, self.lam, axes=1)
        P = self.gamma @ middle @ self.gamma
        return LSEstimate(self.theta[channel].copy(), 0.5 * (P + P.T), R, self.n)


def batch_ls(X: FloatArray, z: FloatArray, s: int) -> LSEstimate:
    """The same estimate from all samples at once, by the definitions of §III: θ̂ = Z Xᵀ Γ,
    R̂(iΔ) = (1/n) Σ_j v̂_j v̂_{j+i}, P̂ = Γ [Σ_{|i|≤s} Σ_j x_j R̂(|i|) x_{j+i}ᵀ] Γ (the
    reference the recursion must equal).

    Parameters
    ----------
    X : FloatArray
        (n, p) regressors, one row per sample.
    z : FloatArray
        (n,) measurements.
    s : int
        Autocorrelation lags kept beyond lag 0.

    Returns
    -------
    LSEstimate
        θ̂, P̂, R̂ and n.
    """
    X = np.asarray(X, dtype=float)
    z = np.asarray(z, dtype=float)
    n = X.shape[0]
    gamma = np.linalg.inv(X.T @ X)
    theta = np.linalg.solve(X.T @ X, X.T @ z)
    v = z - X @ theta
    R = np.array([v[: n - i] @ v[i:] / n for i in range(s + 1)])
    middle = R[0] * (X.T @ X)
    for i in range(1, s + 1):
        lag = X[i:].T @ X[: n - i]
        middle += R[i] * (lag + lag.T)
    P = gamma @ middle @ gamma
    return LSEstimate(np.asarray(theta, dtype=float), 0.5 * (P + P.T), R, n)
