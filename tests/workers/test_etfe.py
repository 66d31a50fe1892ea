"""ETFE, deterministic/statistical bounds and κ margins against simulated truth.

The truth is always the discrete loop the rig simulates (ZOH of the
continuous closed loop at the sample time), its margin computed exactly
(``hinf_norm``).  Priors are derived honestly (from a model with a safety
factor) and checked against the truth before use: a violated prior is a
test-setup error, not a pass.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import load_system
from ccert.workers.error_bounds import (
    Priors,
    element_radii,
    envelope_holds,
    noise_bound_from_amplitude,
    period_scatter,
    priors_from_model,
)
from ccert.workers.etfe import EstimationError, estimate, estimate_through_controller, naive_etfe
from ccert.workers.excitation import ExcitationDesign, standard_design
from ccert.workers.hinf import hinf_norm
from ccert.workers.kappa_margins import input_sensitivity, kappa_ns
from ccert.workers.lti import StateSpace, freqresp, ss
from ccert.workers.margin import closed_loop, scale_controller, scale_plant
from ccert.workers.margin_from_data import (
    controller_residual_ratio,
    estimate_margin,
    q_sigma_max,
)
from ccert.workers.rig import RigOutput, simulate, true_loop, zoh

EX = Path(__file__).resolve().parents[2] / "examples"


# --------------------------------------------------------------------------- loops


def park_controller(r1: float, r2: float) -> StateSpace:
    """C(z) = ρ1 z/(z + ρ2) = ρ1 − ρ1ρ2/(z + ρ2), Park (2.17), dt = 1."""
    return ss([[-r2]], [[1.0]], [[-r1 * r2]], [[r1]], 1.0)


def _so2(k: float, f_hz: float, z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = 2 * np.pi * f_hz
    return (
        np.array([[0, 1], [-w * w, -2 * z * w]]),
        np.array([[0], [k * w * w]]),
        np.array([[1.0, 0]]),
    )


def _mimo(el: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]) -> StateSpace:
    p, m = len(el), len(el[0])
    n = sum(e[0].shape[0] for row in el for e in row)
    A, B, C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((p, n))
    o = 0
    for i in range(p):
        for j in range(m):
            a, b, c = el[i][j]
            k = a.shape[0]
            A[o : o + k, o : o + k], B[o : o + k, j : j + 1], C[i : i + 1, o : o + k] = a, b, c
            o += k
    return ss(A, B, C, np.zeros((p, m)))


def regan_loop(zeta_scale: float = 1.0) -> tuple[StateSpace, StateSpace]:
    """Regan §4.5 / Table 2.x: G_{j→i} is element (i, j); K_ij = k/(0.053 s + 1).

    Regan's G_{2→1} (input 2 to output 1, k = 0.5, 5 Hz) is DESIGN §5's "G21".
    """
    zs = zeta_scale
    G = _mimo(
        [
            [_so2(1.0, 3, 0.2 * zs), _so2(0.5, 5, 0.3 * zs)],
            [_so2(0.25, 4, 0.1 * zs), _so2(1.0, 6, 0.4 * zs)],
        ]
    )
    tau = 0.053

    def fo(k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([[-1 / tau]]), np.array([[k / tau]]), np.array([[1.0]])

    K = _mimo([[fo(0.75), fo(0.25)], [fo(0.25), fo(0.5)]])
    return G, K


def f100_scaled(w_o: list[float], w_i: list[float]) -> tuple[StateSpace, StateSpace]:
    P = load_system(EX / "f100_plant.json")
    C = load_system(EX / "f100_controller_nominal.json")
    Wo, Wi = np.diag(w_o), np.diag(w_i)
    return scale_plant(P, Wi, Wo), scale_controller(C, Wi, Wo)


def exact_b(T: StateSpace) -> tuple[float, float]:
    """[1/upper(‖T‖∞), 1/lower(‖T‖∞)]: the exact b lies in this interval."""
    h = hinf_norm(T)
    return 1.0 / h.upper, 1.0 / h.value


# --------------------------------------------------------------------------- basics


def test_etfe_matches_naive_dft_and_truth_noise_free() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=256, max_bins=40)
    out = simulate(P, C, d, rng=np.random.default_rng(1))
    e = estimate(out.injected, out.measured, d)
    Tn = naive_etfe(out.injected, out.measured, d)
    np.testing.assert_allclose(e.T, Tn, rtol=1e-9, atol=1e-12)
    Ttrue = freqresp(true_loop(P, C, 1.0), e.omega)
    # with N_r = N the transient has decayed to ρ^256 ≈ 1e-9
    assert np.max(np.abs(e.T - Ttrue)) < 1e-6


def test_deterministic_bound_formula_park_4_19_by_hand() -> None:
    """The bin radius equals the hand-evaluated (4.19) (ρ^{N_r+1}, slip of (4.32) fixed)."""
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=1, n_pre=16, bins=[5])
    out = simulate(P, C, d, rng=np.random.default_rng(0))
    e = estimate(out.injected, out.measured, d)
    pr = Priors(M=2.0, rho=0.95, u_bar=0.0, u_max=1.0, noise_bound=0.3)
    from ccert.workers.error_bounds import deterministic_bound

    b = deterministic_bound(e, pr, q_sigma_max(d))
    N, Nr, rho, M = 128, 16, 0.95, 2.0
    # Hadamard 2×2: σ̄ = σ_min = √2; one bin of amplitude a: |U| = a√N/2
    a = d.amplitudes[0][0]
    U = a * math.sqrt(N) / 2
    smin = math.sqrt(2) * U
    bias = (
        math.sqrt(2)
        * (1.0 + 0.0)
        * M
        * rho ** (Nr + 1)
        * (1 - rho**N)
        / ((1 - rho) ** 2 * math.sqrt(N))
    )
    expect = bias / smin + 0.3 / smin
    assert b.eps[0] == pytest.approx(expect, rel=1e-6)
    assert e.s_min_U[0] == pytest.approx(smin, rel=1e-9)


# --------------------------------------------------------------------------- soundness


def _cases() -> list[tuple[str, StateSpace, StateSpace, StateSpace, float, float]]:
    """(name, truth P, C, model loop T(P̂, C) discrete, dt, safety)."""
    out = []
    P = load_system(EX / "park_siso_plant_true.json")
    Ph = load_system(EX / "park_siso_plant_model.json")
    for r1, r2 in [(0.2, 0.2), (-0.2, 0.4), (0.4, -0.4), (0.0, 0.2)]:
        C = park_controller(r1, r2)
        out.append((f"park({r1},{r2})", P, C, true_loop(Ph, C, 1.0), 1.0, 3.0))
    G, K = regan_loop()
    Gm, _ = regan_loop(zeta_scale=1.1)  # model with 10 % more damping
    out.append(("regan", G, K, true_loop(Gm, K, 0.02), 0.02, 2.5))
    for wo, wi in [
        ([0.05, 0.04, 0.03, 0.1, 0.1], [1, 1, 1, 1, 1]),
        ([0.02, 0.02, 0.02, 0.05, 0.05], [2, 1, 1, 0.5, 0.5]),
    ]:
        Pf, Cf = f100_scaled(wo, wi)
        out.append((f"f100{wo[0]}", Pf, Cf, true_loop(Pf, Cf, 1.0), 1.0, 1.5))
    return out


@pytest.mark.slow  # long: the slow suite (CI runs it after the default one)
def test_soundness_deterministic_bound_over_seeded_simulations() -> None:
    """≥ 200 seeded tests: b_lower ≤ b(P,C) ≤ b_upper, every time (issue 4, Must show 1)."""
    rng = np.random.default_rng(20240601)
    n_runs = 0
    n_informative = 0
    worst_gap = 1.0
    for name, P, C, Tmodel, dt, S in _cases():
        Ttrue = true_loop(P, C, dt)
        b_lo_true, b_hi_true = exact_b(Ttrue)
        nin = Ttrue.n_inputs
        base = priors_from_model(Tmodel, safety=S, u_max=1.0)
        # the test setup must satisfy the prior it claims (else the test is wrong)
        assert envelope_holds(Ttrue, base.M, base.rho), f"{name}: envelope prior violated"
        n_per = 34 if nin <= 4 else 25
        for k in range(n_per):
            N = int(rng.choice([256, 512])) if nin > 4 else int(rng.choice([512, 1024]))
            K = int(rng.integers(1, 3))
            Nr = int(rng.choice([0, N // 16, N // 4, N // 2, N]))
            init = ["rest", "consecutive", "random"][k % 3]
            v = float(rng.choice([0.0, 1e-4, 1e-3, 1e-2]))
            d = standard_design(
                dt=dt,
                n_inputs=nin,
                n_period=N,
                periods=K,
                n_pre=Nr,
                max_bins=int(rng.choice([N // 2 - 1, N // 8])),
            )
            u_bar = {"rest": 0.0, "consecutive": 1.0, "random": 0.7}[init]
            out = simulate(
                P,
                C,
                d,
                rng=np.random.default_rng(int(rng.integers(1 << 30))),
                noise=v,
                noise_kind="uniform",
                noise_color=float(rng.choice([0.0, 0.8])),
                initial=init,
                u_bar=u_bar,
            )
            V = noise_bound_from_amplitude(v, d.n_record, nin, d.n_experiments)
            pr = Priors(M=base.M, rho=base.rho, u_bar=u_bar, u_max=1.0, noise_bound=V)
            est = estimate_margin(
                out.injected, out.measured, d, n_outputs=P.n_outputs, priors=pr, kappa=False
            )
            b = est.bound
            assert b.kind == "deterministic"
            assert b.b_lower <= b_lo_true, (name, N, K, Nr, init, v, b.b_lower, b_lo_true)
            assert b.b_upper >= b_hi_true, (name, N, K, Nr, init, v, b.b_upper, b_hi_true)
            # frequency-wise: b(ω_k) within its bin bounds
            bw = 1.0 / np.linalg.svd(freqresp(Ttrue, b.omega), compute_uv=False)[:, 0]
            assert np.all(b.b_lower_bins <= np.minimum(bw, 1.0) * (1 + 1e-9))
            assert np.all(b.b_upper_bins >= np.minimum(bw, 1.0) * (1 - 1e-9))
            n_runs += 1
            if b.b_lower > 0.2 * b_lo_true:
                n_informative += 1
            worst_gap = min(worst_gap, b_lo_true - b.b_lower)
    print(f"soundness: {n_runs} runs, 0 violations, {n_informative} with b_lower > 0.2·b")
    assert n_runs >= 200
    assert n_informative >= 30  # the bound is not only sound but also informative often


def test_priors_from_model_envelope_safety() -> None:
    """The derived envelope holds for the model itself and records its safety factor."""
    Ph = load_system(EX / "park_siso_plant_model.json")
    Tm = true_loop(Ph, park_controller(0.2, 0.2), 1.0)
    pr = priors_from_model(Tm, safety=2.0, u_max=1.0)
    assert pr.source == "model" and pr.safety == 2.0
    assert envelope_holds(Tm, pr.M, pr.rho)
    assert pr.rho_model is not None and pr.rho_model < pr.rho < 1
    with pytest.raises(ValueError):
        priors_from_model(Tm, safety=0.5, u_max=1.0)


# --------------------------------------------------------------------------- statistics


def test_statistical_coverage_matches_level() -> None:
    """Element-wise W at 90 %: coverage within sampling error; b interval ≥ 90 %."""
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    T = true_loop(P, C, 1.0)
    level = 0.9
    hits = total = 0
    b_cover = 0
    n_seeds = 60
    for seed in range(n_seeds):
        d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=4, n_pre=256, max_bins=40)
        out = simulate(P, C, d, rng=np.random.default_rng(1000 + seed), noise=0.02)
        e = estimate(out.injected, out.measured, d)
        W = element_radii(period_scatter(e, pool_half=4), level)
        err = np.abs(e.T - freqresp(T, e.omega))
        hits += int(np.sum(err <= W))
        total += err.size
        est = estimate_margin(
            out.injected, out.measured, d, n_outputs=1, priors=None, confidence=level, kappa=False
        )
        assert est.bound.kind == "statistical" and est.bound.confidence == level
        # statistical bound without priors covers the excited bins' maximum only:
        # compare with the truth on those bins
        smax = float(np.max(np.linalg.svd(freqresp(T, e.omega), compute_uv=False)[:, 0]))
        b_cover += int(est.bound.b_lower <= 1 / smax <= est.bound.b_upper)
    cov = hits / total
    se = math.sqrt(level * (1 - level) / total)
    print(
        f"element-wise coverage {cov:.4f} at level {level} (n = {total}, se {se:.4f}); "
        f"b-interval coverage {b_cover}/{n_seeds}"
    )
    # pooling and independence are approximations: allow 4 se plus 1 %
    assert abs(cov - level) < 4 * se + 0.01
    assert b_cover / n_seeds >= level - 3 * math.sqrt(level * (1 - level) / n_seeds)


def test_noise_bound_from_null_bins_is_labelled_statistical() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=4, n_pre=256, max_bins=40)
    out = simulate(P, C, d, rng=np.random.default_rng(5), noise=0.01)
    Tm = true_loop(load_system(EX / "park_siso_plant_model.json"), C, 1.0)
    pr = priors_from_model(Tm, safety=3.0, u_max=1.0, u_bar=0.0)
    est = estimate_margin(
        out.injected, out.measured, d, n_outputs=1, priors=pr, confidence=0.99, kappa=False
    )
    assert est.bound.kind == "statistical"
    assert est.bound.confidence == 0.99
    assert est.bound.noise_source in ("period_null_bins", "null_bins")
    lo, hi = exact_b(true_loop(P, C, 1.0))
    assert est.bound.b_lower <= lo and est.bound.b_upper >= hi


def _v_bar_misses(n_seeds: int, color: float, K: int, confidence: float) -> int:
    """How often V̄ from the data is under the realized max_l σ̄(𝕍^l) of the noise."""
    from ccert.service.rig_lab import realized_noise_bound
    from ccert.workers.error_bounds import noise_bound_from_data

    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=K, n_pre=256)
    misses = 0
    for seed in range(n_seeds):
        out = simulate(P, C, d, rng=np.random.default_rng(seed), noise=0.02, noise_color=color)
        e = estimate(out.injected, out.measured, d)
        V, _ = noise_bound_from_data(out.measured, e, d.null_bins, confidence, d.n_experiments)
        misses += realized_noise_bound(out.noise, d) > V
    return misses


@pytest.mark.parametrize("color", [0.0, 0.8, 0.95])
def test_noise_bound_from_the_data_covers_white_and_coloured_noise(color: float) -> None:
    """V̄ from the noise-only bins bounds every excited bin's σ̄(𝕍^l) at the stated rate,
    also under AR(1) noise strong at low frequency (a single average over all bins missed
    every time at 0.8: 200 of 200), so a statistical fact means what it says."""
    n, level = 100, 0.95
    misses = _v_bar_misses(n, color, 2, level)
    assert misses <= n * (1 - level) + 3 * math.sqrt(n * level * (1 - level)), misses


@pytest.mark.slow
def test_noise_bound_from_the_data_covers_coloured_noise_over_600_seeded_records() -> None:
    for color in (0.0, 0.8, 0.95):
        for K in (2, 4):
            misses = _v_bar_misses(100, color, K, 0.95)
            assert misses <= 5 + 3 * math.sqrt(100 * 0.95 * 0.05), (color, K, misses)


# --------------------------------------------------------------------------- Park §4.5.3


def test_pre_experiment_table_park_4_5_3() -> None:
    """‖T̂‖∞ error vs pre-experiment length (Park §4.5.3 trend), noise-free, F100 scaled.

    Park's MAPSS table: 0 → 10.96 dB, 1/32 → 3.49 dB, 1/10 → 0.069 dB, 1/2 → 0.0003 dB
    (MAPSS is not public; DESIGN §5).  Here ten consecutive experiments (T is 10×10),
    each after its pre-experiment, as in Park §4.5.3; the sizes of the errors depend
    on the model, the trend is the claim.
    """
    P, C = f100_scaled([1 / 22, 1 / 27, 1 / 38, 1 / 8, 1 / 3], [1, 1, 10, 10, 10])
    dt = 1.0
    N = 1024
    T = true_loop(P, C, dt)
    true_db = 20 * math.log10(hinf_norm(T).value)
    rows = []
    for frac in (0.0, 1 / 32, 1 / 10, 1 / 2):
        Nr = round(frac * N)
        d = standard_design(dt=dt, n_inputs=10, n_period=N, periods=1, n_pre=Nr)
        out = simulate(P, C, d, rng=np.random.default_rng(0), initial="consecutive")
        e = estimate(out.injected, out.measured, d)
        est_db = 20 * math.log10(float(np.max(np.linalg.svd(e.T, compute_uv=False)[:, 0])))
        rows.append((frac, est_db, abs(est_db - true_db)))
    print(f"\n‖T‖∞ = {true_db:.4f} dB")
    print("pre-experiment  ‖T̂‖∞ (dB)  error (dB)")
    for frac, est_db, err in rows:
        print(f"{frac:>12.4f}  {est_db:10.4f}  {err:10.5f}")
    errs = [r[2] for r in rows]
    assert errs[0] > 0.5  # no pre-experiment: badly off (> 50× the tolerance)
    assert errs[0] > errs[1] > errs[2] >= errs[3] - 1e-9
    assert errs[3] < 0.01  # N_r = N/2: within 0.01 dB


# --------------------------------------------------------------------------- Regan §4.5


def test_regan_model_kappa_ns() -> None:
    """Model κ_NS = σ_min(I + L_i) = 0.369 at 3.45 Hz (Regan §4.5, Fig. 4.10: 0.37)."""
    G, K = regan_loop()
    T = closed_loop(G, K)
    f = np.arange(0.05, 10.0, 0.0005)
    S = input_sensitivity(freqresp(T, 2 * np.pi * f), 2)
    k = kappa_ns(S)
    i = int(np.argmin(k))
    assert k[i] == pytest.approx(0.369, abs=0.0015)
    assert f[i] == pytest.approx(3.45, abs=0.025)


def test_regan_kappa_estimate_within_uncertainty() -> None:
    """The κ_NS estimate from simulated data contains the model value within its bounds."""
    G, K = regan_loop()
    dt = 0.005
    N = 4000  # 0.05 Hz bins, 3.45 Hz = bin 69
    d = standard_design(
        dt=dt,
        n_inputs=4,
        n_period=N,
        periods=2,
        n_pre=N // 2,
        band=(2 * np.pi * 0.05, 2 * np.pi * 10),
        amplitude=0.5,
    )
    out = simulate(G, K, d, rng=np.random.default_rng(7), noise=1e-3, noise_kind="uniform")
    Tm = true_loop(*regan_loop(1.1), dt)
    T = true_loop(G, K, dt)
    base = priors_from_model(Tm, safety=2.5, u_max=0.5)
    assert envelope_holds(T, base.M, base.rho)
    V = noise_bound_from_amplitude(1e-3, d.n_record, 4, 4)
    pr = Priors(base.M, base.rho, 0.0, 0.5, V)
    est = estimate_margin(out.injected, out.measured, d, n_outputs=2, priors=pr)
    e = est.etfe
    S_hat = input_sensitivity(e.T, 2)
    k_hat = kappa_ns(S_hat)
    eps = est.bound.eps
    # κ = 1/σ̄(S), σ̄(S − Ŝ) ≤ σ̄(T − T̂) ≤ ε
    s_hat = 1 / k_hat
    k_lo, k_hi = 1 / (s_hat + eps), 1 / np.maximum(s_hat - eps, 1e-12)
    i = int(np.argmin(np.abs(e.omega - 2 * np.pi * 3.45)))
    k_true_d = kappa_ns(input_sensitivity(freqresp(T, e.omega), 2))
    assert np.all(k_lo <= k_true_d + 1e-12) and np.all(k_true_d <= k_hi + 1e-12)
    k_model_c = kappa_ns(input_sensitivity(freqresp(closed_loop(G, K), e.omega[i : i + 1]), 2))[0]
    assert k_lo[i] <= k_model_c <= k_hi[i]
    assert abs(k_hat[i] - 0.369) < 0.01
    assert est.kappa is not None
    assert est.kappa.kappa_rs_u <= est.kappa.kappa_rs_s <= est.kappa.kappa_ns + 1e-12
    print(
        f"κ_NS estimate at 3.45 Hz: {k_hat[i]:.4f} in [{k_lo[i]:.4f}, {k_hi[i]:.4f}], "
        f"model {k_model_c:.4f}; min κ_NS {est.kappa.kappa_ns:.4f} at "
        f"{est.kappa.omega_ns / 2 / np.pi:.3f} Hz, κ_RS_U {est.kappa.kappa_rs_u:.4f}, "
        f"κ_RS_S {est.kappa.kappa_rs_s:.4f}"
    )


# --------------------------------------------------------------------------- warnings


def test_saturation_produces_warnings() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=512, periods=2, n_pre=256, max_bins=60)
    out = simulate(P, C, d, rng=np.random.default_rng(3), saturation=0.5, noise=1e-4)
    assert out.saturated_fraction > 0.05
    Tm = true_loop(load_system(EX / "park_siso_plant_model.json"), C, 1.0)
    pr = priors_from_model(Tm, safety=3.0, u_max=1.0, u_bar=0.0, noise_bound=1e-3)
    est = estimate_margin(out.injected, out.measured, d, n_outputs=1, priors=pr, actuator_limit=0.5)
    text = " ".join(est.warnings)
    assert "saturation" in text
    assert "nonlinearity" in text


def test_unstable_loop_produces_growth_warning() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(3.0, 0.2)  # destabilizing gain
    T = true_loop(P, C, 1.0)
    assert np.max(np.abs(np.linalg.eigvals(T.A))) > 1
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=64, max_bins=40)
    out = simulate(P, C, d, rng=np.random.default_rng(3))
    pr = Priors(M=3.0, rho=0.95, u_bar=0.0, u_max=1.0, noise_bound=0.0)
    est = estimate_margin(out.injected, out.measured, d, n_outputs=1, priors=pr, kappa=False)
    assert any("growth" in w for w in est.warnings)


def test_leakage_warning_for_non_periodic_injection() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=256, max_bins=40)
    out = simulate(P, C, d, rng=np.random.default_rng(3))
    w = out.injected.copy()
    w[:, :, 0] += 0.05 * np.sin(0.0123 * np.arange(w.shape[1]))[None, :]
    pr = Priors(M=3.0, rho=0.95, u_bar=0.0, u_max=2.0, noise_bound=0.0)
    est = estimate_margin(w, out.measured, d, n_outputs=1, priors=pr, kappa=False)
    assert any("leakage" in x for x in est.warnings)


def test_low_snr_warning() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=256, max_bins=120)
    out = simulate(P, C, d, rng=np.random.default_rng(3), noise=0.5, noise_kind="uniform")
    V = noise_bound_from_amplitude(0.5, d.n_record, 2, 2)
    pr = Priors(M=3.0, rho=0.95, u_bar=0.0, u_max=1.0, noise_bound=V)
    est = estimate_margin(out.injected, out.measured, d, n_outputs=1, priors=pr, kappa=False)
    assert any("low SNR" in x for x in est.warnings)


def test_u_max_prior_below_data_is_refused() -> None:
    from ccert.workers.etfe import EstimationError

    P = load_system(EX / "park_siso_plant_true.json")
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=1, n_pre=64, amplitude=2.0)
    out = simulate(P, C, d, rng=np.random.default_rng(3))
    pr = Priors(M=3.0, rho=0.95, u_bar=0.0, u_max=1.0, noise_bound=0.0)
    with pytest.raises(EstimationError, match="u_max"):
        estimate_margin(out.injected, out.measured, d, n_outputs=1, priors=pr)


# --------------------------------------------------------------------------- through the controller


def _discrete_cases() -> list[tuple[str, StateSpace, StateSpace, StateSpace, float, float]]:
    """The soundness cases as discrete loops (ZOH of P and C): T = X·[C, I] holds exactly
    for the loop the rig runs only when C acts on the sampled y."""
    out = []
    for name, P, C, _Tm, dt, S in _cases():
        Pd = P if P.dt is not None else zoh(P, dt)
        Cd = C if C.dt is not None else zoh(C, dt)
        Pm = load_system(EX / "park_siso_plant_model.json") if name.startswith("park") else None
        if name == "regan":
            Pm = regan_loop(zeta_scale=1.1)[0]
        Pmd = Pd if Pm is None else (Pm if Pm.dt is not None else zoh(Pm, dt))
        out.append((name, Pd, Cd, true_loop(Pmd, Cd, dt), dt, S))
    return out


def _through(
    P: StateSpace, C: StateSpace, d: ExcitationDesign, q: int, out: RigOutput
) -> tuple[np.ndarray, np.ndarray, ExcitationDesign, np.ndarray]:
    """The record of the first q experiments and C at the design's bins."""
    dq = dataclasses.replace(d, Q=d.Q[:, :q])
    Cb = freqresp(C, d.omega(np.asarray(d.bins[0])))
    return out.injected[:q], out.measured[:q], dq, Cb


def test_through_controller_equals_truth_noise_free_from_m_experiments() -> None:
    """T̂ = 𝕐𝕍⁻¹·[C, I] from the first m experiments of the standard design equals the
    true T at the bins, and the full design's Park (4.18) estimate, to rounding."""
    for name, P, C, _Tm, dt, _S in _discrete_cases()[4:7]:  # regan (2×2), f100 (5×5)
        m = P.n_inputs
        # a long pre-experiment: the transients (which both estimates share) have decayed
        d = standard_design(dt=dt, n_inputs=P.n_outputs + m, n_period=256, periods=1, n_pre=2048)
        out = simulate(P, C, d, rng=np.random.default_rng(0))
        Ttrue = freqresp(true_loop(P, C, dt), d.omega(np.asarray(d.bins[0])))
        full = estimate(out.injected, out.measured, d)
        for q in range(m, d.n_experiments):
            e = estimate_through_controller(*_through(P, C, d, q, out))
            assert e.through_controller and e.n_experiments == q
            scale = np.max(np.abs(Ttrue))
            assert np.max(np.abs(e.T - Ttrue)) < 1e-8 * scale, (name, q)
            assert np.max(np.abs(e.T - full.T)) < 1e-8 * scale, (name, q)
            # the residual u − C(r − y) − d is transient drift only: far under the signal
            assert np.max(e.controller_residual) < 1e-6 * np.min(e.s_max_U), (name, q)


def test_through_controller_needs_m_experiments_and_a_standard_design() -> None:
    _name, P, C, _Tm, dt, _S = _discrete_cases()[4]
    d = standard_design(dt=dt, n_inputs=4, n_period=128, periods=1, n_pre=128)
    out = simulate(P, C, d, rng=np.random.default_rng(0))
    with pytest.raises(EstimationError, match="singular"):
        estimate_through_controller(*_through(P, C, d, 1, out))
    w, z, d2, Cb = _through(P, C, d, 2, out)
    with pytest.raises(EstimationError, match=r"\(bins, m, p\)"):
        estimate_through_controller(w, z, d2, Cb[:, :, :1])
    with pytest.raises(EstimationError, match="standard design"):
        estimate_through_controller(w, z, dataclasses.replace(d2, method="zippered"), Cb)


def test_a_record_of_another_controller_is_refused() -> None:
    """The rig ran C_rig ≠ C: u − C(r − y) − d is signal, not noise, and the estimate
    through C is refused (its bound would be of neither loop)."""
    _name, P, C, Tm, dt, S = _discrete_cases()[4]
    C_rig = dataclasses.replace(C, D=C.D * 1.05, C=C.C * 1.05)
    d = standard_design(dt=dt, n_inputs=4, n_period=256, periods=2, n_pre=2048)
    base = priors_from_model(Tm, safety=S, u_max=1.0)
    for ctrl, ok in ((C, True), (C_rig, False)):
        out = simulate(P, ctrl, d, rng=np.random.default_rng(3), noise=1e-4, noise_kind="uniform")
        w, z, d2, Cb = _through(P, C, d, 2, out)
        V = noise_bound_from_amplitude(1e-4, d.n_record, 4, 2)
        pr = Priors(M=base.M, rho=base.rho, u_bar=0.0, u_max=1.0, noise_bound=V)
        if ok:
            est = estimate_margin(w, z, d2, n_outputs=2, priors=pr, controller_bins=Cb)
            assert est.etfe.through_controller
            assert controller_residual_ratio(est.etfe, V) < 0.1
        else:
            with pytest.raises(EstimationError, match="contradicts its controller"):
                estimate_margin(w, z, d2, n_outputs=2, priors=pr, controller_bins=Cb)


def _through_soundness(n_per: int, seed: int) -> tuple[int, int]:
    """Seeded records of the first q ≥ m experiments: b⁻ ≤ b(P, C) ≤ b⁺ and bin-wise, every
    time; returns (runs, informative runs)."""
    rng = np.random.default_rng(seed)
    n_runs = n_informative = 0
    for name, P, C, Tmodel, dt, S in _discrete_cases():
        Ttrue = true_loop(P, C, dt)
        b_lo_true, b_hi_true = exact_b(Ttrue)
        nin, m = Ttrue.n_inputs, P.n_inputs
        base = priors_from_model(Tmodel, safety=S, u_max=1.0)
        assert envelope_holds(Ttrue, base.M, base.rho), f"{name}: envelope prior violated"
        for k in range(n_per):
            N = int(rng.choice([256, 512])) if nin > 4 else int(rng.choice([512, 1024]))
            K = int(rng.integers(1, 3))
            Nr = int(rng.choice([0, N // 4, N]))
            init = ["rest", "consecutive", "random"][k % 3]
            v = float(rng.choice([0.0, 1e-4, 1e-3, 1e-2]))
            d = standard_design(dt=dt, n_inputs=nin, n_period=N, periods=K, n_pre=Nr)
            u_bar = {"rest": 0.0, "consecutive": 1.0, "random": 0.7}[init]
            out = simulate(
                P,
                C,
                d,
                rng=np.random.default_rng(int(rng.integers(1 << 30))),
                noise=v,
                noise_kind="uniform",
                noise_color=float(rng.choice([0.0, 0.8])),
                initial=init,
                u_bar=u_bar,
            )
            q = int(rng.integers(m, nin))  # fewer experiments than inputs
            w, z, dq, Cb = _through(P, C, d, q, out)
            V = noise_bound_from_amplitude(v, d.n_record, nin, q)
            pr = Priors(M=base.M, rho=base.rho, u_bar=u_bar, u_max=1.0, noise_bound=V)
            est = estimate_margin(
                w, z, dq, n_outputs=P.n_outputs, priors=pr, kappa=False, controller_bins=Cb
            )
            b = est.bound
            assert est.etfe.through_controller and b.kind == "deterministic"
            assert b.b_lower <= b_lo_true, (name, N, K, Nr, init, v, q, b.b_lower, b_lo_true)
            assert b.b_upper >= b_hi_true, (name, N, K, Nr, init, v, q, b.b_upper, b_hi_true)
            bw = 1.0 / np.linalg.svd(freqresp(Ttrue, b.omega), compute_uv=False)[:, 0]
            assert np.all(b.b_lower_bins <= np.minimum(bw, 1.0) * (1 + 1e-9))
            assert np.all(b.b_upper_bins >= np.minimum(bw, 1.0) * (1 - 1e-9))
            n_runs += 1
            n_informative += b.b_lower > 0.2 * b_lo_true
    return n_runs, n_informative


def test_through_controller_bound_is_sound_on_seeded_records() -> None:
    runs, informative = _through_soundness(2, 7)
    assert runs == 2 * len(_discrete_cases())
    assert informative >= 3


@pytest.mark.slow  # long: the slow suite
def test_through_controller_bound_is_sound_over_200_seeded_records() -> None:
    """≥ 200 seeded records of m ≤ q < p + m experiments, noise, colour, transients: the
    bound through the controller holds every time (as the standard design's does)."""
    runs, informative = _through_soundness(30, 20261225)
    print(f"through the controller: {runs} runs, 0 violations, {informative} informative")
    assert runs >= 200
    assert informative >= 30
