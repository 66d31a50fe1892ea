"""Park vs ccert, side by side: tests used and decisions, on the bundled campaigns.

    python benchmarks/bench_campaigns.py [--quick]

Tests are simulated exactly from the truth model (TruthLab), as in Park's
own examples.  Prints one row per (campaign, α, strategy) and the ratio of
tests ccert/park measured in the same run.

Then certification from test data: the same campaign with exact tests (TruthLab) and with
the simulated rig (RigLab: ETFE and the deterministic bound, noise 1e-4, as
``ccert certify --lab rig``), side by side: tests and certified in both columns.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ccert.schemas.campaign import DiagonalScaling
from ccert.schemas.documents import load_campaign, load_system
from ccert.service.offline import resolve_scaling, run_campaign

EX = Path(__file__).resolve().parents[1] / "examples"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="Park SISO only")
    args = ap.parse_args()
    cases = [
        ("Park SISO §2.6.1", "park_siso_campaign.json", "park_siso_plant_true.json", (0.0, 0.3))
    ]
    if not args.quick:
        cases.append(("F100 §2.6.2", "f100_campaign.json", "f100_plant.json", (0.0, 0.02, 0.05)))
    print(
        f"{'campaign':<18} {'α':>5} {'strategy':>8} {'tests':>5} {'cert':>5} {'rej':>5} "
        f"{'undec':>5} {'time s':>7}"
    )
    for name, camp_file, truth_file, alphas in cases:
        campaign = load_campaign(EX / camp_file)
        truth = load_system(EX / truth_file)
        if campaign.scaling == "diagonal":
            ctrls = [e.system.to_state_space() for e in campaign.controller_set().controllers]
            W_i, W_o, _ = resolve_scaling(campaign, campaign.plant.to_state_space(), ctrls)
            assert W_i is not None and W_o is not None
            campaign = campaign.model_copy(
                update={
                    "scaling": DiagonalScaling(W_i=np.diag(W_i).tolist(), W_o=np.diag(W_o).tolist())
                }
            )
        for alpha in alphas:
            counts = {}
            for strategy in ("park", "ccert"):
                t0 = time.perf_counter()
                run = run_campaign(
                    campaign.model_copy(update={"alpha": alpha}), truth, strategy=strategy
                )
                el = time.perf_counter() - t0
                s = run.summary()
                counts[strategy] = s["tests"]
                print(
                    f"{name:<18} {alpha:5.2f} {strategy:>8} {s['tests']:5d} "
                    f"{len(s['certified']):5d} {len(s['rejected']):5d} "
                    f"{len(s['undecided']):5d} {el:7.1f}"
                )
            print(
                f"{'':<18} {'':>5} {'ratio':>8} {counts['ccert'] / counts['park']:5.2f} "
                "(ccert tests / park tests)"
            )
    from_data(args.quick)


def from_data(quick: bool) -> None:
    from ccert.service.rig_lab import RigConfig, RigLab

    cases = [("Park SISO §2.6.1", "park_siso_campaign.json", "park_siso_plant_true.json", 0.3)]
    if not quick:
        cases.append(
            ("Regan 2×2 sampled", "regan_2x2_sampled.json", "regan_2x2_sampled.truth.json", None)
        )
    cfg = RigConfig(n_period=2048, noise=1e-4, seed=0, safety=3.0, on_prior_violation="withdraw")
    print(
        f"\n{'from data':<18} {'α':>5} {'truth tests':>11} {'cert':>5} {'rig tests':>9} "
        f"{'cert':>5} {'cert ratio':>10} {'test ratio':>10}"
    )
    for name, camp_file, truth_file, alpha in cases:
        campaign = load_campaign(EX / camp_file)
        if alpha is not None:
            campaign = campaign.model_copy(update={"alpha": alpha})
        truth = load_system(EX / truth_file)
        exact = run_campaign(campaign, truth).summary()
        rig = run_campaign(
            campaign, truth, lab_factory=lambda t, e, p, m: RigLab(t, e, p, cfg, model=m)
        ).summary()
        nt, nr = len(exact["certified"]), len(rig["certified"])
        print(
            f"{name:<18} {campaign.alpha:5.2f} {exact['tests']:11d} {nt:5d} "
            f"{rig['tests']:9d} {nr:5d} {nr / max(nt, 1):10.2f} "
            f"{rig['tests'] / max(exact['tests'], 1):10.2f}"
        )


if __name__ == "__main__":
    main()
