"""``ccert db upgrade`` (apply the Alembic migrations) and ``ccert db check``."""

from __future__ import annotations

import argparse
import os
from typing import Any

from ccert.schemas.documents import SchemaError


def register(sub: Any) -> None:
    d = sub.add_parser("db", help="database schema: upgrade to the current version, or check it")
    dsub = d.add_subparsers(dest="db_command", required=True, metavar="{upgrade,check}")
    help_url = (
        "database URL (default: $CCERT_DATABASE_URL or sqlite:///ccert.db), e.g. "
        "postgresql+psycopg://user@host/db"
    )
    u = dsub.add_parser("upgrade", help="apply all migrations (to the Alembic head)")
    u.add_argument("--url", help=help_url)
    u.add_argument("--json", action="store_true")
    u.set_defaults(func=cmd_upgrade, human=print_db)
    c = dsub.add_parser("check", help="exit 0 if the schema is at the head, 4 if not")
    c.add_argument("--url", help=help_url)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_check, human=print_db)


def _url(args: argparse.Namespace) -> str:
    from ccert.service.db.session import DEFAULT_URL

    return str(args.url or os.environ.get("CCERT_DATABASE_URL") or DEFAULT_URL)


def _engine(url: str) -> Any:
    from ccert.service.db.session import DatabaseError, make_engine

    try:
        return make_engine(url)
    except DatabaseError as exc:
        raise SchemaError(str(exc)) from None


def _shown(engine: Any) -> str:
    return str(engine.url.render_as_string(hide_password=True))


def _unreachable(engine: Any, exc: Exception) -> SchemaError:
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return SchemaError(f"cannot use database {_shown(engine)}: {first}")


def cmd_upgrade(args: argparse.Namespace) -> dict[str, Any]:
    from sqlalchemy.exc import SQLAlchemyError

    from ccert.service.db.session import current_revision, head_revision, upgrade

    engine = _engine(_url(args))
    try:
        before = current_revision(engine)
        upgrade(engine)
        after = current_revision(engine)
    except SQLAlchemyError as exc:
        raise _unreachable(engine, exc) from None
    finally:
        engine.dispose()
    return {
        "url": _shown(engine),
        "from": before,
        "to": after,
        "head": head_revision(),
        "at_head": after == head_revision(),
        "changed": before != after,
    }


def cmd_check(args: argparse.Namespace) -> dict[str, Any]:
    from sqlalchemy.exc import SQLAlchemyError

    from ccert.service.db.session import current_revision, head_revision

    engine = _engine(_url(args))
    try:
        current = current_revision(engine)
    except SQLAlchemyError as exc:
        raise _unreachable(engine, exc) from None
    finally:
        engine.dispose()
    head = head_revision()
    return {
        "url": _shown(engine),
        "current": current,
        "head": head,
        "at_head": current == head,
        "_exit": 0 if current == head else 4,
    }


def print_db(out: dict[str, Any]) -> None:
    if "to" in out:
        if out["changed"]:
            print(f"{out['url']}: upgraded {out['from'] or 'empty'} -> {out['to']} (head)")
        else:
            print(f"{out['url']}: already at head {out['head']}")
    elif out["at_head"]:
        print(f"{out['url']}: schema at head {out['head']}")
    else:
        print(
            f"{out['url']}: schema {out['current'] or 'empty'} is not at head "
            f"{out['head']}: run `ccert db upgrade`"
        )
