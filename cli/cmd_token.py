"""``ccert token create --role team|worker|admin [--label L] [--data-dir DIR | --database-url
URL]``: a new API token, written straight into the coordinator's database (no server needed,
so the first token can be made before anyone can call ``POST /tokens``).

The token is printed alone on stdout, so ``TOKEN=$(ccert token create --role team)`` works;
only its sha256 is stored.  The database is the one ``ccert serve`` would use for the same
options (``$CCERT_DATABASE_URL``, else SQLite under ``$CCERT_DATA_DIR`` or ``ccert-data``);
one that is missing or not at the schema head is refused and left untouched.
"""

from __future__ import annotations

import argparse
import getpass
from pathlib import Path
from typing import Any

from ccert.schemas.api import MAX_LABEL, ROLES
from ccert.schemas.documents import SchemaError


def register(sub: Any) -> None:
    t = sub.add_parser("token", help="API tokens, written directly to the database")
    ts = t.add_subparsers(dest="token_command", required=True, metavar="{create}")
    c = ts.add_parser("create", help="create a token; prints it alone on stdout")
    c.add_argument("--role", required=True, choices=ROLES)
    c.add_argument("--label", help="who or what it is for (kept in the audit log)")
    where = c.add_mutually_exclusive_group()
    where.add_argument(
        "--database-url",
        "--db",
        dest="db",
        metavar="URL",
        help="database URL (default: $CCERT_DATABASE_URL, else SQLite under the data dir)",
    )
    where.add_argument(
        "--data-dir",
        metavar="DIR",
        help="data directory of the embedded SQLite database (default: "
        "$CCERT_DATA_DIR or ccert-data)",
    )
    c.add_argument(
        "--json",
        action="store_true",
        help="print {id, role, label, token} instead of the token alone",
    )
    c.set_defaults(func=cmd_create, human=print_token)


def _actor() -> str:
    try:
        return f"cli:{getpass.getuser()}"
    except Exception:  # no user name in this environment (e.g. a bare container)
        return "cli:token"


def database_url(args: argparse.Namespace) -> str:
    from ccert.service.settings import Settings

    try:
        if args.data_dir is not None:
            return Settings(data_dir=Path(args.data_dir)).url
        return Settings.from_env(database_url=args.db).url
    except ValueError as exc:
        raise SchemaError(f"settings: {exc}") from None


def cmd_create(args: argparse.Namespace) -> dict[str, Any]:
    from sqlalchemy.exc import SQLAlchemyError

    from ccert.service.db.session import DatabaseError, ensure_migrated, make_engine

    if args.role not in ROLES:  # argparse checks it too; this guards direct callers
        raise SchemaError(f"--role: must be one of {', '.join(ROLES)}, got {args.role!r}")
    if args.label is not None and len(args.label) > MAX_LABEL:
        raise SchemaError(f"--label: longer than {MAX_LABEL} characters")
    url = database_url(args)
    try:
        engine = make_engine(url)
    except DatabaseError as exc:
        raise SchemaError(str(exc)) from None
    shown = engine.url.render_as_string(hide_password=True)
    try:
        path = engine.url.database
        if (
            engine.dialect.name == "sqlite"
            and path
            and path != ":memory:"
            and not Path(path).exists()
        ):  # connecting would create an empty file
            raise SchemaError(
                f"no database at {path}: create it with `ccert db upgrade "
                f"--url {shown}` (or `ccert serve --upgrade`)"
            )
        try:
            ensure_migrated(engine)
            from ccert.service.db.session import make_session_factory
            from ccert.service.tokens import create_token

            return dict(create_token(make_session_factory(engine), args.role, args.label, _actor()))
        except DatabaseError as exc:
            raise SchemaError(str(exc)) from None
        except SQLAlchemyError as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise SchemaError(f"cannot write to database {shown}: {first}") from None
    finally:
        engine.dispose()


def print_token(out: dict[str, Any]) -> None:
    print(out["token"])
