"""``ccert report``: run a campaign offline against a simulated truth and write its report."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ccert.schemas.io import SchemaError, load_campaign, load_system


def register(sub: Any) -> None:
    r = sub.add_parser("report", help="run a campaign offline and write an HTML report")
    r.add_argument("campaign", help="campaign file (.json/.yaml)")
    r.add_argument("--simulate-truth", required=True, metavar="P.json",
                   help="truth plant standing in for the lab")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="directory for report.html and its PNGs (created)")
    r.add_argument("--strategy", choices=["park", "ccert"], help="override the campaign's")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_report, human=print_report)


def cmd_report(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.service.report import write_report
    from ccert.service.runner import CampaignError, run_campaign

    campaign = load_campaign(args.campaign)
    truth = load_system(args.simulate_truth)
    show = not args.json and sys.stderr.isatty()
    try:
        run = run_campaign(campaign, truth, strategy=args.strategy,
                           progress=(lambda m: print(m, file=sys.stderr)) if show else None)
    except CampaignError as exc:
        raise SchemaError(f"{args.campaign}: {exc}") from None
    try:
        path = write_report(run, campaign, args.out)
    except OSError as exc:
        raise SchemaError(f"{args.out}: cannot write the report: {exc.strerror}") from None
    s = run.summary()
    return {"report": str(path), "tests": s["tests"], "certified": len(s["certified"]),
            "rejected": len(s["rejected"]), "undecided": len(s["undecided"]),
            "strategy": s["strategy"], "alpha": s["alpha"]}


def print_report(out: dict[str, Any]) -> None:
    print(f"strategy {out['strategy']}, α = {out['alpha']:g}: {out['tests']} tests; "
          f"certified {out['certified']}, rejected {out['rejected']}, "
          f"undecided {out['undecided']}")
    print(out["report"])
