"""``ccert gaps`` at 1,000 SISO controllers: end to end against the in-process table, and the
table against a plain numpy chordal-distance grid.

Run:  python benchmarks/bench_cli_gaps.py [--n 1000] [--quick]

In this one run, on this machine, with one BLAS thread:

* the in-process ``gap_table`` of Park's family on n controllers (best of 3);
* ``python -m ccert gaps SET.json`` as a user runs it: the default (summarized) output,
  ``--out table.npz`` and ``--json``, each as a subprocess (start-up, loading, output
  included), and its ratio to the in-process table (the issue's target: ≤ 1.5×);
* a plain numpy chordal-distance grid on 400 frequencies (max over ω of
  |c_i − c_j| / √((1 + |c_i|²)(1 + |c_j|²)) for all pairs, no WNC, no exact flags), and the
  table's ratio to it (the issue's target: ≤ 0.5×).

Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: one BLAS thread

import numpy as np

from ccert.schemas.lti import from_state_space
from ccert.workers.gaptable import gap_table
from ccert.workers.lti import StateSpace

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_gaptable import park_family


def best(fn: Any, repeat: int = 3) -> float:
    out = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return float(out)


def chordal_grid(ctrls: list[StateSpace], n_omega: int = 400) -> np.ndarray[Any, Any]:
    """The plain baseline: first-order c(z) = C B/(z − A) + D on 400 points of the circle."""
    z = np.exp(1j * np.linspace(0, np.pi, n_omega))
    A, B, C, D = (np.array([float(getattr(c, k)[0, 0]) for c in ctrls]) for k in "ABCD")
    g = (C * B)[:, None] / (z[None, :] - A[:, None]) + D[:, None]
    nrm = np.sqrt(1 + np.abs(g) ** 2)
    kmax = np.zeros((len(ctrls), len(ctrls)))
    for f in range(n_omega):
        gf, nf = g[:, f], nrm[:, f]
        np.maximum(kmax, np.abs(gf[:, None] - gf[None, :]) / (nf[:, None] * nf[None, :]), out=kmax)
    return kmax


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="n = 200, one repetition")
    args = ap.parse_args(argv)
    n = 200 if args.quick else args.n
    repeat = 1 if args.quick else 5
    ctrls = park_family(n, np.random.default_rng(0))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "set.json"
        doc = {
            "controllers": [
                {"id": f"c{k}", "system": from_state_space(c).model_dump(mode="json")}
                for k, c in enumerate(ctrls)
            ]
        }
        path.write_text(json.dumps(doc))
        runs = {
            "default output": [],
            "--out table.npz": ["--out", str(Path(tmp) / "table.npz")],
            "--json": ["--json"],
        }

        def cli(extra: list[str]) -> None:
            cmd = [sys.executable, "-m", "ccert", "gaps", str(path), "--progress", "none"]
            subprocess.run(
                [*cmd, *extra],
                env=env,
                check=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

        # interleaved rounds, the best of each: this shared machine's speed drifts by ±20 %
        # over seconds, and a drift between two separate series would show as a ratio
        work: dict[str, Any] = {
            "table": lambda: gap_table(ctrls),
            "grid": lambda: chordal_grid(ctrls),
            **{name: (lambda extra=extra: cli(extra)) for name, extra in runs.items()},
        }
        t = dict.fromkeys(work, np.inf)
        for _ in range(repeat):
            for name, fn in work.items():
                t[name] = min(t[name], best(fn, 1))
    print(f"n = {n} SISO controllers (Park's family), one BLAS thread, best of {repeat} rounds")
    print(f"  in-process gap_table:              {t['table']:7.2f} s")
    print(
        f"  plain numpy chordal grid, 400 ω:   {t['grid']:7.2f} s   table / grid = "
        f"{t['table'] / t['grid']:.2f} (target ≤ 0.5)"
    )
    for name in runs:
        print(
            f"  ccert gaps, {name + ':':<22} {t[name]:7.2f} s   / table = "
            f"{t[name] / t['table']:.2f} (target ≤ 1.5)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
