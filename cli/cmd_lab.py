"""``ccert lab run``: stream a running closed-loop test to the coordinator (live tests).

    ccert lab run CAMPAIGN_ID --controller NAME --design DESIGN.json
                  --simulate-plant P.json --controller-system C.json [--speed X]
                  --config lab.json5 [--connect EP] [--deployment D] [--token-file F]
                  [--priors PRIORS.json] [--margin-floor B] [--until-end] [--batch N]
                  [--stream-id ID]
                  [--noise V] [--noise-kind gaussian|uniform] [--seed S]

The test runs on the simulated rig (``--simulate-plant``: the truth P; ``--controller-system``:
the controller on the rig, in the campaign's coordinates) at ``--speed`` × real time, and its
recorded samples go to the coordinator in numbered batches over Zenoh
(ccert.schemas.lab_stream).  Each reply carries the coordinator's stop rule: the test stops
when it says ``decided`` (more data cannot change the campaign's decisions), ``useless`` (the
planned length is predicted to settle nothing; the reason says what test would) or
``unsafe`` (output growth, or the live margin under the margin floor).  ``--until-end``
records the whole design anyway, except after an ``unsafe`` stop.  At the end the stream becomes an
ordinary test record (the same sha256 storage and estimate job as ``ccert campaign
upload-record``).

``--config`` is the lab's Zenoh client config (the ``lab`` credential: ``ccert serve`` writes
``<data-dir>/zenoh/lab.json5``, a site ``DIR/lab.json5``); the lab's API token (a team token of
the campaign's project) comes from ``--token-file`` or ``$CCERT_LAB_TOKEN``, never the command
line.  A run that was interrupted resumes with the same ``--stream-id`` and arguments: the
simulation is seeded, and the coordinator says which batch it needs next.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import uuid
from pathlib import Path
from typing import Any

from ccert.schemas.documents import SchemaError, format_validation_error

TOKEN_ENV = "CCERT_LAB_TOKEN"


def register(sub: Any) -> None:
    lab = sub.add_parser("lab", help="the lab's side of live tests")
    ls = lab.add_subparsers(dest="lab_command", required=True)
    r = ls.add_parser("run", help="run a test and stream it to the coordinator as it runs")
    r.add_argument("campaign", type=int, metavar="CAMPAIGN_ID")
    r.add_argument("--controller", required=True, help="the tested controller's id")
    r.add_argument("--design", required=True, help="the excitation design (ccert excite --out)")
    r.add_argument(
        "--simulate-plant",
        required=True,
        metavar="P.json",
        help="run the test on the simulated rig with this truth plant",
    )
    r.add_argument(
        "--controller-system",
        required=True,
        metavar="C.json",
        help="the controller on the rig (the campaign's coordinates)",
    )
    r.add_argument("--speed", type=float, default=1.0, help="× real time (default 1)")
    r.add_argument("--batch", type=int, default=None, help="samples per batch (default N/4)")
    r.add_argument("--priors", metavar="PRIORS.json", help="the upload's priors (UploadPriors)")
    r.add_argument("--margin-floor", type=float, default=None, help="stop (unsafe) under this")
    r.add_argument(
        "--until-end",
        action="store_true",
        help="record the whole design even after a decided or useless stop (unsafe stops)",
    )
    r.add_argument("--stream-id", default=None, help="resume this stream (default: a new one)")
    r.add_argument("--noise", type=float, default=0.0, help="rig noise level")
    r.add_argument("--noise-kind", choices=["gaussian", "uniform"], default="uniform")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--config", metavar="lab.json5", help="Zenoh client config (lab credential)")
    r.add_argument("--connect", action="append", metavar="ENDPOINT", help="the router")
    r.add_argument("--deployment", default=os.environ.get("CCERT_DEPLOYMENT", "default"))
    r.add_argument("--token-file", metavar="F", help=f"the lab's API token (or ${TOKEN_ENV})")
    r.add_argument("--timeout", type=float, default=10.0, help="seconds per reply (10)")
    r.add_argument(
        "--retry-for", type=float, default=120.0, help="resend an unanswered request (120 s)"
    )
    r.add_argument(
        "--leave-after",
        type=int,
        default=None,
        metavar="K",
        help="leave the stream open after K batches (as a dropped lab would; resume later)",
    )
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_lab_run, human=print_lab_run)


def _token(token_file: str | None) -> str:
    if token_file is not None:
        try:
            token = Path(token_file).read_text().strip().splitlines()[0:1]
        except OSError as exc:
            raise SchemaError(f"--token-file {token_file}: {exc.strerror}") from None
        if not token or not token[0].strip():
            raise SchemaError(f"--token-file {token_file}: empty")
        return token[0].strip()
    token_env = os.environ.get(TOKEN_ENV, "").strip()
    if not token_env:
        raise SchemaError(f"the lab's API token: give --token-file F or set ${TOKEN_ENV}")
    return token_env


def cmd_lab_run(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np
    import zenoh
    from pydantic import ValidationError

    from ccert.cmd_estimate import load_rig
    from ccert.lab_client import LabError, LabStreamer
    from ccert.schemas.lab_stream import LabOpen
    from ccert.schemas.messages import Keys
    from ccert.schemas.record_meta import RecordMeta
    from ccert.schemas.record_upload import UploadPriors
    from ccert.workers.rig import simulate
    from ccert.workers.runtime.worker import client_config

    if not (math.isfinite(args.speed) and args.speed > 0):
        raise SchemaError("--speed: must be a positive number")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise SchemaError("--noise: must be a non-negative number")
    for name, value, low in (
        ("--timeout", args.timeout, 0.0),
        ("--retry-for", args.retry_for, -1e-300),
    ):
        if not (math.isfinite(value) and value > low):
            raise SchemaError(f"{name}: must be a positive number of seconds")
    if args.leave_after is not None and args.leave_after < 0:
        raise SchemaError("--leave-after: a number of batches, 0 or more")
    if args.config is None and not args.connect:
        raise SchemaError("give --config lab.json5 (the lab credential) or --connect ENDPOINT")
    credential = _token(args.token_file)
    P, C, dm = load_rig(args.simulate_plant, args.controller_system, args.design)
    d = dm.to_design()
    p, m = P.n_outputs, P.n_inputs
    if P.dt is None or abs(P.dt - d.dt) > 1e-12 * d.dt:
        raise SchemaError(
            f"{args.simulate_plant}: a live test runs on a sampled plant with the design's "
            f"dt {d.dt:g}"
        )
    batch = args.batch if args.batch is not None else max(1, d.n_period // 4)
    if batch < 1:
        raise SchemaError("--batch: at least 1 sample")
    priors: dict[str, Any] = {}
    if args.priors is not None:
        try:
            priors = json.loads(Path(args.priors).read_text())
        except (OSError, ValueError) as exc:
            raise SchemaError(f"--priors {args.priors}: {exc}") from None
    try:
        up = UploadPriors.model_validate(priors)
        meta = RecordMeta(
            dt=d.dt,
            controller_id=args.controller,
            output_names=[f"y{i + 1}" for i in range(p)],
            input_names=[f"u{j + 1}" for j in range(m)],
            injected_names=list(d.channel_names),
            design=dm,
            notes=f"live test on the simulated rig: noise {args.noise_kind} {args.noise:g}, "
            f"seed {args.seed}",
        )
        stream_id = args.stream_id or f"lab-{uuid.uuid4().hex}"
        opening = LabOpen(
            credential=credential,
            campaign_id=args.campaign,
            stream_id=stream_id,
            meta=meta,
            priors=up,
            margin_floor=args.margin_floor,
        )
    except ValidationError as exc:
        raise SchemaError(format_validation_error(exc, "lab run")) from None
    except ValueError as exc:
        raise SchemaError(f"lab run: {exc}") from None
    rig = simulate(
        P,
        C,
        d,
        rng=np.random.default_rng(args.seed),
        noise=args.noise,
        noise_kind=args.noise_kind,
        u_bar=max(d.u_max),
    )
    # rows [w, y, u], the experiments one after the other (each K·N samples)
    rows = np.concatenate(
        [np.concatenate([rig.injected[e], rig.measured[e]], axis=1) for e in range(d.n_experiments)]
    )
    try:
        cfg = client_config(args.connect or [], config_file=args.config)
        session = zenoh.open(cfg)
    except (zenoh.ZError, ValueError) as exc:
        raise SchemaError(f"lab run: no Zenoh session: {exc}") from None
    try:
        streamer = LabStreamer(
            session,
            Keys(args.deployment),
            credential,
            timeout=args.timeout,
            retry_for=args.retry_for,
        )
        out = streamer.stream(
            opening,
            rows,
            batch=batch,
            seconds_per_sample=d.dt / args.speed,
            stop_after_batches=args.leave_after,
            until_end=args.until_end,
        )
    except LabError as exc:
        raise SchemaError(f"lab run: {exc}") from None
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return {
        "stream_id": out.stream_id,
        "campaign": args.campaign,
        "controller": args.controller,
        "planned_samples": int(rows.shape[0]),
        "stored_samples": out.samples,
        "batches_sent": out.sent_batches,
        "resent": out.resent,
        "left_open": args.leave_after is not None and out.test is None,
        "stop": out.stop,
        "bound": out.bound,
        "test": out.test,
    }


def print_lab_run(out: dict[str, Any]) -> None:
    print(
        f"stream {out['stream_id']}: {out['stored_samples']} of {out['planned_samples']} "
        f"samples stored ({out['batches_sent']} batches sent, {out['resent']} resent)"
    )
    if out["stop"] is not None:
        print(f"stopped: {out['stop']['rule']}: {out['stop']['reason']}")
    if out["bound"] is not None:
        b = out["bound"]
        print(
            f"bound after {b['periods']} periods: {b['b_lower']:.4g} ≤ b(P,C) ≤ "
            f"{b['b_upper']:.4g} ({b['kind']})"
        )
    if out["test"] is not None:
        t = out["test"]
        print(
            f"recorded as test {t['test_id']} ({t['samples']} samples, sha256 {t['sha256']})"
            + (" (already recorded)" if t["duplicate"] else "")
        )
    elif out["left_open"]:
        print(f"left open: resume with --stream-id {out['stream_id']}")
    else:
        print("no record: the test ended before one whole period")
