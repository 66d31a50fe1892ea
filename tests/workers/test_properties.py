"""Property tests (hypothesis) on random MIMO systems, continuous and discrete.

Systems are drawn from a seeded generator so that hypothesis explores seeds,
sizes, time bases and the stable/unstable mix; perturbed copies make the
gaps small enough for the inequalities to be non-trivial.
"""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ccert.workers.lti import StateSpace, default_grid, ss
from ccert.workers.margin import b_margin, closed_loop
from ccert.workers.nugap import kappa, nugap

SETTINGS = settings()  # profile from tests/conftest.py (HYPOTHESIS_PROFILE)
TOL = 1e-7


def random_system(
    rng: np.random.Generator, n: int, p: int, m: int, dt: float | None, unstable: bool
) -> StateSpace:
    """Random (A, B, C, D) with a controlled spectrum: stable or with RHP/outside poles."""
    re = -rng.uniform(0.2, 3.0, n)
    if unstable and n:
        re[0] = rng.uniform(0.2, 2.0)
    ev = re.astype(complex)
    if n >= 2 and rng.random() < 0.5:
        w = rng.uniform(0.3, 5.0)
        ev[-2:] = [re[-1] * 0.3 + 1j * w, re[-1] * 0.3 - 1j * w]  # lightly damped pair
    if dt is not None:
        ev = np.exp(ev * dt)  # map to the disc: same stability
    V = rng.standard_normal((n, n))
    A = np.real(_real_matrix_with_eigs(ev, V)) if n else np.zeros((0, 0))
    return ss(
        A,
        rng.standard_normal((n, m)),
        rng.standard_normal((p, n)),
        0.5 * rng.standard_normal((p, m)),
        dt,
    )


def _real_matrix_with_eigs(ev: np.ndarray, V: np.ndarray) -> np.ndarray:
    n = ev.size
    blocks = np.zeros((n, n))
    k = 0
    while k < n:
        if abs(ev[k].imag) > 0 and k + 1 < n:
            a, b = ev[k].real, ev[k].imag
            blocks[k : k + 2, k : k + 2] = [[a, b], [-b, a]]
            k += 2
        else:
            blocks[k, k] = ev[k].real
            k += 1
    return V @ blocks @ np.linalg.inv(V)


def perturb(G: StateSpace, rng: np.random.Generator, eps: float) -> StateSpace:
    return StateSpace(
        G.A + eps * rng.standard_normal(G.A.shape),
        G.B + eps * rng.standard_normal(G.B.shape),
        G.C + eps * rng.standard_normal(G.C.shape),
        G.D + eps * rng.standard_normal(G.D.shape),
        G.dt,
    )


systems = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "n": st.integers(0, 3),
        "p": st.integers(1, 2),
        "m": st.integers(1, 2),
        "dt": st.sampled_from([None, 0.1, 1.0]),
        "unstable": st.booleans(),
    }
)


@SETTINGS
@given(systems, st.floats(0.001, 0.3))
def test_nugap_metric_properties(cfg, eps):
    rng = np.random.default_rng(cfg["seed"])
    G0 = random_system(rng, cfg["n"], cfg["p"], cfg["m"], cfg["dt"], cfg["unstable"])
    G1 = perturb(G0, rng, eps)
    G2 = perturb(G1, rng, eps)
    d01, d10 = nugap(G0, G1), nugap(G1, G0)
    assert 0.0 <= d01.nugap <= 1.0
    assert abs(d01.nugap - d10.nugap) <= TOL  # symmetry
    assert d01.wnc.status == d10.wnc.status or "indeterminate" in (d01.wnc.status, d10.wnc.status)
    assert nugap(G0, G0).nugap <= 1e-6  # zero on the diagonal
    d12, d02 = nugap(G1, G2).nugap, nugap(G0, G2).nugap
    assert d02 <= d01.nugap + d12 + TOL  # triangle inequality
    assert d01.kappa_max <= d01.nugap + TOL  # δν ≥ κ-sup always


@SETTINGS
@given(systems)
def test_margin_range_and_stability(cfg):
    rng = np.random.default_rng(cfg["seed"])
    P = random_system(rng, cfg["n"], cfg["p"], cfg["m"], cfg["dt"], cfg["unstable"])
    C = random_system(rng, rng.integers(0, 3), cfg["m"], cfg["p"], cfg["dt"], rng.random() < 0.3)
    r = b_margin(P, C)
    assert 0.0 <= r.b <= 1.0 and r.b_lower <= r.b
    ev = np.linalg.eigvals(closed_loop(P, C).A) if P.n_states + C.n_states else np.array([])
    if cfg["dt"] is None:
        clearly_stable = ev.size == 0 or ev.real.max() < -1e-6
        clearly_unstable = ev.size > 0 and ev.real.max() > 1e-6
    else:
        clearly_stable = ev.size == 0 or np.abs(ev).max() < 1 - 1e-6
        clearly_unstable = ev.size > 0 and np.abs(ev).max() > 1 + 1e-6
    if clearly_stable:
        assert r.stable and r.b > 0
    if clearly_unstable:
        assert not r.stable and r.b == 0.0


@SETTINGS
@given(systems, st.floats(0.001, 0.5))
def test_vinnicombe_inequality(cfg, eps):
    """arcsin b(P,C1) ≥ arcsin b(P,C0) − arcsin δν(C0,C1) whenever δν < b(P,C0)."""
    rng = np.random.default_rng(cfg["seed"])
    P = random_system(rng, cfg["n"], cfg["p"], cfg["m"], cfg["dt"], cfg["unstable"])
    # a stabilizing C0: search a few random controllers
    for _ in range(20):
        C0 = random_system(rng, rng.integers(0, 3), cfg["m"], cfg["p"], cfg["dt"], False)
        b0 = b_margin(P, C0)
        if b0.b > 0.05:
            break
    assume(b0.b > 0.05)
    C1 = perturb(C0, rng, eps)
    d = nugap(C0, C1)
    assume(d.nugap < b0.b)
    b1 = b_margin(P, C1)
    assert b1.stable  # stability guarantee, Park (2.6)
    assert np.arcsin(b1.b) >= np.arcsin(b0.b) - np.arcsin(d.nugap) - TOL  # Park (2.7)


@SETTINGS
@given(systems, st.floats(0.001, 1.0))
def test_grid_sup_never_exceeds_exact(cfg, eps):
    rng = np.random.default_rng(cfg["seed"])
    G0 = random_system(rng, cfg["n"], cfg["p"], cfg["m"], cfg["dt"], cfg["unstable"])
    G1 = perturb(G0, rng, eps)
    r = nugap(G0, G1)
    w = default_grid([G0, G1], 500)
    kg = kappa(G0, G1, w).max()
    assert kg <= r.nugap_upper + 1e-12
    assert kg <= r.kappa_max * (1 + 1e-9) + 1e-12


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, 0.5]), st.floats(0.05, 0.5))
def test_pi_and_boundary_pole_controllers(seed, dt, eps):
    """Controllers with integrators (s = 0 or z = 1) on a stable 2×2 plant."""
    rng = np.random.default_rng(seed)
    P = random_system(rng, 2, 2, 2, dt, False)
    Kp, Ki = 0.2 * rng.standard_normal((2, 2)), 0.2 * rng.standard_normal((2, 2))
    A = np.zeros((2, 2)) if dt is None else np.eye(2)  # integrator: s = 0 / z = 1
    B = np.eye(2) if dt is None else dt * np.eye(2)
    C0 = ss(A, B, Ki, Kp, dt)
    C1 = ss(A, B, Ki * (1 + eps), Kp * (1 - eps), dt)
    r = nugap(C0, C1)
    assert 0.0 <= r.nugap <= 1.0
    assert abs(r.nugap - nugap(C1, C0).nugap) <= TOL
    w = default_grid([C0, C1], 300)
    assert kappa(C0, C1, w).max() <= r.nugap_upper + 1e-12
    m = b_margin(P, C0)
    assert 0.0 <= m.b <= 1.0
