"""Guaranteed bounds on σ̄(T(e^{jθ})) between DFT bins by periodic interpolation.

Park's between-bin term (Prop. 4.2.1, Cor. 4.2.1) is a Lipschitz bound, Λ = M̃ρ̃/(1 − ρ̃)²
(Park (4.20)); for ρ̃ near 1 it exceeds ‖T‖∞ itself and data certify nothing.  This module
gives a second bound that is valid under the same priors and is usually far tighter.  The
derivation, step by step, is in docs/estimation.md ("Between the bins"); in short:

1. **Aliasing.**  Let H(n) be the impulse response of the tested discrete loop with
   σ̄(H(n)) ≤ M̃ρ̃ⁿ, and h̃(k) = Σ_{m≥0} H(k + mN), 0 ≤ k < N, its N-periodic aliasing.
   The DFT of h̃ is G exactly at the bins θ_l = 2πl/N, and for every θ

       G(e^{jθ}) = P(θ) + E(θ),   P(θ) = Σ_{k<N} h̃(k) e^{−jθk},   σ̄(E(θ)) ≤ 2M̃ρ̃ᴺ/(1 − ρ̃)

   (the tail Σ_{n≥N} and the aliasing Σ_{k<N} Σ_{m≥1}, each at most M̃ρ̃ᴺ/(1 − ρ̃)).
2. **Interpolation of estimated bins.**  P(θ) = (1/N) Σ_l G_l D(θ − θ_l) with the one-sided
   Dirichlet kernel D(x) = Σ_{k<N} e^{−jxk}, |D(x)| = |sin(Nx/2)/sin(x/2)|.  With estimated
   bins Ĝ_l = G_l + Δ_l, σ̄(Δ_l) ≤ r_l (Park (4.19) at excited bins), the interpolant P̂ of Ĝ
   satisfies σ̄(P̂(θ) − P(θ)) ≤ L(θ) = (1/N) Σ_l r_l |D(θ − θ_l)|, a weighted Lebesgue
   function, bounded on each cell of a fine grid by one FFT convolution with
   |D(x)|/N ≤ min(1, 1/(N|sin(x/2)|)).
   2b. *Noise under an amplitude prior.*  If |v_i(t)| ≤ v on every measured channel, the
   noise part Σ_l V_l 𝕌_l⁻¹ D(θ − θ_l)/N is, for any unit x and channel c, a sum over the
   samples of v(t) against an exponential sum z whose ℓ2 norm is fixed by Parseval and
   Σ_l |D(θ − θ_l)|² = N²; with ‖z‖₁ ≤ √(KN)‖z‖₂ this gives, at every θ,
   σ̄ ≤ v·√(channels·experiments·K·N)/min_l σ_min(𝕌_l) — the single-bin noise bound,
   without the Lebesgue factor ≈ (2/π)ln N.
3. **Between grid points.**  f(θ) = σ̄(P̂(θ)) is sampled on a grid of spacing h = 2π/(N·R)
   (one zero-padded FFT).  For unit u, v the scalar g = Re uᴴP̂v has |g''| ≤ C₂, so on a
   cell [a, b] f ≤ max(f(a), f(b)) + C₂h²/8 (g lies below its chord plus C₂(x − a)(b − x)/2;
   take u, v that attain f at the point).  C₂ is the smaller of Bernstein's bound
   ((N − 1)/2)²·sup f for the phase-centred polynomial e^{jθ(N−1)/2}P̂(θ) (a trigonometric
   polynomial of half-integer degree (N − 1)/2, same σ̄) and Σ_k k²‖h̃̂(k)‖_F; sup f itself is
   bounded by max_grid f/(1 − ((N − 1)/2)²h²/8).  A grid maximum is never taken as the sup.
4. **Bins that were not measured** (DC, Nyquist, bins outside the design's band) get an
   estimate with a guaranteed radius too, the smallest of:
   * the nearest measured bin: r = r_k + Λ·|θ_l − θ_k| (G is Λ-Lipschitz in σ̄, Park (4.20));
   * zero: r = M̃/(1 − ρ̃) ≥ σ̄(G) everywhere;
   * the tail of the aliased response (few missing bins): h̃(k) is small for large k,
     σ̄(h̃(k)) ≤ τ_k = M̃ρ̃ᵏ/(1 − ρ̃ᴺ), so the missing values X_u are the least-squares
     solution of h̃(k) ≈ 0 on the last L samples.  With W = pinv(A), A_{ku} = e^{jθ_u k}/N,
     X̂_u − X_u = −Σ_k W_{uk}(ĉ_k − c_k) − Σ_k W_{uk} h̃(k), hence
     r_u = Σ_{l measured} r_l |(1/N)Σ_k W_{uk} e^{jθ_l k}| + Σ_k |W_{uk}| τ_k.

Everything assumes what Park's bound assumes: the tested loop is stable and the priors hold;
periodic steady state is reached up to the transient that Park (4.19) already bounds.

Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]

# Relative allowance for rounding in the FFTs and σ̄ (a few hundred ulps of the sizes involved).
ROUNDING_RTOL = 1e-11
# Missing bins estimated from the tail of h̃ only while they are few (cost |U|·N log N).
MAX_TAIL_UNKNOWNS = 64
DEFAULT_OVERSAMPLE = 4
TWO_PI = 2 * math.pi


@dataclass(frozen=True)
class FilledBins:
    """Bin values on the whole circle l = 0 … N − 1 with guaranteed radii.

    ``G[l]`` estimates G(e^{j2πl/N}); σ̄(G[l] − G_true) ≤ ``radius[l]``.  ``method[l]``:
    0 measured, 1 nearest measured bin + Lipschitz, 2 zero + cap, 3 tail least squares.
    """

    G: ComplexArray  # (N, p, m), conjugate-symmetric
    radius: FloatArray  # (N,)
    method: NDArray[np.int8]
    # the noise part of each measured bin's radius (0 elsewhere), and the bound on its
    # interpolation at every θ under an amplitude prior (step 2b; inf without one)
    noise_part: FloatArray | None = None
    noise_uniform: float = math.inf


FILL_NAMES = {0: "measured", 1: "lipschitz", 2: "cap", 3: "tail"}


@dataclass(frozen=True)
class PeriodicEnvelope:
    """Upper bounds on σ̄(T) over any set of cells of a fine grid on [0, π].

    Cell j is [θ_j, θ_{j+1}], θ_j = j·h, h = 2π/(N·R), j = 0 … N·R/2 − 1, and

        sup_{cell j} σ̄(T) ≤ max(f̄_j, f̄_{j+1}) + curvature + lebesgue[j] + alias,

    f̄ an upper bound on f = σ̄(P̂) at the grid points: the Frobenius norm until the exact σ̄
    is needed (computed lazily, only for cells that could hold a maximum; the bound is the
    same as with every σ̄ computed).  ``h_tilde`` and ``radius`` allow exact evaluation at
    any point (:meth:`lower_at`).
    """

    n_period: int
    oversample: int
    alias: float  # 2M̃ρ̃ᴺ/(1 − ρ̃), step 1
    curvature: float  # C₂h²/8, step 3
    lebesgue: FloatArray  # (cells,) bound on L(θ) over each cell, step 2
    P_grid: ComplexArray  # (p·m, cells + 1) P̂ at the grid points, flattened
    shape: tuple[int, int]  # (p, m)
    f_fro: FloatArray  # (cells + 1,) ‖P̂‖_F ≥ σ̄(P̂) at the grid points
    f_exact: FloatArray  # (cells + 1,) σ̄(P̂) where computed, else NaN (a cache)
    h_tilde: FloatArray  # (p·m, N) coefficients of P̂, flattened
    radius: FloatArray  # (N,) bin radii r_l
    radius_rest: FloatArray  # (N,) the radii without their noise part (step 2b)
    noise_uniform: float  # bound on the interpolated noise part (inf: no amplitude prior)
    fill: NDArray[np.int8]

    @property
    def step(self) -> float:
        return TWO_PI / (self.n_period * self.oversample)

    @property
    def n_cells(self) -> int:
        return int(self.lebesgue.size)

    def _slack(self) -> float:
        return ROUNDING_RTOL * (float(np.max(self.f_fro)) + 1.0) * math.sqrt(self.n_period)

    def _exact(self, idx: IntArray) -> None:
        todo = idx[np.isnan(self.f_exact[idx])]
        if todo.size:
            mats = self.P_grid[:, todo].T.reshape(todo.size, *self.shape)
            self.f_exact[todo] = np.linalg.svd(mats, compute_uv=False)[:, 0]

    def _cells(self, lo: int, hi: int) -> FloatArray:
        f = (
            np.where(
                np.isnan(self.f_exact[lo : hi + 1]),
                self.f_fro[lo : hi + 1],
                self.f_exact[lo : hi + 1],
            )
            + self._slack()
        )
        return np.asarray(
            np.maximum(f[:-1], f[1:]) + self.curvature + self.lebesgue[lo:hi] + self.alias,
            dtype=float,
        )

    def sup_cells(self, lo: int, hi: int) -> float:
        """≥ sup of σ̄(T) over cells lo … hi − 1.

        The exact σ̄(P̂) is computed (and cached) only at the grid points of cells that could
        still hold the maximum.

        Parameters
        ----------
        lo, hi : int
            The cell range [lo, hi), clipped to the cells of the grid.

        Returns
        -------
        float
            An upper bound of sup σ̄(T(e^{jθ})) over the cells, ``-inf`` for an empty range.
        """
        lo, hi = max(lo, 0), min(hi, self.n_cells)
        if hi <= lo:
            return -math.inf
        while True:
            cu = self._cells(lo, hi)
            known = ~np.isnan(self.f_exact[lo:hi]) & ~np.isnan(self.f_exact[lo + 1 : hi + 1])
            j = int(np.argmax(cu))
            if known[j]:
                return float(cu[j])
            # every cell that could still hold the maximum gets its exact σ̄ (in batches,
            # largest first); each pass makes at least the argmax cell known
            floor = float(np.max(cu[known])) if np.any(known) else -math.inf
            cand = np.flatnonzero((cu >= floor) & ~known)
            cand = cand[np.argsort(-cu[cand])][:4096] + lo
            self._exact(np.unique(np.concatenate([cand, cand + 1])))

    @property
    def sup(self) -> float:
        """≥ ‖T‖∞ (given the priors)."""
        return self.sup_cells(0, self.n_cells)

    def sup_over(self, intervals: list[tuple[float, float]]) -> float:
        """≥ sup of σ̄(T(e^{jθ})) over the union of θ-intervals in [0, π].

        Parameters
        ----------
        intervals : list of tuple of float
            The intervals (a, b) of θ = ω·dt in rad/sample, within [0, π].

        Returns
        -------
        float
            An upper bound of σ̄(T) over the cells that cover the intervals, ``-inf`` for none.
        """
        h = self.step
        best = -math.inf
        for a, b in intervals:
            lo = min(max(math.floor(a / h), 0), self.n_cells - 1)
            hi = min(max(math.ceil(b / h), lo + 1), self.n_cells)
            best = max(best, self.sup_cells(lo, hi))
        return best

    def max_lower(self) -> float:
        """≤ ‖T‖∞: the largest lower bound at the grid points where σ̄(P̂) is known exactly.

        Returns
        -------
        float
            max over those points of σ̄(P̂) − L − alias − rounding slack, L the smaller Lebesgue
            bound of the two cells at the point.
        """
        self.sup_cells(0, self.n_cells)  # makes the peak region exact
        L = np.minimum(
            np.concatenate([[math.inf], self.lebesgue]), np.concatenate([self.lebesgue, [math.inf]])
        )
        low = self.f_exact - self._slack() - L - self.alias
        return float(np.nanmax(low))

    def lower_at(self, theta: float) -> float:
        """≤ σ̄(T(e^{jθ})) at one point, by exact evaluation of P̂ and L there.

        Parameters
        ----------
        theta : float
            θ = ω·dt in rad/sample.

        Returns
        -------
        float
            σ̄(P̂(θ)) − L(θ) − alias − rounding slack.
        """
        N = self.n_period
        e = np.exp(-1j * theta * np.arange(N))
        P = (self.h_tilde @ e).reshape(self.shape)
        f = float(np.linalg.svd(P, compute_uv=False)[0])
        x = theta - TWO_PI * np.arange(N) / N
        d = _dirichlet_abs(x, N) / N
        L = min(
            float(np.sum(self.radius * d)), float(np.sum(self.radius_rest * d)) + self.noise_uniform
        ) * (1 + ROUNDING_RTOL * N)
        return f - L - self.alias - self._slack()


def _coefficients(G: ComplexArray) -> FloatArray:
    """h̃ = IDFT of conjugate-symmetric bins G (N, p, m), as a real (p·m, N) array."""
    N, p, m = G.shape
    flat = np.ascontiguousarray(G.reshape(N, p * m).T)
    return np.ascontiguousarray(np.fft.ifft(flat, axis=1).real)


def _column_norms(X: ComplexArray) -> FloatArray:
    """‖X[:, j]‖₂ of every column (the Frobenius norm of each flattened matrix)."""
    return np.asarray(
        np.sqrt(np.einsum("ij,ij->j", X.real, X.real) + np.einsum("ij,ij->j", X.imag, X.imag)),
        dtype=float,
    )


def _dirichlet_abs(x: FloatArray, N: int) -> FloatArray:
    """|D(x)| = |sin(Nx/2)/sin(x/2)| (N at multiples of 2π)."""
    s = np.sin(np.asarray(x, dtype=float) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.abs(np.sin(N * np.asarray(x, dtype=float) / 2) / s)
    return np.asarray(np.where(np.abs(s) < 1e-300, float(N), np.minimum(d, float(N))), dtype=float)


def _circular_distance(a: FloatArray, b: float) -> FloatArray:
    d = np.mod(np.abs(a - b), TWO_PI)
    return np.asarray(np.minimum(d, TWO_PI - d), dtype=float)


def fill_bins(
    bins: IntArray,
    T_hat: ComplexArray,
    eps: FloatArray,
    *,
    n_period: int,
    M: float,
    rho: float,
    noise_eps: FloatArray | None = None,
    noise_uniform: float = math.inf,
) -> FilledBins:
    """The whole circle of bin values from the measured bins (module docstring, step 4).

    ``bins``: measured bins in 1 … N/2 (no DC, not beyond Nyquist); ``T_hat[k]`` the full
    matrix at ``bins[k]`` with σ̄ error at most ``eps[k]``, of which ``noise_eps[k]`` is
    noise.  ``noise_uniform`` (an amplitude prior, step 2b): for any weights g_l,
    σ̄(Σ_l (noise error)_l g_l) ≤ noise_uniform·‖g‖₂ — used for the interpolation and for the
    tail estimate of missing bins.

    Parameters
    ----------
    bins : IntArray
        (n_bins,) int, the measured bins l, ascending, in 1 … N/2.
    T_hat : ComplexArray
        (n_bins, p, m) complex, the estimate T̂ at each measured bin.
    eps : FloatArray
        (n_bins,) float, the guaranteed σ̄ error of each T̂ (Park (4.19)).
    n_period : int
        N, the period in samples.
    M, rho : float
        The priors M̃, ρ̃ of σ̄(H(n)) ≤ M̃ρ̃ⁿ.
    noise_eps : FloatArray or None, optional
        (n_bins,) float, the noise part of ``eps`` (default ``None``).
    noise_uniform : float, optional
        The amplitude-prior bound above (default ``inf``: no amplitude prior).

    Returns
    -------
    FilledBins
        (N, p, m) conjugate-symmetric bin values with (N,) guaranteed radii and how each bin
        was filled.

    Raises
    ------
    ValueError
        If there is no measured bin or a bin lies outside 1 … N/2.
    """
    N = int(n_period)
    b = np.asarray(bins, dtype=np.int64)
    if b.size == 0:
        raise ValueError("no measured bins")
    if np.any(b < 1) or np.any(2 * b > N):
        raise ValueError("measured bins must lie in 1 … N/2")
    p, m = T_hat.shape[1:]
    G = np.zeros((N, p, m), dtype=np.complex128)
    r = np.full(N, math.inf)
    method = np.full(N, -1, dtype=np.int8)
    G[b] = T_hat
    r[b] = eps
    G[(N - b) % N] = np.conj(T_hat)
    r[(N - b) % N] = eps
    method[b] = 0
    method[(N - b) % N] = 0
    noise_part: FloatArray | None = None
    if noise_eps is not None and math.isfinite(noise_uniform):
        noise_part = np.zeros(N)
        noise_part[b] = noise_eps
        noise_part[(N - b) % N] = noise_eps
    else:
        noise_uniform = math.inf
    if 2 * b[-1] == N:  # a measured Nyquist bin: G is real there
        G[N // 2] = G[N // 2].real
    missing = np.flatnonzero(method < 0)
    if missing.size == 0:
        return FilledBins(G, r, method, noise_part, noise_uniform)
    lam = M * rho / (1 - rho) ** 2
    cap = M / (1 - rho)
    theta_all = TWO_PI * np.arange(N) / N
    measured = np.flatnonzero(method == 0)
    # nearest measured bin (the circle already holds the mirrored bins)
    for u in missing:
        d = _circular_distance(theta_all[measured], float(theta_all[u]))
        i = int(np.argmin(d))
        near = float(r[measured[i]] + lam * d[i])
        if near < cap:
            G[u], r[u], method[u] = G[measured[i]], near, 1
        else:
            G[u], r[u], method[u] = 0.0, cap, 2
    if missing.size <= MAX_TAIL_UNKNOWNS:
        _tail_fill(G, r, method, missing, measured, N, M, rho, noise_part, noise_uniform)
    # the truth is real at DC and Nyquist; Re(X) − G = Re(X − G) has σ̄ ≤ σ̄(X − G)
    G[0] = G[0].real
    if N % 2 == 0:
        G[N // 2] = G[N // 2].real
    return FilledBins(G, r, method, noise_part, noise_uniform)


def _tail_fill(
    G: ComplexArray,
    r: FloatArray,
    method: NDArray[np.int8],
    missing: IntArray,
    measured: IntArray,
    N: int,
    M: float,
    rho: float,
    noise_part: FloatArray | None,
    noise_uniform: float,
) -> None:
    """Least-squares values of the missing bins from h̃(k) ≈ 0 on a tail (step 4), in place
    wherever its radius beats the one already there.

    The noise part of X̂_u's error is Σ_l (noise)_l g_u(l), bounded by Σ_l r_l|g_u(l)| or,
    under an amplitude prior, by noise_uniform·‖g_u‖₂ with ‖g_u‖₂² = (1/N)Σ_k |W_uk|²
    (Parseval); the radius takes the smaller.
    """
    Gk = G.copy()
    Gk[missing] = 0.0
    c = _coefficients(Gk)  # ĉ_k = (1/N) Σ_{measured} Ĝ_l e^{jθ_l k}, (p·m, N), real
    p, m = G.shape[1:]
    k_all = np.arange(N)
    tau = M * rho ** k_all.astype(float) / (1 - rho**N)
    r_meas = np.zeros(N)
    r_meas[measured] = r[measured]
    theta_u = TWO_PI * missing / N
    best_r = r[missing].copy()
    best_X = G[missing].copy()
    improved = np.zeros(missing.size, dtype=bool)
    L = N // 2
    while L >= max(4 * missing.size, 16, N // 32):
        ks = np.arange(N - L, N)
        A = np.exp(1j * np.outer(ks, theta_u)) / N  # (L, |U|)
        W = np.linalg.pinv(A)  # (|U|, L)
        # X̂ = −W ĉ_S  (per matrix element)
        X = -(c[:, N - L :] @ W.T).T.reshape(missing.size, p, m)
        # Σ_l r_l |(1/N) Σ_k W_uk e^{jθ_l k}|: an N-point inverse DFT of W placed on S
        Wfull = np.zeros((missing.size, N), dtype=np.complex128)
        Wfull[:, ks] = W
        g = np.fft.ifft(Wfull, axis=1)  # (1/N) Σ_k W_uk e^{+j2πlk/N}
        tail_term = np.abs(W) @ tau[ks]
        rad = np.abs(g) @ r_meas + tail_term
        if noise_part is not None:
            g2 = np.sqrt(np.sum(np.abs(W) ** 2, axis=1) / N)
            rad = np.minimum(
                rad,
                np.abs(g) @ np.maximum(r_meas - noise_part, 0.0) + noise_uniform * g2 + tail_term,
            )
        rad = rad * (1 + ROUNDING_RTOL * N)
        better = rad < best_r
        best_r = np.where(better, rad, best_r)
        best_X[better] = X[better]
        improved |= better
        L //= 2
    G[missing] = best_X
    r[missing] = best_r
    method[missing[improved]] = 3


def periodic_envelope(
    filled: FilledBins, *, M: float, rho: float, oversample: int = DEFAULT_OVERSAMPLE
) -> PeriodicEnvelope:
    """Cell-wise upper bounds on σ̄(T) over [0, π] (module docstring, steps 1–3).

    With an amplitude prior (``filled.noise_part``) each cell takes min(Lebesgue sum of
    the radii, Lebesgue sum of the radii without their noise part + noise_uniform), the
    noise part of the interpolation being at most noise_uniform·(Σ_l |D|²/N²)^{1/2} ≤
    noise_uniform everywhere (step 2b).

    Raises ValueError when the bins are too large for the arithmetic (a diverged record).

    Parameters
    ----------
    filled : FilledBins
        The bins on the whole circle with their radii (:func:`fill_bins`).
    M, rho : float
        The priors M̃, ρ̃ of σ̄(H(n)) ≤ M̃ρ̃ⁿ.
    oversample : int, optional
        R, grid points per bin spacing, R ≥ 2 (default 4); the grid spacing is
        h = 2π/(N·R).

    Returns
    -------
    PeriodicEnvelope
        The N·R/2 cells on [0, π] with their Lebesgue, curvature and aliasing terms.

    Raises
    ------
    ValueError
        If ``oversample`` < 2, or the bin values or radii are non-finite or too large.
    """
    if oversample < 2:
        raise ValueError("oversample must be at least 2")
    G, r = filled.G, filled.radius
    noise_part, noise_uniform = filled.noise_part, filled.noise_uniform
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(r))):
        raise ValueError("non-finite bin values or radii")
    if float(np.max(np.abs(G))) > 1e100:  # far beyond any cap M̃/(1 − ρ̃) worth using
        raise ValueError("bin values too large for the curvature sums")
    N, p, m = G.shape
    NR = N * oversample
    h = TWO_PI / NR
    flat = _coefficients(G)  # (pm, N): h̃(k) flattened
    a = np.sqrt(np.einsum("ij,ij->j", flat, flat))  # ‖h̃(k)‖_F
    k = np.arange(N, dtype=float)
    # curvature (step 3), head k < K0 by its coefficients, tail by Bernstein on its grid sup
    head_c2 = np.concatenate([[0.0], np.cumsum(k**2 * a)])  # Σ_{k<K0} k² a_k
    tail_l1 = np.concatenate([np.cumsum(a[::-1])[::-1], [0.0]])  # Σ_{k≥K0} a_k
    proxy = head_c2 * h * h / 8 + ((N - 1) * h) ** 2 / 8 * tail_l1
    K0 = int(np.argmin(proxy))
    P = np.fft.rfft(flat, n=NR, axis=1)  # P̂(θ_j), θ_j = 2πj/(NR), j = 0 … NR/2
    f_fro = _column_norms(P)
    slack = ROUNDING_RTOL * (float(np.max(f_fro)) + 1.0) * math.sqrt(N)
    kb = ((N - 1) / 2) ** 2 * h * h / 8  # the whole polynomial, phase-centred
    centred = ((N - 1) / 2) ** 2 * (float(np.max(f_fro)) + slack) / (1 - kb) * h * h / 8
    s_tail = float(tail_l1[K0])  # ℓ1 bound on the tail's sup; sharpen it on the grid if useful
    if K0 < N and (N - 1) ** 2 * s_tail * h * h / 8 > 0.1 * centred:
        tail = flat.copy()
        tail[:, :K0] = 0.0
        kt = ((N - K0) / 2) ** 2 * h * h / 8  # centred Bernstein for the sup of the tail
        s_tail = min(
            s_tail,
            (float(np.max(_column_norms(np.fft.rfft(tail, n=NR, axis=1)))) + slack) / (1 - kt),
        )
    split = (float(head_c2[K0]) + (N - 1) ** 2 * s_tail) * h * h / 8
    curvature = min(split, centred)
    # Lebesgue term on cells (step 2): min over the cell of the distance to each bin
    o = np.arange(NR)
    o = np.where(o > NR // 2, o - NR, o)  # offset j − i of cell j from fine index i
    dist = np.where(o >= 1, o, np.where(o <= -2, -o - 1, 0)).astype(float) * h
    dist = np.minimum(dist, math.pi)
    with np.errstate(divide="ignore"):
        kern = np.minimum(1.0, 1.0 / (N * np.sin(dist / 2)))
    kern_f = np.fft.rfft(kern)

    def lebesgue(radii: FloatArray) -> FloatArray:
        up = np.zeros(NR)
        up[::oversample] = radii
        out = np.fft.irfft(np.fft.rfft(up) * kern_f, n=NR)
        return np.maximum(out, 0.0) + ROUNDING_RTOL * float(np.sum(radii)) * math.log2(NR)

    Lc = lebesgue(r)
    r_rest = r
    if noise_part is not None:
        r_rest = np.maximum(r - noise_part, 0.0)
        Lc = np.minimum(Lc, lebesgue(r_rest) + noise_uniform)
    alias = 2 * M * rho**N / (1 - rho)
    n_grid = NR // 2 + 1
    return PeriodicEnvelope(
        N,
        oversample,
        float(alias),
        float(curvature),
        np.asarray(Lc[: NR // 2], dtype=float),
        P,
        (p, m),
        np.asarray(f_fro, dtype=float),
        np.full(n_grid, np.nan),
        flat,
        np.asarray(r, dtype=float),
        np.asarray(r_rest, dtype=float),
        float(noise_uniform if noise_part is not None else math.inf),
        filled.method,
    )
