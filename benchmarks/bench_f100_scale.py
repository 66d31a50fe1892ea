"""F100-style 5×5 ν-gap tables at scale (issue: 6,196 controllers in minutes).

Run:  python benchmarks/bench_f100_scale.py [--sizes 81,324,1296] [--full] [--quick]
      [--processes 2] [--dense-up-to 1296]

The family is Park §2.6.2's (examples/generate.py ``f100_family``): the F100 PI controller
with K_P(1,1) and K_I(2,2) at ±30 % on an s×s grid (n = s²; ``--full`` adds n = 6,196, the
first 6,196 of a 79×79 grid), with the F100 plant model.  For each n, in this one process
and run, with one BLAS thread:

* ``gap_table`` (one process, the Gram κ kernel of workers/kappa_gram.py);
* the machine's limit for the dense κ kernel: its GEMM flops (``bench_gaptable.mimo_flops``
  per pair and frequency, n(n+1)/2 pairs) at this machine's complex-GEMM rate measured
  here, and the ratio of the table's time to it (below 1: the Gram kernel does fewer flops
  than the dense kernel's GEMM alone);
* up to ``--dense-up-to``, the same table with ``kernel="dense"`` (the slow path) and the
  largest difference of values, with whether the exact flags and WNC outcomes are equal;
* the same table from ``--processes`` worker processes over square tiles (``tile_edges``,
  row-major as the coordinator enqueues them; each process keeps the per-controller data
  of earlier tiles within the workers' 1 GiB cache budget), its speed-up against the
  one-process table, and whether it equals it value for value and flag for flag.

Nothing is asserted: it prints what it measured (speed is for benchmarks, not tests).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: one BLAS thread
os.environ.setdefault("OMP_NUM_THREADS", "1")

import multiprocessing

import numpy as np

from ccert.schemas.documents import load_system, parse_system
from ccert.workers import gaptable as gt
from ccert.workers import table_wnc as tw
from ccert.workers.lti import StateSpace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_gaptable import measure_zgemm, mimo_flops  # noqa: E402
from generate import f100_family  # noqa: E402


def family(n: int) -> list[StateSpace]:
    side = int(np.ceil(np.sqrt(n)))
    return [parse_system(e["system"]) for e in f100_family(points=side)[:n]]


# per worker process, as the workers' CONTROLLER_CACHE (workers/runtime/jobs.py): the
# per-controller data of earlier tiles, least recently used out beyond the same budget
_CACHE: OrderedDict[int, gt.ControllerData] = OrderedDict()
_CACHE_BYTES = 1024 * 2**20
_SET: dict[str, Any] = {}
# controllers per margin job of a MIMO campaign (workers/runtime/jobs.py ``_precompute``)
MARGIN_BLOCK = gt.MARGIN_JOB_CONTROLLERS // 4


def _init(ctrls: list[StateSpace], plant: StateSpace, omega: Any) -> None:
    _SET.update(ctrls=ctrls, plant=plant, omega=omega)


def _data(ks: range) -> list[gt.ControllerData]:
    missing = [k for k in ks if k not in _CACHE]
    if missing:
        new = gt.controller_data(
            [_SET["ctrls"][k] for k in missing], _SET["omega"], plant=_SET["plant"]
        )
        for k, d in zip(missing, new, strict=True):
            _CACHE[k] = d
    for k in ks:
        _CACHE.move_to_end(k)
    while sum(d.nbytes for d in _CACHE.values()) > _CACHE_BYTES:
        _CACHE.popitem(last=False)
    return [_CACHE[k] for k in ks]


def _pivot_bounds(block: tuple[int, int, int]) -> Any:
    """One margin job's part of the pivot bounds (workers/runtime/jobs.py ``_margins``)."""
    k0, k1, pivot = block
    ctrls = _SET["ctrls"]
    at = pivot - k0 if k0 <= pivot < k1 else None
    return tw.pivot_bounds(ctrls[pivot], ctrls[k0:k1], at_pivot=at)


def _tile(job: tuple[int, int, int, int, Any]) -> gt.GapBlock:
    """One square tile, as the workers' ``campaign.gap_chunk`` job computes it."""
    r0, r1, c0, c1, uppers = job
    rows = _data(range(r0, r1))
    om = _SET["omega"]
    if c0 == r0:
        return gt.gap_block(rows, om, rows=r1 - r0, n=r1, row_start=r0, uppers=uppers)
    return gt.gap_tile(rows, _data(range(c0, c1)), om, row_start=r0, uppers=uppers)


def tiled(
    ctrls: list[StateSpace], plant: StateSpace, omega: Any, processes: int
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], int]:
    """The table from square tiles (``tile_edges``) on ``processes`` worker processes."""
    n = len(ctrls)
    q, c = ctrls[0].n_inputs + ctrls[0].n_outputs, ctrls[0].n_inputs
    edges = gt.tile_edges(n, q, c)
    values = np.full((n, n), np.nan)
    exact = np.zeros((n, n), dtype=bool)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=processes, mp_context=ctx, initializer=_init, initargs=(ctrls, plant, omega)
    ) as pool:
        # the pivot bounds in the margin jobs' blocks (workers/runtime/jobs.py ``_margins``),
        # then the tiles row-major, as the coordinator enqueues them once those are stored
        # (service/campaigns/precompute.py)
        u = None
        if tw.triangle_applies(n, q, c):
            pivot = tw.triangle_pivot(n)
            blocks = [(k0, k1, pivot) for k0, k1 in gt.margin_blocks(n, MARGIN_BLOCK)]
            u = np.concatenate(list(pool.map(_pivot_bounds, blocks)))

        def part(r0: int, r1: int, c0: int, c1: int) -> Any:
            if u is None:
                return None
            return u[r0:r1] if c0 == r0 else np.r_[u[r0:r1], u[c0:c1]]

        jobs = [
            (r0, r1, c0, c1, part(r0, r1, c0, c1))
            for k, (r0, r1) in enumerate(edges)
            for c0, c1 in edges[k:]
        ]
        for (r0, r1, c0, c1, _u), blk in zip(jobs, pool.map(_tile, jobs), strict=True):
            values[r0:r1, c0:c1] = blk.nugap
            values[c0:c1, r0:r1] = blk.nugap.T
            exact[r0:r1, c0:c1] = blk.exact
            exact[c0:c1, r0:r1] = blk.exact.T
    return values, exact, len(jobs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="81,324,1296", help="comma-separated n")
    ap.add_argument("--full", action="store_true", help="also n = 6196")
    ap.add_argument("--quick", action="store_true", help="only n = 81")
    ap.add_argument(
        "--processes", type=int, default=2, help="worker processes of the tiled run (0: none)"
    )
    ap.add_argument(
        "--dense-up-to", type=int, default=1296, help="also the dense kernel up to this n"
    )
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")] + ([6196] if args.full else [])
    if args.quick:
        sizes = [81]
    plant = load_system(ROOT / "examples" / "f100_plant.json")
    rate = measure_zgemm(512)
    print(f"load average {os.getloadavg()[0]:.2f}; complex GEMM, one thread: {rate:.1f} GFLOP/s")
    q, r, c = 10, 5, 5
    print(
        f"{'n':>6} {'table s':>9} {'κ-limit s':>10} {'ratio':>6} {'dense s':>8} {'Δ dense':>8} "
        f"{f'{args.processes} procs s':>11} {'tiles':>5} {'speed-up':>8}  equal"
    )
    for n in sizes:
        ctrls = family(n)
        t0 = time.perf_counter()
        T = gt.gap_table(ctrls, plant=plant)
        t1 = time.perf_counter() - t0
        limit = (n * (n + 1) // 2) * T.omega.size * mimo_flops(q, r, c) / (rate * 1e9)
        dense, delta = "-", "-"
        if n <= args.dense_up_to:
            t0 = time.perf_counter()
            D = gt.gap_table(ctrls, plant=plant, kernel="dense")
            dense = f"{time.perf_counter() - t0:.2f}"
            same_flags = np.array_equal(D.exact, T.exact) and np.array_equal(D.wnc, T.wnc)
            delta = f"{np.max(np.abs(D.nugap - T.nugap)):.0e}" + ("" if same_flags else " FLAGS")
        tp, ntiles, same = float("nan"), 0, None
        if args.processes > 0:
            t0 = time.perf_counter()
            values, exact, ntiles = tiled(ctrls, plant, T.omega, args.processes)
            tp = time.perf_counter() - t0
            same = bool(np.array_equal(values, T.nugap) and np.array_equal(exact, T.exact))
        equal = "-" if same is None else ("yes" if same else "NO")
        print(
            f"{n:>6} {t1:>9.2f} {limit:>10.2f} {t1 / limit:>6.2f} {dense:>8} {delta:>8} "
            f"{tp:>11.2f} {ntiles:>5} {t1 / tp:>8.2f}  {equal}",
            flush=True,
        )
        print(
            f"SUMMARY f100 n={n}: table {t1:.1f} s, {args.processes} processes {tp:.1f} s, "
            f"{t1 / limit:.2f}x the dense kappa GEMM limit",
            flush=True,
        )
    print(
        "ratio: the one-process table's time (Gram κ kernel, WNC pass, per-controller data) "
        "over the dense κ kernel's GEMM flops at the measured rate; dense: the same table "
        "with kernel='dense', Δ its largest difference (FLAGS: exact flags or WNC differ); "
        "equal: the tiled table equals the one-process table value for value"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
