"""``ccert certify`` (offline campaign with a simulated truth) and ``ccert verify``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ccert.schemas.io import SchemaError, load_campaign, load_system


def register(sub: Any) -> None:
    c = sub.add_parser("certify", help="run a campaign offline against a simulated truth plant")
    c.add_argument("campaign", help="campaign file (.json/.yaml)")
    c.add_argument("--simulate-truth", required=True, metavar="P.json",
                   help="truth plant standing in for the lab")
    c.add_argument("--strategy", choices=["park", "ccert"], help="override the campaign's")
    c.add_argument("--certificate", metavar="OUT.json", help="write the certificate here")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_certify, human=print_certify)
    v = sub.add_parser("verify", help="recompute every inequality of a certificate")
    v.add_argument("certificate", help="certificate JSON")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_verify, human=print_verify)


def cmd_certify(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.service.certificate import build_certificate
    from ccert.service.runner import CampaignError, run_campaign

    campaign = load_campaign(args.campaign)
    truth = load_system(args.simulate_truth)
    show = not args.json and sys.stderr.isatty()
    try:
        run = run_campaign(campaign, truth, strategy=args.strategy,
                           progress=(lambda m: print(m, file=sys.stderr)) if show else None)
    except CampaignError as exc:
        raise SchemaError(f"{args.campaign}: {exc}") from None
    out = run.summary()
    if args.certificate:
        cert = build_certificate(run, campaign, truth)
        Path(args.certificate).write_text(json.dumps(cert, indent=1, ensure_ascii=False) + "\n")
        out["certificate"] = str(args.certificate)
    return out


def print_certify(out: dict[str, Any]) -> None:
    print(f"strategy {out['strategy']}, α = {out['alpha']:g}: {out['tests']} tests "
          f"({', '.join(out['tested']) or 'none'})")
    print(f"certified {len(out['certified'])}, rejected {len(out['rejected'])}, "
          f"undecided {len(out['undecided'])}")
    for cid in out["undecided"][:20]:
        print(f"  undecided {cid}: {out['controllers'][cid]['reason']}")
    if out.get("certificate"):
        print(f"certificate: {out['certificate']}")


def cmd_verify(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.service.certificate import verify_certificate

    try:
        doc = json.loads(Path(args.certificate).read_text())
    except OSError as exc:
        raise SchemaError(f"{args.certificate}: cannot read file: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise SchemaError(f"{args.certificate}: invalid JSON at line {exc.lineno}") from None
    if not isinstance(doc, dict):
        raise SchemaError(f"{args.certificate}: a certificate must be a JSON object")
    rep = verify_certificate(doc)
    return {"verified": rep.ok, "checked": rep.checked, "failures": rep.failures,
            "_exit": 0 if rep.ok else 4}


def print_verify(out: dict[str, Any]) -> None:
    if out["verified"]:
        print(f"certificate verified: {out['checked']} numbers and inequalities recomputed")
    else:
        print(f"certificate REJECTED: {len(out['failures'])} of {out['checked']} checks failed")
        for f in out["failures"][:20]:
            print(f"  {f}")
