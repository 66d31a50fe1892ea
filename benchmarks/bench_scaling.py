"""Speed of the scaling LMIs (Park ch.3, docs/scaling.md).  Prints timings; no assertions.

1. one frequency-wise scaling solve (Park (3.3), full Hermitian blocks) on §3.5;
2. the constant diagonal scaling of the F100 design (grid + exact check);
3. the simultaneous algorithm on §3.5 (Park's XY-centring, and the local method);
4. a frequency-wise diagonal scaling across a grid: warm-started (each solve
   bracketed around the previous frequency's optimum) against cold solves,
   as a ratio measured in this run.

    python benchmarks/bench_scaling.py [--quick]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ccert.schemas.documents import load_system
from ccert.workers.constant_scaling import b_scaling_diagonal
from ccert.workers.scaling import b_scaling_freq, b_scaling_freq_grid
from ccert.workers.scaling_simultaneous import (
    simultaneous_scaling_local,
    simultaneous_scaling_park,
)

EX = Path(__file__).resolve().parents[1] / "examples"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and frequencies")
    args = ap.parse_args()
    P = load_system(EX / "park_mimo_plant.json")
    C0 = load_system(EX / "park_mimo_C0.json")
    C1 = load_system(EX / "park_mimo_C1.json")
    F = load_system(EX / "f100_plant.json")
    FC = load_system(EX / "f100_controller_nominal.json")

    reps = 3 if args.quick else 10
    t = time.perf_counter()
    for _ in range(reps):
        r = b_scaling_freq(P, C0, 0.1)
    dt = (time.perf_counter() - t) / reps
    print(
        f"frequency-wise (3.3), §3.5 at ω=0.1: {dt * 1e3:.1f} ms per solve "
        f"({r.iterations} SDPs, b {r.b_unscaled:.4f} -> {r.b:.4f})"
    )

    t = time.perf_counter()
    d = b_scaling_diagonal(F, FC)
    print(
        f"F100 constant diagonal scaling: {time.perf_counter() - t:.2f} s "
        f"(b {d.b_unscaled:.6f} -> {d.b:.6f} exact, {d.rounds} rounds, "
        f"{d.grid_size} active frequencies)"
    )

    t = time.perf_counter()
    s = simultaneous_scaling_park(P, C0, C1, 0.1)
    print(
        f"simultaneous, Park XY-centring on §3.5: {time.perf_counter() - t:.2f} s "
        f"({s.iterations} iterations, implied b(P̂,C1) > {s.implied_b:.4f}, branch {s.branch})"
    )
    t = time.perf_counter()
    s2 = simultaneous_scaling_local(P, C0, C1, 0.1)
    print(
        f"simultaneous, local method on §3.5: {time.perf_counter() - t:.2f} s "
        f"(implied b(P̂,C1) > {s2.implied_b:.4f})"
    )

    om = np.logspace(-2.5, 0.5, 8 if args.quick else 30)
    t = time.perf_counter()
    cold = b_scaling_freq_grid(F, FC, om, structure="diagonal", warm=False)
    t_cold = time.perf_counter() - t
    t = time.perf_counter()
    warm = b_scaling_freq_grid(F, FC, om, structure="diagonal", warm=True)
    t_warm = time.perf_counter() - t
    diff = max(abs(a.b - b.b) / b.b for a, b in zip(warm, cold, strict=True))
    print(
        f"F100 frequency-wise diagonal on {om.size} frequencies: cold {t_cold:.2f} s, "
        f"warm {t_warm:.2f} s, ratio cold/warm = {t_cold / t_warm:.2f} "
        f"(SDPs {sum(r.iterations for r in cold)} vs {sum(r.iterations for r in warm)}; "
        f"max rel. difference of the optima {diff:.1e})"
    )


if __name__ == "__main__":
    main()
