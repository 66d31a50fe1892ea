"""The ``ccert`` command line.

Every user-facing failure is one line on stderr and a non-zero exit:
2 for bad input, 3 for a numerical failure, 1 for anything unexpected;
the HTTP client commands (``ccert campaign``) also exit 2 when the coordinator refuses a
request (4xx), 5 when it cannot be reached or fails, 6 when a wait times out.
No traceback reaches the user (set CCERT_DEBUG=1 to see one).
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from ccert.client_errors import ClientError
from ccert.schemas.documents import SchemaError
from ccert.workers.hinf import NumericalError
from ccert.workers.lti import IncompatibleSystemsError


# Further subcommands live in their own modules (cli/cmd_*.py).  Each has
# register(subparsers), and sets defaults func(args) -> dict (the --json
# output) and optionally human(out) -> None (the plain-text output).
def _command_modules() -> list[Any]:
    from ccert import (
        cmd_analysis,
        cmd_campaign,
        cmd_certify,
        cmd_db,
        cmd_demo,
        cmd_discretize,
        cmd_estimate,
        cmd_lab,
        cmd_project,
        cmd_report,
        cmd_scale,
        cmd_serve,
        cmd_site,
        cmd_token,
        cmd_worker,
    )

    return [
        cmd_analysis,
        cmd_certify,
        cmd_estimate,
        cmd_scale,
        cmd_report,
        cmd_db,
        cmd_serve,
        cmd_demo,
        cmd_campaign,
        cmd_token,
        cmd_project,
        cmd_worker,
        cmd_site,
        cmd_discretize,
        cmd_lab,
    ]


EXIT_BAD_INPUT = 2
EXIT_NUMERICAL = 3


def _print_human(args: argparse.Namespace, out: dict[str, Any]) -> None:
    human: Callable[[dict[str, Any]], None] = args.human
    human(out)


# The module of every subcommand: ``ccert gaps …`` imports only cmd_analysis (about 0.15 s
# of start-up less than registering every module); help and unknown commands import all.
# tests/cli/test_cli.py checks this table against the modules' own registrations.
COMMAND_MODULES = {
    "margin": "cmd_analysis",
    "nugap": "cmd_analysis",
    "gaps": "cmd_analysis",
    "certify": "cmd_certify",
    "verify": "cmd_certify",
    "excite": "cmd_estimate",
    "simulate": "cmd_estimate",
    "estimate": "cmd_estimate",
    "scale": "cmd_scale",
    "report": "cmd_report",
    "db": "cmd_db",
    "serve": "cmd_serve",
    "demo": "cmd_demo",
    "campaign": "cmd_campaign",
    "token": "cmd_token",
    "project": "cmd_project",
    "worker": "cmd_worker",
    "site": "cmd_site",
    "discretize": "cmd_discretize",
    "lab": "cmd_lab",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or of ``command``'s module alone when it is known."""
    ap = argparse.ArgumentParser(prog="ccert", description="controller certification tools")
    sub = ap.add_subparsers(dest="command", required=True)
    if command in COMMAND_MODULES:
        modules = [importlib.import_module(f"ccert.{COMMAND_MODULES[command]}")]
    else:
        modules = _command_modules()
    for module in modules:
        module.register(sub)
    return ap


def _note_cancellations(caught: list[warnings.WarningMessage]) -> None:
    """One stderr line for every transfer function realized with fewer states than its
    denominator's degree (ccert.workers.realization), however many there were."""
    from ccert.schemas.lti import CancellationWarning

    names = []
    for w in caught:
        if issubclass(w.category, CancellationWarning):
            names.append(str(w.message).split(": ", 1)[0])
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    if names:
        shown = ", ".join(names[:3]) + (", …" if len(names) > 3 else "")
        print(
            f"ccert: note: common pole-zero factors cancelled in {len(names)} transfer "
            f"function{'s' if len(names) > 1 else ''} ({shown}); each is realized minimally",
            file=sys.stderr,
        )


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser(words[0] if words else None)
    args = ap.parse_args(words)
    func: Callable[[argparse.Namespace], dict[str, Any]] = args.func
    # what the imports made lives as long as the process: out of the collector's sight, the
    # collections a command's own objects trigger stop re-scanning it (``ccert gaps`` on
    # 1,000 controllers: about 0.2 s of 2.5 s)
    gc.freeze()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("default")
            try:
                out = func(args)
            finally:
                _note_cancellations(caught)
    except (SchemaError, IncompatibleSystemsError) as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    except NumericalError as exc:
        return _fail(f"numerical failure: {exc}", EXIT_NUMERICAL)
    except ClientError as exc:  # the coordinator refused, failed or did not answer
        return _fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    except Exception as exc:
        if os.environ.get("CCERT_DEBUG"):
            raise
        return _fail(f"internal error ({type(exc).__name__}): {exc}", 1)
    code = int(out.pop("_exit", 0))
    raw = out.pop("_stdout", None)  # a command's own stdout text (e.g. CSV)
    try:
        if raw is not None and not args.json:
            sys.stdout.write(raw)
        elif args.json:
            from ccert.tables import json_text

            sys.stdout.write(json_text(out) + "\n")
        else:
            _print_human(args, out)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader went away (e.g. `| head`); not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    return code


def _fail(message: str, code: int) -> int:
    first = message.strip().splitlines()[0] if message.strip() else "error"
    print(f"ccert: error: {first}", file=sys.stderr)
    return code
