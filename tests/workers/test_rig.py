"""The simulated rig reproduces the discrete truth loop it claims to simulate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import load_system
from ccert.workers.etfe import estimate
from ccert.workers.excitation import standard_design
from ccert.workers.lti import freqresp, ss
from ccert.workers.margin import closed_loop
from ccert.workers.rig import simulate, true_loop, zoh

EX = Path(__file__).resolve().parents[2] / "examples"


def test_zoh_of_first_order_is_exact() -> None:
    G = ss([[-2.0]], [[1.0]], [[1.0]], [[0.0]])
    Gd = zoh(G, 0.1)
    assert Gd.A[0, 0] == pytest.approx(np.exp(-0.2))
    assert Gd.B[0, 0] == pytest.approx((1 - np.exp(-0.2)) / 2)


def test_continuous_rig_matches_zoh_truth_loop() -> None:
    P = load_system(EX / "park_mimo_plant.json")
    C = load_system(EX / "park_mimo_C0.json")
    dt = 0.05
    d = standard_design(dt=dt, n_inputs=4, n_period=512, periods=1, n_pre=512, max_bins=30)
    out = simulate(P, C, d, rng=np.random.default_rng(0))
    e = estimate(out.injected, out.measured, d)
    T = true_loop(P, C, dt)
    np.testing.assert_allclose(e.T, freqresp(T, e.omega), atol=1e-6)
    # a fine sub-step simulation of the continuous loop approaches the exact ZOH
    # (saturation path with a limit that is never reached)
    out2 = simulate(P, C, d, rng=np.random.default_rng(0), saturation=1e9, substeps=64)
    scale = float(np.max(np.abs(out.measured)))
    assert np.max(np.abs(out2.measured - out.measured)) < 0.02 * scale
    # and it is not the continuous T: ZOH differs from T(jω) at high frequency
    Tc = freqresp(closed_loop(P, C), e.omega)
    assert np.max(np.abs(e.T - Tc)) > 1e-4


def test_noise_kinds_and_bounds() -> None:
    P = load_system(EX / "park_siso_plant_true.json")
    C = ss([[-0.2]], [[1.0]], [[-0.04]], [[0.2]], 1.0)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=0, max_bins=10)
    a = simulate(
        P, C, d, rng=np.random.default_rng(1), noise=0.1, noise_kind="uniform", noise_color=0.9
    )
    assert np.max(np.abs(a.noise)) <= 0.1
    b = simulate(P, C, d, rng=np.random.default_rng(1), noise=0.1)
    assert np.std(b.noise) == pytest.approx(0.1, rel=0.05)
    c = simulate(P, C, d, rng=np.random.default_rng(1), noise=0.1)
    np.testing.assert_array_equal(b.measured, c.measured)  # seeded, reproducible
    with pytest.raises(ValueError):
        simulate(P, C, d, rng=np.random.default_rng(1), initial="warm")
