"""Live tests against the batch flow on whole campaigns (issue 16).

Run:  python benchmarks/bench_live_campaigns.py [--speed 50] [--periods 8] [--quick]
          [--through-controller]

Starts ``python -m ccert serve`` (SQLite, the embedded router, one worker process) and runs
each campaign to the end twice through its API (tests/live_flow.py): the batch flow (every
proposed test's whole planned record simulated and uploaded) and the live flow (the same
test streamed by ``ccert lab run --speed S``, stopped where the coordinator says).  Both use
Park's standard design with the same period N, periods K, noise (|v| ≤ 1e-4) and seeds.

Campaigns: Park's SISO campaign at α = 0.3 (N = 256) and the sampled Regan 2×2 (N = 2048);
``--quick``: Park's only.  Prints per flow the tests, recorded samples (the test time: what
the lab ran, pre-experiments excluded), decisions, unsound decisions against the truth and
wall time, then the ratio live/batch of the recorded samples in the same run.  A stop saves
at most (K − 1)/(E·K) of a test of E experiments when a bound needs every experiment, and
1 − ((m − 1)·K + 1)/(E·K) with ``--through-controller`` (the campaigns'
estimate_through_controller: m of the p + m experiments bound b(P, C)); the ceiling is
printed beside the ratio.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ccert.workers.excitation import standard_design  # noqa: E402
from tests.live_flow import FlowResult, Served, run_flow, unsound  # noqa: E402

EX = ROOT / "examples"
PRIORS = {"from_model_safety": 3.0, "u_bar": 0.0, "noise_amplitude": 1e-4}


def summary(r: FlowResult, spec: dict[str, object], truth: Path) -> str:
    n = {k: sum(v == k for v in r.decisions.values()) for k in ("certified", "rejected")}
    stops: dict[str, int] = {}
    for t in r.tests:
        rule = t.stop["rule"] if t.stop else "none"
        stops[rule] = stops.get(rule, 0) + 1
    return (
        f"{r.mode:>5}: {len(r.tests):>3} tests, {r.recorded:>8} of {r.planned:>8} samples, "
        f"{n['certified']:>3} certified, {n['rejected']:>3} rejected, "
        f"{len(unsound(r, spec, truth))} unsound, {r.seconds:6.0f} s, stops {stops}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=50.0)
    ap.add_argument("--periods", type=int, default=8, help="K of the lab's design")
    ap.add_argument("--quick", action="store_true", help="Park's SISO campaign only")
    ap.add_argument(
        "--through-controller",
        action="store_true",
        help="create the campaigns with estimate_through_controller (both flows)",
    )
    ap.add_argument("--only-2x2", action="store_true", help="the 2×2 campaign only")
    args = ap.parse_args()
    K = args.periods
    park = json.loads((EX / "park_siso_campaign.json").read_text())
    park["alpha"] = 0.3
    cases = [
        (
            "Park SISO, α = 0.3",
            park,
            EX / "park_siso_plant_true.json",
            standard_design(dt=1.0, n_inputs=2, n_period=256, periods=K, n_pre=256),
        )
    ]
    if not args.quick:
        cases.append(
            (
                "Regan 2×2 sampled, α = 0.15",
                json.loads((EX / "regan_2x2_sampled.json").read_text()),
                EX / "regan_2x2_sampled.truth.json",
                standard_design(dt=0.01, n_inputs=4, n_period=2048, periods=K, n_pre=2048),
            )
        )
    if args.only_2x2:
        cases = cases[1:]
    for _name, spec, _truth, _d in cases:
        spec["estimate_through_controller"] = bool(args.through_controller)
    with tempfile.TemporaryDirectory() as tmp:
        srv = Served(Path(tmp), deployment="benchlive")
        srv.start()
        try:
            for name, spec, truth, d in cases:
                print(
                    f"{name}: standard design, N = {d.n_period}, K = {K}, "
                    f"{d.n_experiments} experiments, speed {args.speed:g}×",
                    flush=True,
                )
                got = {}
                for mode in ("batch", "live"):
                    got[mode] = run_flow(
                        srv,
                        spec,
                        truth=truth,
                        design=d,
                        priors=PRIORS,
                        noise=1e-4,
                        mode=mode,  # type: ignore[arg-type]
                        speed=args.speed,
                    )
                    print("  " + summary(got[mode], spec, truth), flush=True)
                live, batch = got["live"], got["batch"]
                E = d.n_experiments
                m = E // 2 if args.through_controller else E  # p = m here: E = p + m
                ceiling = 1 - ((m - 1) * K + 1) / (E * K)
                print(
                    f"  live/batch recorded samples {live.recorded / batch.recorded:.3f} "
                    f"(saving {1 - live.recorded / batch.recorded:.1%}, ceiling "
                    f"{ceiling:.1%}); same decisions: {live.decisions == batch.decisions}",
                    flush=True,
                )
        finally:
            srv.stop()


if __name__ == "__main__":
    main()
