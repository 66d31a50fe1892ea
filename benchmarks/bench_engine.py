"""Scheduling speed: one engine decision for Park's motivating n = 6,196 controllers.

Given the table (a synthetic symmetric gap table and model margins of the
right size), times ``plan`` with 0, 1 and 5 tests recorded, against a
baseline in the same run: a plain Python loop over candidate pairs doing
Park's Step 1 count.  Prints ratios; no timed assertions.

    python benchmarks/bench_engine.py [--n 6196] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ccert.service.engine import Facts, TestFact, plan


def synthetic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    # controllers as points in a 3-d parameter cube; gaps grow with distance (metric-like)
    x = rng.uniform(0, 1, (n, 3))
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    gaps = np.minimum(1.0, 0.4 * d).astype(float)
    b = np.clip(0.55 - 0.4 * np.abs(x[:, 0] - 0.5) + 0.05 * rng.standard_normal(n), 0, 1)
    return gaps, b


def baseline_step1(gaps: np.ndarray, b: np.ndarray, alpha: float, limit: int) -> float:
    """Park Step 1 as a per-pair Python loop over the first `limit` candidates."""
    t = time.perf_counter()
    n = len(b)
    for i in range(limit):
        r = np.sin(np.arcsin(b[i]) - np.arcsin(alpha))
        count = 0
        for j in range(n):
            if gaps[i, j] < r:
                count += 1
    return (time.perf_counter() - t) / limit * n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=6196)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    n = 800 if args.quick else args.n
    rng = np.random.default_rng(0)
    gaps, b = synthetic(n, rng)
    ids = [f"c{k}" for k in range(n)]
    alpha = 0.2
    exact = {}
    rows = []
    for n_tests in (0, 1, 5):
        tests = [
            TestFact(
                f"T{k}",
                int(k * 97 % n),
                float(b[k * 97 % n]) * 0.9,
                float(b[k * 97 % n]) * 0.9,
                "exact",
                True,
            )
            for k in range(n_tests)
        ]
        for strategy in ("park", "ccert"):
            f = Facts(ids, b, gaps, tests, alpha, alpha, strategy, False, exact)
            t0 = time.perf_counter()
            pl = plan(f)
            el = time.perf_counter() - t0
            # supply the exact gaps it asks for (here: the table values) and plan again
            for key in pl.need_exact_gaps:
                exact[key] = (float(gaps[key]), True)
            f = Facts(ids, b, gaps, tests, alpha, alpha, strategy, False, exact)
            t1 = time.perf_counter()
            pl = plan(f)
            el2 = time.perf_counter() - t1
            rows.append((n_tests, strategy, el, el2, len(pl.decisions), len(pl.proposals)))
    base = baseline_step1(gaps, b, alpha, limit=20 if not args.quick else 50)
    print(f"n = {n} controllers ({n * (n - 1) // 2:,} pairs)")
    print(f"baseline: Park Step 1 as a Python pair loop ≈ {base:.2f} s (extrapolated)")
    print(
        f"{'tests':>5} {'strategy':>8} {'plan s':>8} {'replan s':>9} {'decided':>8} "
        f"{'ranked':>7} {'vs baseline':>12}"
    )
    for n_tests, strategy, el, el2, dec, props in rows:
        print(
            f"{n_tests:>5} {strategy:>8} {el:8.3f} {el2:9.3f} {dec:8d} {props:7d} "
            f"{base / max(el2, 1e-9):11.0f}x"
        )
    worst = max(max(r[2], r[3]) for r in rows)
    print(
        f"slowest decision: {worst:.3f} s (target < 1 s for n = 6196): "
        f"{'PASS' if worst < 1 or n != 6196 else 'MISS'}"
    )


if __name__ == "__main__":
    main()
