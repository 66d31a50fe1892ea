"""``ccert discretize``: a continuous-time campaign or system as the lab's sampled loop.

    ccert discretize CAMPAIGN.yaml --dt 0.01 -o CAMPAIGN_d.json
    ccert discretize TRUTH.json --dt 0.01 -o TRUTH_d.json

Test data bound the sampled loop, so a campaign certified from test data must be discrete
at the test's sample time (service/discretize.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ccert.schemas.documents import SchemaError, load_campaign, load_system


def register(sub: Any) -> None:
    p = sub.add_parser(
        "discretize",
        help="ZOH-discretize a continuous-time campaign or system "
        "at the test's sample time (test data bound the sampled loop)",
    )
    p.add_argument("input", help="campaign or system file (.json/.yaml)")
    p.add_argument("--dt", type=float, required=True, help="sample time of the tests, s")
    p.add_argument("-o", "--out", required=True, help="output file (JSON)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_discretize, human=print_discretize)


def _is_campaign(path: str) -> bool:
    import yaml

    text = Path(path).read_text()
    try:
        doc = json.loads(text) if path.endswith(".json") else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError):
        return False
    return isinstance(doc, dict) and "controllers" in doc and "plant" in doc


def cmd_discretize(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.schemas.lti import from_state_space
    from ccert.service.discretize import discretize_campaign, discretize_system

    try:
        if not Path(args.input).is_file():
            raise SchemaError(f"{args.input}: no such file")
        if _is_campaign(args.input):
            camp = discretize_campaign(load_campaign(args.input), args.dt)
            doc: dict[str, Any] = camp.model_dump(mode="json", exclude_none=True)
            kind, n = "campaign", len(camp.controller_set().controllers)
        else:
            G = discretize_system(load_system(args.input), args.dt)
            doc = from_state_space(G).model_dump(mode="json")
            kind, n = "system", 1
    except ValueError as exc:
        raise SchemaError(f"{args.input}: {exc}") from None
    Path(args.out).write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    return {
        "input": args.input,
        "output": args.out,
        "kind": kind,
        "dt": args.dt,
        "systems": n + (1 if kind == "campaign" else 0),
        "method": "zoh",
    }


def print_discretize(out: dict[str, Any]) -> None:
    print(
        f"{out['kind']} {out['input']} sampled at dt = {out['dt']:g} s (ZOH, "
        f"{out['systems']} systems) → {out['output']}"
    )
