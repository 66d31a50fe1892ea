"""``ccert serve``: the coordinator's HTTP API (embedded mode: jobs run in-process).

    ccert serve [--db URL | --data-dir DIR] [--host H] [--port N] [--upgrade]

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
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_serve)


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
    settings = Settings.from_env(database_url=args.db, data_dir=Path(args.data_dir))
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
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning")
    return {"stopped": True}
