"""``ccert serve``: the coordinator's HTTP API.

    ccert serve [--db URL | --data-dir DIR] [--host H] [--port N] [--upgrade]
                [--zenoh-listen tcp/127.0.0.1:7447 [--workers N] [--deployment NAME]]

Without ``--zenoh-listen`` every campaign job runs in-process (embedded executor).  With it,
an in-process Zenoh router + job dispatcher listens there and ``--workers N`` local worker
processes are started against it (more can connect: ``python -m ccert.workers.worker
--connect ENDPOINT --deployment NAME --worker-id ID``); the precomputation is then left to
the workers, while the exact gaps / κ bands a request needs are computed in the request
unless a worker claims them first.

Prints the API URL and a new team token on stderr, then serves until interrupted.  The
server refuses an un-migrated database; ``--upgrade`` applies the migrations first.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from ccert.schemas.io import SchemaError


def register(sub: Any) -> None:
    s = sub.add_parser("serve", help="run the coordinator's HTTP API (embedded job execution)")
    s.add_argument("--db", "--database-url", dest="db", metavar="URL",
                   help="database URL (default: $CCERT_DATABASE_URL or SQLite under "
                   "--data-dir)")
    s.add_argument("--data-dir", default=os.environ.get("CCERT_DATA_DIR", "ccert-data"),
                   help="data directory of the embedded SQLite database (default ccert-data)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--upgrade", action="store_true",
                   help="apply the database migrations before starting")
    s.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="serve campaign jobs to Zenoh workers: an in-process router listening "
                   "on ENDPOINT, e.g. tcp/127.0.0.1:7447 (repeatable)")
    s.add_argument("--workers", type=int, default=0, metavar="N",
                   help="local worker processes to start (needs --zenoh-listen; default 0)")
    s.add_argument("--deployment", default=None,
                   help="Zenoh key prefix ccert/<deployment>/ (default: default)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_serve, human=_print_stopped)


def _print_stopped(_out: dict[str, Any]) -> None:
    print("service stopped", file=sys.stderr)


def cmd_serve(args: argparse.Namespace) -> dict[str, Any]:
    import uvicorn

    from ccert.service.api import create_app
    from ccert.service.campaigns import CampaignService
    from ccert.service.db.session import (
        DatabaseError,
        ensure_migrated,
        make_engine,
        make_session_factory,
        upgrade,
    )
    from ccert.service.settings import Settings

    if not 0 <= args.port <= 65535:
        raise SchemaError(f"--port: {args.port} is not a TCP port")
    if args.workers < 0:
        raise SchemaError(f"--workers: {args.workers} must be ≥ 0")
    if args.workers and not args.zenoh_listen:
        raise SchemaError("--workers needs --zenoh-listen (the endpoint they connect to)")
    if args.deployment is not None:
        from ccert.schemas.messages import check_key_chunk

        try:
            check_key_chunk(args.deployment, "--deployment")
        except ValueError as exc:
            raise SchemaError(str(exc)) from None
    try:
        settings = Settings.from_env(
            database_url=args.db, data_dir=Path(args.data_dir),
            zenoh_listen=tuple(args.zenoh_listen) if args.zenoh_listen else None,
            workers=args.workers or None, deployment=args.deployment)
    except ValueError as exc:
        raise SchemaError(f"settings: {exc}") from None
    if settings.database_url is None:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        engine = make_engine(settings.url)
        if args.upgrade:
            upgrade(engine)
        ensure_migrated(engine)
        token = CampaignService(make_session_factory(engine)).create_token(
            "team", "ccert serve", "cli:serve")["token"]
    except DatabaseError as exc:
        raise SchemaError(str(exc)) from None
    finally:
        if "engine" in locals():
            engine.dispose()
    print(f"ccert API: http://{args.host}:{args.port}/api/v1  (docs: /docs)", file=sys.stderr)
    print(f"team token: {token}", file=sys.stderr)
    if settings.zenoh:
        print(f"zenoh: router on {', '.join(settings.zenoh_listen)} (deployment "
              f"{settings.deployment}), {settings.workers} local workers; precompute jobs "
              "run on the workers", file=sys.stderr)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning")
    return {"stopped": True}
