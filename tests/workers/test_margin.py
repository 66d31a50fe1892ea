"""b(P, C): Park (2.4)–(2.5) against the thesis numbers and first principles."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sig

from ccert.workers.hinf import stability
from ccert.workers.lti import freqresp, ss
from ccert.workers.margin import b_margin, b_margin_freq, closed_loop
from tests.conftest import example


def tf(num, den, dt=None):
    A, B, C, D = sig.tf2ss(num, den)
    return ss(A, B, C, D, dt)


def T_direct(P, C, omega):
    """T(P,C)(jω) = [P; I](I + CP)⁻¹[C, I] from the separate responses, Park (2.4)."""
    Pw, Cw = freqresp(P, omega), freqresp(C, omega)
    out = []
    for Pk, Ck in zip(Pw, Cw, strict=True):
        m = Pk.shape[1]
        S = np.linalg.inv(np.eye(m) + Ck @ Pk)
        out.append(np.vstack([Pk, np.eye(m)]) @ S @ np.hstack([Ck, np.eye(m)]))
    return np.array(out)


def test_park_mimo_b_at_0_1():
    # Park §3.5: b(P̂, C0)(ω = 0.1) = 0.5495, unscaled
    P, C0 = example("park_mimo_plant.json"), example("park_mimo_C0.json")
    assert b_margin_freq(P, C0, np.array([0.1]))[0] == pytest.approx(0.5495, abs=5e-5)


def test_f100_nominal_pi_is_stable_with_positive_margin():
    # Park App. 2.9: the nominal PI gains stabilize the full F100 model (negative feedback);
    # DESIGN §5: slowest closed-loop pole has real part ≈ −0.019, unscaled b ≈ 0.0014.
    P, C = example("f100_plant.json"), example("f100_controller_nominal.json")
    r = b_margin(P, C)
    assert r.stable and r.b > 0
    assert r.b == pytest.approx(0.0014, abs=1e-4)
    ev = np.linalg.eigvals(closed_loop(P, C).A)
    assert max(ev.real) == pytest.approx(-0.019, abs=1e-3)


def test_closed_loop_matches_definition_mimo_and_discrete():
    P, C0 = example("park_mimo_plant.json"), example("park_mimo_C0.json")
    w = np.array([0.0, 0.1, 1.0, 7.0])
    np.testing.assert_allclose(freqresp(closed_loop(P, C0), w), T_direct(P, C0, w), atol=1e-12)
    Pd = example("park_siso_plant_model.json")
    Cd = tf([0.3, 0.0], [1.0, 0.2], dt=1.0)
    w = np.array([0.0, 0.5, 2.0, np.pi])
    np.testing.assert_allclose(freqresp(closed_loop(Pd, Cd), w), T_direct(Pd, Cd, w), atol=1e-12)


def test_exact_norm_is_at_least_dense_grid_and_attained():
    P, C0 = example("park_mimo_plant.json"), example("park_mimo_C0.json")
    r = b_margin(P, C0)
    w = np.concatenate([[0.0], np.logspace(-3, 3, 20000)])
    grid_sup = np.max(np.linalg.norm(T_direct(P, C0, w), 2, axis=(1, 2)))
    assert 1 / r.b >= grid_sup * (1 - 1e-10)
    assert 1 / r.b == pytest.approx(grid_sup, rel=1e-5)
    T_peak = T_direct(P, C0, np.array([r.omega_peak]))[0]
    assert np.linalg.norm(T_peak, 2) == pytest.approx(1 / r.b, rel=1e-9)
    assert r.b_lower <= r.b


def test_unstable_loop_has_zero_margin():
    # P = 1/(s − 1) with C = 0.5: closed-loop pole at s = 0.5
    r = b_margin(tf([1.0], [1.0, -1.0]), ss([], [], [], [[0.5]]))
    assert not r.stable and r.b == 0.0 and r.b_lower == 0.0
    # and C = 2 stabilizes it: pole at −1; b = 1/‖T‖ with the known SISO formula
    r = b_margin(tf([1.0], [1.0, -1.0]), ss([], [], [], [[2.0]]))
    w = np.logspace(-4, 4, 20001)
    p, c = 1 / (1j * w - 1), 2.0
    sv = np.sqrt((1 + abs(p) ** 2) * (1 + abs(c) ** 2)) / abs(1 + p * c)  # rank-one T
    assert r.stable and 1 / r.b == pytest.approx(sv.max(), rel=1e-6)


def test_integrator_controller_and_integrator_plant():
    # PI controller C = 1 + 1/s on P = 1/(s+1); and P = 1/s with C = 1
    Cpi = tf([1.0, 1.0], [1.0, 0.0])
    r = b_margin(tf([1.0], [1.0, 1.0]), Cpi)
    assert r.stable and 0 < r.b <= 1
    r2 = b_margin(tf([1.0], [1.0, 0.0]), ss([], [], [], [[1.0]]))
    # P = 1/s, C = 1: known b = 1/√2 (T has σ̄ = √2 at every ω... peak value √2)
    assert r2.b == pytest.approx(1 / np.sqrt(2), rel=1e-8)


def test_constant_scaling_keeps_stability():
    P, C0 = example("park_mimo_plant.json"), example("park_mimo_C0.json")
    W_i, W_o = np.diag([0.3, 2.0]), np.diag([1.5, 0.2])
    r0, r1 = b_margin(P, C0), b_margin(P, C0, W_i=W_i, W_o=W_o)
    assert r0.stable and r1.stable and r0.b != pytest.approx(r1.b)
    # scaled T = diag(W_o, W_i⁻¹) T diag(W_o⁻¹, W_i), Park (3.1)
    w = np.array([0.1])
    T = T_direct(P, C0, w)[0]
    L = np.block([[W_o, np.zeros((2, 2))], [np.zeros((2, 2)), np.linalg.inv(W_i)]])
    R = np.block([[np.linalg.inv(W_o), np.zeros((2, 2))], [np.zeros((2, 2)), W_i]])
    expect = 1 / np.linalg.norm(L @ T @ R, 2)
    assert b_margin_freq(P, C0, w, W_i=W_i, W_o=W_o)[0] == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_stability_tolerance_is_scale_aware(scale):
    # eigenvalues −1, −2 scaled: stable at every time scale
    A = scale * np.array([[-1.0, 0.3], [0.0, -2.0]])
    assert stability(A, None).stable
    # a marginal integrator perturbed by rounding at the system's scale is not "stable"
    A2 = scale * np.array([[-1.0, 0.0], [0.0, -1e-14]])
    assert not stability(A2, None).stable


def test_discrete_stability_boundary():
    assert stability(np.array([[0.5]]), 1.0).stable
    assert not stability(np.array([[1.0]]), 1.0).stable
    assert not stability(np.array([[1.0 - 1e-13]]), 1.0).stable
