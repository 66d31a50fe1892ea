"""The periodic-interpolation bound between DFT bins (workers/periodic_interpolation.py).

Each step of the derivation (docs/estimation.md, "Between the bins") is checked on its own
against exact truth, then the whole deterministic bound on seeded rig runs: soundness for
both between-bin bounds (Park's and the periodic one) and tightness noise-free.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccert.workers.error_bounds import (
    Priors,
    deterministic_bound,
    envelope_M,
    noise_bound_from_amplitude,
)
from ccert.workers.etfe import estimate
from ccert.workers.excitation import standard_design
from ccert.workers.hinf import freqresp
from ccert.workers.lti import StateSpace
from ccert.workers.margin import b_margin
from ccert.workers.margin_from_data import q_sigma_max
from ccert.workers.periodic_interpolation import (
    FILL_NAMES,
    fill_bins,
    periodic_envelope,
)
from ccert.workers.rig import simulate, true_loop
from tests.workers.test_properties import random_system


def random_loop(
    rng: np.random.Generator, p: int, m: int, rho_max: float = 0.98
) -> tuple[StateSpace, StateSpace, StateSpace, float]:
    """A discrete (P, C) whose closed loop T is stable with spectral radius in (0.2, rho_max)."""
    for _ in range(5000):
        P = random_system(rng, int(rng.integers(1, 5)), p, m, 1.0, False)
        C = random_system(rng, int(rng.integers(0, 3)), m, p, 1.0, False)
        g = float(rng.uniform(0.05, 1.0))
        C = StateSpace(C.A, C.B, g * C.C, g * C.D, 1.0)
        T = true_loop(P, C, 1.0)
        if T.n_states == 0:
            continue
        r = float(np.max(np.abs(np.linalg.eigvals(T.A))))
        if 0.2 < r < rho_max:
            return P, C, T, r
    raise AssertionError("no random loop found")


def sigma_max(T: StateSpace, theta: np.ndarray) -> np.ndarray:
    return np.linalg.svd(freqresp(T, np.asarray(theta)), compute_uv=False)[:, 0]


def exact_bins(T: StateSpace, N: int) -> np.ndarray:
    return freqresp(T, 2 * np.pi * np.arange(N) / N)  # dt = 1: ω = θ


# --------------------------------------------------------------------------- each step


@pytest.mark.parametrize("seed", range(6))
def test_aliasing_term_bounds_the_interpolation_of_exact_bins(seed: int) -> None:
    """Step 1: σ̄(G(e^{jθ}) − P(θ)) ≤ 2M̃ρ̃ᴺ/(1 − ρ̃) with P the interpolant of exact bins."""
    rng = np.random.default_rng(seed)
    _, _, T, r = random_loop(rng, 1 + seed % 2, 1 + seed % 2, 0.97)
    rho = (1 + r) / 2
    M = envelope_M(T, rho)
    N = 8
    G = exact_bins(T, N)
    h = np.fft.ifft(G, axis=0)
    theta = np.linspace(0, np.pi, 2001)
    P = np.einsum("tk,kij->tij", np.exp(-1j * np.outer(theta, np.arange(N))), h)
    err = np.linalg.svd(freqresp(T, theta) - P, compute_uv=False)[:, 0]
    bound = 2 * M * rho**N / (1 - rho)
    assert np.max(err) <= bound * (1 + 1e-9) + 1e-12
    assert np.max(err) > 1e-7  # N is short: the interpolation error is real, not rounding


def _perturbed_bins(
    rng: np.random.Generator, T: StateSpace, N: int, level: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measured bins 1 … N/2 − 1 of T with random errors of known σ̄ ≤ radius."""
    bins = np.arange(1, N // 2)
    G = freqresp(T, 2 * np.pi * bins / N)
    radius = level * rng.uniform(0.2, 1.0, bins.size)
    E = rng.standard_normal(G.shape) + 1j * rng.standard_normal(G.shape)
    E /= np.linalg.svd(E, compute_uv=False)[:, :1, None]
    return bins, G + E * (radius * rng.uniform(0, 1, bins.size))[:, None, None], radius


@pytest.mark.parametrize("seed", range(8))
def test_filled_bins_are_within_their_radii(seed: int) -> None:
    """Step 4: every unmeasured bin's estimate is within its radius, whichever method."""
    rng = np.random.default_rng(100 + seed)
    _, _, T, r = random_loop(rng, 1 + seed % 2, 1 + seed % 2, 0.95)
    rho = (1 + r) / 2
    M = envelope_M(T, rho)
    N = 256
    bins, Gm, radius = _perturbed_bins(rng, T, N, [0.0, 1e-6, 1e-3, 1e-1][seed % 4])
    if seed % 2:  # a band-limited design: the upper fifth of the bins is missing too
        keep = bins < 0.4 * N
        bins, Gm, radius = bins[keep], Gm[keep], radius[keep]
    f = fill_bins(bins, Gm, radius, n_period=N, M=M, rho=rho)
    truth = exact_bins(T, N)
    err = np.linalg.svd(f.G - truth, compute_uv=False)[:, 0]
    assert np.all(err <= f.radius * (1 + 1e-9) + 1e-12), np.max(err - f.radius)
    missing = f.method != 0
    assert missing[0] and missing[N // 2]  # DC and Nyquist are never measured
    assert set(np.unique(f.method[missing]).tolist()) <= {1, 2, 3}
    assert all(FILL_NAMES[int(k)] in ("lipschitz", "cap", "tail") for k in f.method[missing])
    if seed % 2 == 0:  # only DC and Nyquist missing: the tail estimate is used and is good
        assert f.method[0] == 3 and f.radius[0] < 10 * max(float(radius.max()), 1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_envelope_bounds_a_64x_finer_direct_evaluation(seed: int) -> None:
    """Steps 2–3: each cell's upper bound holds on a 64× finer grid of the true σ̄(T), the
    grid lower bounds are below it, and the sup is close to the truth when errors are
    small."""
    rng = np.random.default_rng(200 + seed)
    _, _, T, r = random_loop(rng, 1 + seed % 2, 1 + seed % 2, 0.97)
    rho = (1 + r) / 2
    M = envelope_M(T, rho)
    N = 128
    level = [1e-9, 1e-4, 1e-2, 3e-1][seed % 4]
    bins, Gm, radius = _perturbed_bins(rng, T, N, level)
    env = periodic_envelope(fill_bins(bins, Gm, radius, n_period=N, M=M, rho=rho), M=M, rho=rho)
    fine = np.linspace(0, np.pi, env.n_cells * 64 + 1)
    s_true = sigma_max(T, fine)
    cell = np.minimum((fine / env.step).astype(int), env.n_cells - 1)
    ub = np.array([env.sup_cells(int(j), int(j) + 1) for j in range(env.n_cells)])
    assert np.all(s_true <= ub[cell] * (1 + 1e-12)), float(np.max(s_true - ub[cell]))
    assert env.sup >= float(np.max(s_true))
    assert env.max_lower() <= float(np.max(s_true)) * (1 + 1e-12)
    for th in rng.uniform(0, np.pi, 5):
        assert env.lower_at(float(th)) <= float(sigma_max(T, np.array([th]))[0]) + 1e-12
    if level <= 1e-4 and env.alias < 1e-6:  # and a fast enough decay for N: close to truth
        assert env.sup <= float(np.max(s_true)) * 1.01


def test_amplitude_prior_removes_the_lebesgue_factor_and_stays_sound() -> None:
    """Step 2b: with |v(t)| ≤ v stated, the interpolated noise costs ≈ one bin's noise bound,
    not ≈ (2/π) ln N of them, and the bound still holds."""
    rng = np.random.default_rng(7)
    P, C, T, r = random_loop(rng, 2, 2, 0.9)
    rho = (1 + r) / 2
    M = envelope_M(T, rho)
    N, v = 1024, 1e-3
    d = standard_design(dt=1.0, n_inputs=4, n_period=N, n_pre=N // 2)
    out = simulate(P, C, d, rng=rng, noise=v, noise_kind="uniform")
    e = estimate(out.injected, out.measured, d)
    V = noise_bound_from_amplitude(v, d.n_record, 4, d.n_experiments)
    plain = deterministic_bound(e, Priors(M, rho, 0.0, 1.0, V), q_sigma_max(d))
    amp = deterministic_bound(e, Priors(M, rho, 0.0, 1.0, V, noise_amplitude=v), q_sigma_max(d))
    assert plain.periodic is not None and amp.periodic is not None
    s_true = float(np.max(sigma_max(T, np.linspace(0, np.pi, 20001))))
    for b in (plain, amp):
        assert b.details["hinf_upper_periodic"] >= s_true
    eps = float(np.median(amp.eps))
    assert np.median(plain.periodic.lebesgue) > 3 * eps  # the Lebesgue factor
    assert np.median(amp.periodic.lebesgue) < 1.2 * eps  # gone
    assert amp.b_lower >= plain.b_lower


# --------------------------------------------------------------------------- rig runs


def _rig_run(rng: np.random.Generator, k: int) -> tuple[float, dict[str, float], float]:
    """One seeded rig run with honest priors; (true b, bound details, b_lower)."""
    n_ch = [1, 1, 2, 2, 3][k % 5]
    P, C, T, r = random_loop(rng, n_ch, n_ch, 0.98)
    rho = float(rng.uniform(r + 0.2 * (1 - r), r + 0.8 * (1 - r)))
    M = envelope_M(T, rho) * float(rng.choice([1.0, 1.5, 3.0]))
    N = int(rng.choice([64, 128, 256] if n_ch == 3 else [64, 128, 256, 512]))
    Nr = int(rng.choice([0, N // 8, N // 2, N]))
    K = int(rng.integers(1, 3))
    v = float(rng.choice([0.0, 1e-4, 1e-3, 1e-2]))
    color = float(rng.choice([0.0, 0.0, 0.7, -0.5]))
    init = ["rest", "consecutive", "random"][k % 3]
    u_bar = {"rest": 0.0, "consecutive": 1.0, "random": 0.6}[init]
    nin = 2 * n_ch
    d = standard_design(
        dt=1.0,
        n_inputs=nin,
        n_period=N,
        periods=K,
        n_pre=Nr,
        max_bins=None if k % 4 else int(rng.integers(N // 8, N // 2)),
    )
    out = simulate(
        P,
        C,
        d,
        rng=rng,
        noise=v,
        noise_kind="uniform",
        noise_color=color,
        initial=init,
        u_bar=u_bar,
    )
    V = noise_bound_from_amplitude(v, d.n_record, nin, d.n_experiments)
    pr = Priors(M, rho, u_bar, 1.0, V, noise_amplitude=v if k % 2 else None)
    b = deterministic_bound(estimate(out.injected, out.measured, d), pr, q_sigma_max(d))
    return b_margin(P, C).b, {**b.details, "b_upper": b.b_upper}, b.b_lower


def _soundness(n_runs: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_periodic_better = 0
    for k in range(n_runs):
        b_true, det, b_lower = _rig_run(rng, k)
        norm_true = 1 / b_true
        for name in ("hinf_upper_lipschitz", "hinf_upper_periodic"):
            if math.isfinite(det[name]):
                assert det[name] >= norm_true * (1 - 1e-9), (k, name, det[name], norm_true)
        assert b_lower <= b_true * (1 + 1e-9) <= det["b_upper"] * (1 + 2e-9), (k, b_lower, b_true)
        n_periodic_better += det["hinf_upper_periodic"] < det["hinf_upper_lipschitz"]
    print(
        f"{n_runs} rig runs sound for both bounds; the periodic one tighter in {n_periodic_better}"
    )
    assert n_periodic_better > n_runs // 4


def test_both_bounds_are_sound_on_seeded_rig_runs() -> None:
    _soundness(120, 20261217)


@pytest.mark.slow
def test_both_bounds_are_sound_on_1000_seeded_rig_runs() -> None:
    """Must show: ≥ 1,000 runs, SISO to 3×3, spectral radius to 0.98, honest priors, uniform
    and colored noise, with and without pre-experiment; 100 % contain the true b."""
    _soundness(1000, 4)


def _tightness(n_runs: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    ok = 0
    for k in range(n_runs):
        n_ch = [1, 2][k % 2]
        P, C, T, r = random_loop(rng, n_ch, n_ch, 0.98)
        rho = (1 + r) / 2
        pr = Priors(envelope_M(T, rho), rho, 0.0, 1.0, 0.0, noise_amplitude=0.0)
        N = 2048
        d = standard_design(dt=1.0, n_inputs=2 * n_ch, n_period=N, n_pre=N // 2)
        out = simulate(P, C, d, rng=rng)
        b = deterministic_bound(estimate(out.injected, out.measured, d), pr, q_sigma_max(d))
        b_true = b_margin(P, C).b
        assert b.b_lower <= b_true * (1 + 1e-9)
        ok += b.b_lower >= 0.95 * b_true
    return ok / n_runs


def test_tight_noise_free() -> None:
    """Must show: noise-free, N = 2048, N_r = N/2, ρ̃ = (1 + ρ)/2: b⁻ ≥ 0.95 b in ≥ 95 %."""
    assert _tightness(30, 11) >= 0.95


@pytest.mark.slow
def test_tight_noise_free_200_runs() -> None:
    assert _tightness(200, 12) >= 0.95
