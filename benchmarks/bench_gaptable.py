"""Speed of the batched ν-gap table against the exact per-pair routine (docs/design.md §2.3).

Run:  python benchmarks/bench_gaptable.py [--quick] [--full] [--seed N]

Everything is measured in this one run, on this machine:

1. n = 200 SISO controllers (Park's family C(z) = ρ1 z/(z + ρ2), dt = 1, with
   Park's plant model): ``gap_table`` against a Python loop of the exact
   ``nugap`` over all pairs i < j (plus ``b_margin`` per controller, since the
   table computes b(P̂, C_i) in the same pass);
2. the 81 F100 5×5 PI controllers with the F100 plant, the same comparison;
3. the targets: a 1,000-controller SISO table in < 10 s, the 81-controller
   F100 table in < 5 s (PASS/MISS printed, never asserted);
4. a scaling curve over n with time/n² and the fitted exponent;
5. pairs per second, and how close the κ kernel runs to this machine's
   limits: a numpy complex GEMM's flop rate and a large copy's bandwidth,
   measured here, against the flops and bytes per pair per frequency of the
   table's inner kernel (counts documented at ``SISO_FLOPS`` etc. below).

The per-pair baseline is slow (~1.5 ms per SISO pair, ~5 ms per F100 pair), so
by default it is timed on a random sample of pairs and extrapolated to all
n(n-1)/2 pairs; the output says so.  ``--full`` loops over every pair.

On the sampled pairs the table is also checked against the exact routine:
grid values never above the exact value + 1e-9, and equal WNC outcomes.  That
is a sanity print, not a test.  ``--quick`` is a small version (< 30 s) used by
tests/benchmarks/test_bench_smoke.py; it skips the 1,000-controller target.
"""

from __future__ import annotations

import argparse
import ctypes
import datetime
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import scipy
from scipy.signal import tf2ss

from ccert.schemas.documents import load_controller_set, load_system
from ccert.workers import gaptable as gt
from ccert.workers.coprime import right_graph_symbol
from ccert.workers.lti import StateSpace, ss
from ccert.workers.margin import b_margin
from ccert.workers.nugap import WNC_FAILS, WNC_HOLDS, WNC_INDETERMINATE, NugapResult, nugap

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

# Grid tolerance of the sanity check: a grid value may exceed the exact one by at most this.
GRID_TOL = 1e-9
TARGET_SISO_1000_S = 10.0
TARGET_F100_S = 5.0
# Runs under 2 s are repeated this many times and the best is kept (1 in --quick).
MIN_REPEATS = 3

# ---- flop and byte counts of the inner κ kernel (gaptable._kappa_sup), per pair per ω ----
# SISO closed form κ_ij = |a_i b_j − b_i a_j| (a, b the two entries of the graph basis):
#   two complex products (6 flops each) + one complex subtraction (2) + |·| (3 flops and a
#   sqrt, counted as 1) + the running max (1)  =  19 real flops.
SISO_FLOPS = 19
# numpy evaluates that expression as separate passes over temporaries (since the
# blocked kernel: rows × n blocks reused in place, so mostly cache, not DRAM, traffic):
#   a⊗b (write 16 B), b⊗a (write 16 B), subtraction (read 32, write 16), abs (read 16,
#   write 8), running max (read 16, write 8), Lemma mask kf < b (read 8, write 1) and
#   lemma &= (read 1, write 1)  ≈  139 bytes moved per pair per frequency.
SISO_BYTES_NUMPY = 139
# The irreducible traffic of an unfused kernel that keeps the running max in memory:
# read + write of one float64 per pair per frequency.
SISO_BYTES_MIN = 16


def mimo_flops(q: int, r: int, c: int) -> int:
    """Real flops per pair per ω of the MIMO kernel's GEMM and Frobenius bound.

    M_ij = Q̃_jᴴ Q_i is r×q times q×c: r·c·q complex multiply-adds, 8 real flops each;
    the Frobenius norm adds 4 flops per entry of M.  The exact σ̄ (Gram matrix +
    eigvalsh) on the pairs the Frobenius bound cannot skip is NOT counted, so the
    achieved rate computed from this count is a lower bound.
    """
    return 8 * q * r * c + 4 * r * c


# ---------------------------------------------------------------- machine


def blas_threads() -> str:
    """How many threads numpy's BLAS uses (threadpoolctl if installed, else OpenBLAS itself)."""
    try:
        import threadpoolctl  # type: ignore[import-not-found, unused-ignore]

        info = threadpoolctl.threadpool_info()
        return ", ".join(f"{d.get('internal_api')} {d.get('num_threads')} threads" for d in info)
    except ImportError:
        pass
    try:
        with open("/proc/self/maps") as fh:
            libs = sorted({ln.split()[-1] for ln in fh if "openblas" in ln and ln.strip()})
    except OSError:
        libs = []
    for path in libs:
        lib = ctypes.CDLL(path)
        for sym in (
            "scipy_openblas_get_num_threads64_",
            "openblas_get_num_threads64_",
            "openblas_get_num_threads",
        ):
            if hasattr(lib, sym):
                n = int(getattr(lib, sym)())
                return f"OpenBLAS {n} threads (via {sym}; threadpoolctl not installed)"
    return "unknown (threadpoolctl not installed, no OpenBLAS found)"


def measure_zgemm(n: int, repeat: int = 3) -> float:
    """Complex GEMM flop rate in GFLOP/s: an n×n by n×n product is 8 n³ real flops."""
    rng = np.random.default_rng(1)
    a = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    b = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    out = np.empty_like(a)
    np.matmul(a, b, out=out)
    t = best_of(lambda: np.matmul(a, b, out=out), repeat)
    return 8.0 * n**3 / t / 1e9


def measure_copy_bandwidth(nbytes: int, repeat: int = 3) -> float:
    """Memory bandwidth in GB/s from a large numpy copy (bytes read + bytes written)."""
    x = np.ones(nbytes // 8)
    y = np.empty_like(x)
    np.copyto(y, x)
    t = best_of(lambda: np.copyto(y, x), repeat)
    return 2.0 * x.nbytes / t / 1e9


# ---------------------------------------------------------------- helpers


def best_of(fn: Callable[[], object], repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[Any, float]:
    """(result, best wall time of ``repeat`` runs); a run under 2 s is repeated MIN_REPEATS times.

    Best-of is used because other processes share the 2 cores: the minimum is the
    least disturbed measurement.
    """
    best, out = math.inf, None
    k = 0
    while k < repeat or (k < MIN_REPEATS and best < 2.0):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        k += 1
    return out, best


def park_family(n: int, rng: np.random.Generator) -> list[StateSpace]:
    """Park's SISO controllers C(z) = ρ1 z/(z + ρ2), dt = 1, ρ1, ρ2 ~ U[−0.6, 0.6]."""
    out = []
    for rho1, rho2 in rng.uniform(-0.6, 0.6, size=(n, 2)):
        A, B, C, D = tf2ss([rho1, 0.0], [1.0, rho2])
        out.append(ss(A, B, C, D, 1.0))
    return out


def sample_pairs(
    n: int, k: int | None, rng: np.random.Generator
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """All pairs i < j, or a random sample of k of them (without replacement)."""
    iu, ju = np.triu_indices(n, 1)
    if k is None or k >= iu.size:
        return iu, ju
    sel = np.sort(rng.choice(iu.size, size=k, replace=False))
    return iu[sel], ju[sel]


def wnc_code(r: NugapResult) -> int:
    codes: dict[str, int] = {"holds": WNC_HOLDS, "fails": WNC_FAILS}
    return codes.get(r.wnc.status, WNC_INDETERMINATE)


@dataclass
class Comparison:
    label: str
    n: int
    t_table: float
    t_pair: float  # exact nugap, seconds per pair
    t_margins: float  # exact b_margin for all n controllers (0 without plant)
    sampled: int
    grid_ok: int
    wnc_ok: int

    @property
    def pairs(self) -> int:
        return self.n * (self.n - 1) // 2

    @property
    def t_loop(self) -> float:
        return self.t_pair * self.pairs + self.t_margins

    @property
    def ratio(self) -> float:
        return self.t_loop / self.t_table


def compare(
    label: str,
    ctrls: Sequence[StateSpace],
    plant: StateSpace | None,
    n_sample: int | None,
    rng: np.random.Generator,
) -> tuple[Comparison, gt.GapTable]:
    """gap_table against the per-pair exact loop, with the sanity check on the sampled pairs."""
    n = len(ctrls)
    table, t_table = timed(partial(gt.gap_table, ctrls, plant=plant))
    I, J = sample_pairs(n, n_sample, rng)
    t0 = time.perf_counter()
    exact = [nugap(ctrls[i], ctrls[j]) for i, j in zip(I, J, strict=True)]
    t_pair = (time.perf_counter() - t0) / I.size
    t_margins = 0.0
    if plant is not None:
        t0 = time.perf_counter()
        for c in ctrls:
            b_margin(plant, c)
        t_margins = time.perf_counter() - t0
    grid_ok = wnc_ok = 0
    for i, j, r in zip(I, J, exact, strict=True):
        # the grid κ-sup is a lower bound of the exact κ-sup; where the table says the WNC
        # holds, its entry is a lower bound of the exact δν as well
        ok = table.kappa_grid[i, j] <= r.kappa_max + GRID_TOL
        if table.wnc[i, j] == WNC_HOLDS:
            ok = ok and table.nugap[i, j] <= r.nugap + GRID_TOL
        grid_ok += bool(ok)
        wnc_ok += int(table.wnc[i, j]) == wnc_code(r)
    c = Comparison(label, n, t_table, t_pair, t_margins, int(I.size), grid_ok, wnc_ok)
    return c, table


def print_comparison(c: Comparison) -> None:
    how = (
        "all pairs"
        if c.sampled == c.pairs
        else f"extrapolated from {c.sampled} random pairs of {c.pairs}"
    )
    print(f"  gap_table          {c.t_table:9.3f} s   {c.pairs / c.t_table:12,.0f} pairs/s")
    print(
        f"  per-pair nugap     {c.t_loop:9.3f} s   {1.0 / c.t_pair:12,.0f} pairs/s"
        f"   ({how}; {1e3 * c.t_pair:.2f} ms/pair"
        + (f", + {c.t_margins:.2f} s of b_margin for {c.n} controllers)" if c.t_margins else ")")
    )
    print(f"  ratio              {c.ratio:9.1f}x  (per-pair loop / gap_table)")
    print(
        f"  sanity ({c.sampled} sampled pairs vs exact nugap): grid <= exact+{GRID_TOL:g}: "
        f"{c.grid_ok}/{c.sampled}; WNC agrees: {c.wnc_ok}/{c.sampled}"
    )


def kernel_time(ctrls: Sequence[StateSpace], omega: np.ndarray[Any, Any]) -> float:
    """Time of the table's κ pass alone (``gaptable._kappa_sup``: graph bases per block of
    frequencies, then the blocked kernel over the upper triangle with its running max; no
    Lemma mask), on the table's own grid."""
    symbols = [right_graph_symbol(c) for c in ctrls]
    n = len(ctrls)

    def run() -> None:
        gt._kappa_sup(symbols, omega)

    return best_of(run, MIN_REPEATS if n <= 300 else 1)


def kernel_pairs(n: int) -> int:
    """Pairs the κ kernel evaluates per frequency: the upper triangle in row blocks, i.e.
    n(n+1)/2 (each block also covers its own diagonal square; that excess is ignored)."""
    return n * (n + 1) // 2


# ---------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small smoke-test version (< 30 s)")
    ap.add_argument(
        "--full",
        action="store_true",
        help="run the per-pair baseline over every pair (no sampling)",
    )
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args(argv)
    quick: bool = args.quick
    global MIN_REPEATS
    MIN_REPEATS = 1 if quick else 3
    rng = np.random.default_rng(args.seed)

    n_siso = 60 if quick else 200
    n_sample_siso = None if args.full else (100 if quick else 1500)
    n_sample_f100 = None if args.full else (30 if quick else 300)
    scaling_ns = [50, 100, 200] if quick else [100, 200, 400, 800, 1000, 2000]
    gemm_n = 400 if quick else 1500
    copy_bytes = (64 if quick else 512) * 2**20

    print(
        f"ccert gap-table benchmark  {datetime.datetime.now().isoformat(timespec='seconds')}"
        f"{'  (--quick)' if quick else ''}"
    )
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__},"
        f" {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    print(f"BLAS threads: {blas_threads()}")

    plant_siso = load_system(EXAMPLES / "park_siso_plant_model.json")
    _, f100 = load_controller_set(EXAMPLES / "f100_controllers.json")
    plant_f100 = load_system(EXAMPLES / "f100_plant.json")
    gt.gap_table(park_family(5, np.random.default_rng(0)), plant=plant_siso)  # warm-up

    # 5 (machine side first, so it is measured in the same conditions)
    zgemm = measure_zgemm(gemm_n)
    bw = measure_copy_bandwidth(copy_bytes)
    print("\n[machine]")
    print(f"  numpy complex GEMM {gemm_n}x{gemm_n}: {zgemm:8.1f} GFLOP/s")
    print(f"  numpy copy of {copy_bytes >> 20} MiB:    {bw:8.1f} GB/s (read + write)")

    # 1
    print(f"\n[1] SISO, n = {n_siso}, Park's family with plant model")
    siso_ctrls = park_family(n_siso, rng)
    c_siso, _ = compare("siso", siso_ctrls, plant_siso, n_sample_siso, rng)
    print_comparison(c_siso)

    # 2
    print(f"\n[2] F100, n = {len(f100)} 5x5 PI controllers with plant")
    c_f100, t_f100 = compare("f100", f100, plant_f100, n_sample_f100, rng)
    print_comparison(c_f100)

    # 4 (its n = 1000 point is target 3)
    print("\n[4] scaling over n (SISO with plant model)")
    print(
        f"  {'n':>6} {'pairs':>9} {'time s':>9} {'time/n^2 us':>12} {'pairs/s':>12}"
        f" {'local exp':>10}"
    )
    times: list[float] = []
    tables: dict[int, gt.GapTable] = {}
    for n in scaling_ns:
        ctrls = park_family(n, rng)
        tab, t = timed(partial(gt.gap_table, ctrls, plant=plant_siso))
        pairs = n * (n - 1) // 2
        local = (
            f"{math.log(t / times[-1]) / math.log(n / scaling_ns[len(times) - 1]):10.2f}"
            if times
            else f"{'':10}"
        )
        times.append(t)
        tables[n] = tab
        print(f"  {n:6d} {pairs:9d} {t:9.3f} {1e6 * t / n**2:12.3f} {pairs / t:12,.0f} {local}")
    ns = np.asarray(scaling_ns, dtype=float)
    ts = np.asarray(times)
    slope = float(np.polyfit(np.log(ns), np.log(ts), 1)[0])
    slope_hi = float(np.polyfit(np.log(ns[-3:]), np.log(ts[-3:]), 1)[0])
    print(
        f"  log-log slope: {slope:.2f} over all n, {slope_hi:.2f} over the last three "
        f"(2 = pure pair cost; lower at small n where the O(n) per-controller work "
        f"-- factorizations, exact margins -- still counts)"
    )

    # 3
    print("\n[3] targets")
    if 1000 in tables:
        t1000 = times[scaling_ns.index(1000)]
        v1000 = "PASS" if t1000 < TARGET_SISO_1000_S else "MISS"
        siso_target = f"{v1000}  {t1000:.2f} s < {TARGET_SISO_1000_S:g} s"
    else:
        siso_target = "SKIP (--quick)"
    vf = "PASS" if c_f100.t_table < TARGET_F100_S else "MISS"
    f100_target = f"{vf}  {c_f100.t_table:.2f} s < {TARGET_F100_S:g} s"
    print(f"  SISO 1000-controller table: {siso_target}")
    print(f"  F100 81-controller table:   {f100_target}")

    # 5: the κ kernel against the machine
    print("\n[5] kappa kernel against the machine (kernel alone, table's own grid)")
    n_k = 1000 if 1000 in tables else scaling_ns[-1]
    k_ctrls = tables[n_k].controllers
    F_siso = tables[n_k].omega.size
    tk_siso = kernel_time(k_ctrls, tables[n_k].omega)
    work = kernel_pairs(n_k) * F_siso  # the kernel evaluates the upper triangle at each ω
    gf = work * SISO_FLOPS / tk_siso / 1e9
    t_bw = work * SISO_BYTES_NUMPY / (bw * 1e9)
    t_min = work * SISO_BYTES_MIN / (bw * 1e9)
    print(
        f"  SISO n={n_k}, {F_siso} freqs: kernel {tk_siso:.3f} s of the "
        f"{times[scaling_ns.index(n_k)]:.3f} s table; {work / tk_siso / 1e6:,.0f} M pair-freqs/s"
    )
    print(
        f"    flops: {SISO_FLOPS}/pair/freq -> {gf:.2f} GFLOP/s = "
        f"{100 * gf / zgemm:.1f}% of the measured GEMM rate"
    )
    print(
        f"    bytes: ~{SISO_BYTES_NUMPY}/pair/freq as numpy streams it -> {t_bw:.3f} s at "
        f"{bw:.1f} GB/s ({100 * t_bw / tk_siso:.0f}% of the kernel time is that traffic); "
        f"an unfused kernel's floor ({SISO_BYTES_MIN} B) is {t_min:.3f} s"
    )
    q = f100[0].n_outputs + f100[0].n_inputs
    r, c = f100[0].n_outputs, f100[0].n_inputs
    tk_f100 = kernel_time(f100, t_f100.omega)
    work_f = kernel_pairs(len(f100)) * t_f100.omega.size
    fl = mimo_flops(q, r, c)
    gf_f = work_f * fl / tk_f100 / 1e9
    print(
        f"  F100 n={len(f100)}, {t_f100.omega.size} freqs: kernel {tk_f100:.3f} s of the "
        f"{c_f100.t_table:.3f} s table; {work_f / tk_f100 / 1e6:,.2f} M pair-freqs/s"
    )
    print(
        f"    flops: {fl}/pair/freq (GEMM + Frobenius, sigma_max refinement not counted) -> "
        f"{gf_f:.2f} GFLOP/s = {100 * gf_f / zgemm:.1f}% of the measured GEMM rate"
    )

    print("\nSUMMARY")
    for cmp in (c_siso, c_f100):
        print(
            f"SUMMARY {cmp.label} n={cmp.n}: gap_table {cmp.t_table:.3f} s, per-pair loop "
            f"{cmp.t_loop:.2f} s, ratio {cmp.ratio:.1f}x, "
            f"{cmp.pairs / cmp.t_table:,.0f} vs {1.0 / cmp.t_pair:,.0f} pairs/s"
        )
    print(f"SUMMARY target siso1000: {siso_target}")
    print(f"SUMMARY target f100: {f100_target}")
    print(
        f"SUMMARY scaling: slope {slope:.2f} (last three n: {slope_hi:.2f}), "
        f"time/n^2 at n={scaling_ns[-1]}: {1e6 * times[-1] / scaling_ns[-1] ** 2:.2f} us"
    )
    print(
        f"SUMMARY machine: GEMM {zgemm:.1f} GFLOP/s, copy {bw:.1f} GB/s; kappa kernel "
        f"SISO {gf:.2f} GFLOP/s ({100 * gf / zgemm:.1f}%), F100 {gf_f:.2f} GFLOP/s "
        f"({100 * gf_f / zgemm:.1f}%)"
    )
    n_s = c_siso.sampled + c_f100.sampled
    print(
        f"SUMMARY sanity: grid <= exact+{GRID_TOL:g} {c_siso.grid_ok + c_f100.grid_ok}/{n_s}, "
        f"WNC agrees {c_siso.wnc_ok + c_f100.wnc_ok}/{n_s}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
