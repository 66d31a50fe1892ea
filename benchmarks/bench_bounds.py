"""Park's b⁻ and the periodic-interpolation b⁻, side by side on the same records.

    python benchmarks/bench_bounds.py [--quick] [--runs N]

Seeded random discrete loops (SISO and 2×2) with spectral radius up to 0.98, simulated on
the rig noise-free with N = 2048, N_r = N/2 and honest priors ρ̃ = (1 + ρ)/2,
M̃ = the least envelope at ρ̃ (the issue's tightness setting), then with uniform noise 1e-4
(amplitude prior).  Prints one row per record (true b, Park's b⁻, the new b⁻, which bound
decided) and the fraction with b⁻ ≥ 0.95·b.  Timings: the estimate with and without the
new bound, in the same run.  No assertions.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from ccert.workers.error_bounds import (
    Priors,
    deterministic_bound,
    envelope_M,
    noise_bound_from_amplitude,
)
from ccert.workers.etfe import estimate
from ccert.workers.excitation import standard_design
from ccert.workers.lti import StateSpace, ss
from ccert.workers.margin import b_margin
from ccert.workers.margin_from_data import q_sigma_max
from ccert.workers.rig import simulate, true_loop


def _random_stable(rng: np.random.Generator, n: int, p: int, m: int) -> StateSpace:
    """Random discrete (A, B, C, D) with eigenvalues e^{(−a ± jw)} inside the unit disc."""
    ev = np.exp(-rng.uniform(0.02, 1.5, n) + 1j * rng.uniform(0, 2.5, n) * (rng.random(n) < 0.5))
    A = np.zeros((n, n))
    k = 0
    while k < n:  # real blocks for complex pairs
        if abs(ev[k].imag) > 1e-9 and k + 1 < n:
            A[k : k + 2, k : k + 2] = [[ev[k].real, ev[k].imag], [-ev[k].imag, ev[k].real]]
            k += 2
        else:
            A[k, k] = abs(ev[k])
            k += 1
    V = rng.standard_normal((n, n))
    A = V @ A @ np.linalg.inv(V)
    return ss(
        A,
        rng.standard_normal((n, m)),
        rng.standard_normal((p, n)),
        0.5 * rng.standard_normal((p, m)),
        1.0,
    )


def random_loop(rng: np.random.Generator, p: int) -> tuple[StateSpace, StateSpace, float]:
    while True:
        P = _random_stable(rng, int(rng.integers(1, 5)), p, p)
        C = _random_stable(rng, int(rng.integers(1, 3)), p, p)
        C = StateSpace(C.A, C.B, 0.3 * C.C, 0.3 * C.D, 1.0)
        T = true_loop(P, C, 1.0)
        r = float(np.max(np.abs(np.linalg.eigvals(T.A))))
        if 0.2 < r < 0.98:
            return P, C, r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="10 records per noise level")
    ap.add_argument("--runs", type=int, default=40)
    args = ap.parse_args()
    runs = 10 if args.quick else args.runs
    print(f"load average {os.getloadavg()[0]:.2f}; N = 2048, N_r = 1024, ρ̃ = (1 + ρ)/2")
    rng = np.random.default_rng(2026)
    for v in (0.0, 1e-4):
        print(f"\n## noise {v:g} (uniform, amplitude prior)")
        print(f"{'p':>2} {'ρ':>6} {'b true':>8} {'Park b⁻':>8} {'new b⁻':>8} {'used':>10}")
        ok_park = ok_new = 0
        t_park = t_new = 0.0
        for k in range(runs):
            p = 1 + k % 2
            P, C, r = random_loop(rng, p)
            T = true_loop(P, C, 1.0)
            rho = (1 + r) / 2
            N = 2048
            d = standard_design(dt=1.0, n_inputs=2 * p, n_period=N, n_pre=N // 2)
            out = simulate(P, C, d, rng=rng, noise=v, noise_kind="uniform")
            V = noise_bound_from_amplitude(v, d.n_record, 2 * p, d.n_experiments)
            pr = Priors(envelope_M(T, rho), rho, 0.0, 1.0, V, noise_amplitude=v)
            t0 = time.perf_counter()
            e = estimate(out.injected, out.measured, d)
            park = deterministic_bound(e, pr, q_sigma_max(d), periodic=False)
            t1 = time.perf_counter()
            new = deterministic_bound(e, pr, q_sigma_max(d))
            t2 = time.perf_counter()
            t_park += t1 - t0
            t_new += t2 - t1 + (t1 - t0)
            b = b_margin(P, C).b
            ok_park += park.b_lower >= 0.95 * b
            ok_new += new.b_lower >= 0.95 * b
            print(
                f"{p:2d} {r:6.3f} {b:8.4f} {park.b_lower:8.4f} {new.b_lower:8.4f} "
                f"{new.interpolation:>10}"
            )
        print(
            f"SUMMARY noise {v:g}: b⁻ ≥ 0.95·b in {ok_park}/{runs} (Park) and "
            f"{ok_new}/{runs} (with the periodic bound); estimate time "
            f"{t_new / t_park:.2f}× Park-only"
        )


if __name__ == "__main__":
    main()
