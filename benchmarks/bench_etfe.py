"""Speed of a full margin estimate: 6-input 6-output T, N = 2^15 samples per experiment.

Prints the time of ``estimate_margin`` (ETFE by FFT + deterministic bound +
statistical bound + κ) against a naive per-bin DFT loop of Park (4.18) in the
same run.  Target (docs/estimation.md): under 1 s per full estimate.  No assertions.
Run: python benchmarks/bench_etfe.py
"""

from __future__ import annotations

import time

import numpy as np

from ccert.workers.error_bounds import Priors, noise_bound_from_amplitude
from ccert.workers.etfe import estimate, naive_etfe
from ccert.workers.excitation import standard_design
from ccert.workers.lti import ss
from ccert.workers.margin_from_data import estimate_margin
from ccert.workers.rig import simulate


def main() -> None:
    rng = np.random.default_rng(0)
    n = 6
    A = np.diag(rng.uniform(0.3, 0.9, n))
    P = ss(
        A,
        rng.standard_normal((n, 3)) * 0.3,
        rng.standard_normal((3, n)) * 0.3,
        np.zeros((3, 3)),
        1.0,
    )
    C = ss(np.zeros((0, 0)), np.zeros((0, 3)), np.zeros((3, 0)), 0.1 * np.eye(3), 1.0)
    N = 2**15
    d = standard_design(dt=1.0, n_inputs=6, n_period=N // 2, periods=2, n_pre=1024)
    out = simulate(P, C, d, rng=rng, noise=1e-3, noise_kind="uniform")
    pr = Priors(
        M=2.0,
        rho=0.95,
        u_bar=1.0,
        u_max=1.0,
        noise_bound=noise_bound_from_amplitude(1e-3, N, 6, 6),
        noise_amplitude=1e-3,
    )
    reps = 3
    times = {}
    ests = {}
    for periodic in (False, True):
        t0 = time.perf_counter()
        for _ in range(reps):
            ests[periodic] = estimate_margin(
                out.injected, out.measured, d, n_outputs=3, priors=pr, periodic=periodic
            )
        times[periodic] = (time.perf_counter() - t0) / reps
    est = ests[True]
    t_full = times[True]
    t0 = time.perf_counter()
    e = estimate(out.injected, out.measured, d)
    t_fft = time.perf_counter() - t0
    nb_naive = 256
    from dataclasses import replace

    d_small = replace(d, bins=tuple(tuple(b[:nb_naive]) for b in d.bins))
    t0 = time.perf_counter()
    Tn = naive_etfe(out.injected, out.measured, d_small)
    t_naive_part = time.perf_counter() - t0
    t_naive = t_naive_part * len(d.bins[0]) / nb_naive
    err = float(np.max(np.abs(Tn - e.T[:nb_naive])))
    print(f"6×6 T, {d.n_experiments} experiments × {N} samples, {len(d.bins[0])} excited bins")
    print(
        f"full estimate (ETFE + bounds + κ), Park's between-bin bound only: "
        f"{times[False]:.3f} s; b ∈ [{ests[False].bound.b_lower:.4f}, "
        f"{ests[False].bound.b_upper:.4f}]"
    )
    print(
        f"full estimate with the periodic-interpolation bound too: {t_full:.3f} s per "
        f"estimate (target < 1 s), ratio {t_full / times[False]:.2f}× Park-only; "
        f"b ∈ [{est.bound.b_lower:.4f}, {est.bound.b_upper:.4f}] "
        f"({est.bound.interpolation})"
    )
    print(
        f"ETFE by FFT: {t_fft:.3f} s; naive per-bin DFT: {t_naive:.2f} s "
        f"(measured on {nb_naive} bins, scaled); ratio naive/FFT = {t_naive / t_fft:.0f}×"
    )
    print(f"max |naive − FFT| = {err:.2e}")


if __name__ == "__main__":
    main()
