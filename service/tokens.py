"""API tokens: create, list, revoke, authenticate, or store a given one at start-up.  Only
the sha256 is stored, so no listing can ever show a token.

A team token belongs to one project (default ``default``); admin and worker tokens belong
to none.  A token may expire (``expires_at``); a revoked one stays in the table with its
``revoked_at`` (the audit log names who revoked it).

It loads no numerics (only the database models), so ``ccert token create/list/revoke``,
which write straight into the database, call it instead of starting the service.
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.api import MAX_DURATION, MAX_LABEL, ROLES

from . import projects
from .db.models import DEFAULT_PROJECT_NAME, ApiToken, add_audited, audit, hash_token, utcnow
from .db.session import write_transaction
from .errors import BadInput, Conflict, NotFound, Unauthenticated

_UNITS = {"w": 604800, "d": 86400, "h": 3600, "m": 60, "s": 1}
MAX_LIFETIME = timedelta(days=3660)  # about ten years: a longer expiry is a typo


def parse_duration(text: str, what: str = "expires_in") -> timedelta:
    """``90d``, ``12h``, ``1h30m``, ``2w``, ``45s`` → a positive timedelta (at most about
    ten years); :class:`BadInput` naming ``what`` otherwise."""
    bad = BadInput(
        f"{what}: {text[:MAX_DURATION]!r} is not a duration; give e.g. 90d, 12h or 1h30m "
        "(units w, d, h, m, s)"
    )
    if not isinstance(text, str) or len(text) > MAX_DURATION:
        raise bad
    t = text.strip().lower()
    if not re.fullmatch(r"(?:\d{1,9}[wdhms])+", t):
        raise bad
    seconds = sum(int(n) * _UNITS[u] for n, u in re.findall(r"(\d+)([wdhms])", t))
    if seconds <= 0:
        raise BadInput(f"{what}: {text!r} is zero; a token must work for some time")
    if seconds > MAX_LIFETIME.total_seconds():
        raise BadInput(f"{what}: {text!r} is longer than {MAX_LIFETIME.days} days")
    return timedelta(seconds=seconds)


def expiry(
    expires_at: datetime | None, expires_in: str | None, now: datetime | None = None
) -> datetime | None:
    """When a new token stops working: ``expires_at`` (aware, in the future) or now +
    ``expires_in``; neither: never.  :class:`BadInput` for both, a naive or past time."""
    now = now or utcnow()
    if expires_at is not None and expires_in is not None:
        raise BadInput("expires_at, expires_in: give at most one of them")
    if expires_in is not None:
        return now + parse_duration(expires_in)
    if expires_at is None:
        return None
    if expires_at.tzinfo is None or expires_at.utcoffset() is None:
        raise BadInput(
            f"expires_at: {expires_at.isoformat()} has no time zone; give one, "
            "e.g. 2027-01-31T00:00:00Z"
        )
    if expires_at <= now:
        raise BadInput(f"expires_at: {expires_at.isoformat()} is not in the future")
    if expires_at - now > MAX_LIFETIME:
        raise BadInput(f"expires_at: more than {MAX_LIFETIME.days} days from now")
    return expires_at


def _add(
    s: Session,
    token: str,
    role: str,
    label: str | None,
    actor: str,
    project_id: int | None = None,
    expires_at: datetime | None = None,
    project: str | None = None,
) -> int:
    row = ApiToken(
        token_hash=hash_token(token),
        role=role,
        label=label,
        project_id=project_id,
        expires_at=expires_at,
    )
    after: dict[str, Any] = {"role": role, "label": label}
    if project is not None:
        after["project"] = project
    if expires_at is not None:
        after["expires_at"] = expires_at.isoformat()
    return add_audited(s, row, actor=actor, action="token.create", entity="api_token", after=after)


def create_token(
    sf: sessionmaker[Session],
    role: str,
    label: str | None,
    actor: str,
    *,
    project: str | None = None,
    expires_at: datetime | None = None,
    expires_in: str | None = None,
) -> dict[str, Any]:
    """A new random token with ``role`` (audited); ``{id, role, label, project, expires_at,
    token}``.  The token itself is returned once and never stored.

    A team token belongs to ``project`` (default ``default``); naming a project for an
    admin or worker token is refused.  Expiry: :func:`expiry`.  Nothing is stored when
    anything is refused (:class:`BadInput`)."""
    if role not in ROLES:
        raise BadInput(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    if label is not None and len(label) > MAX_LABEL:
        raise BadInput(f"label: longer than {MAX_LABEL} characters")
    if role != "team" and project is not None:
        raise BadInput(f"project: only team tokens belong to a project; {role} tokens have none")
    until = expiry(expires_at, expires_in)
    name = (project if project is not None else DEFAULT_PROJECT_NAME) if role == "team" else None
    token = new_token()
    with write_transaction(sf) as s:
        pid = None if name is None else projects.project_id(s, name)
        tid = _add(s, token, role, label, actor, pid, until, name)
    return {
        "id": tid,
        "role": role,
        "label": label,
        "project": name,
        "expires_at": until,
        "token": token,
    }


def new_token() -> str:
    """A random API token of 32 bytes (43 URL-safe characters) that never begins with ``-``:
    ``ccert … --token -x…`` would be read by argparse as an option, not a value."""
    while True:
        token = secrets.token_urlsafe(32)
        if not token.startswith("-"):
            return token


def ensure_token(
    sf: sessionmaker[Session], token: str, role: str, label: str, actor: str = "bootstrap"
) -> None:
    """Store ``token`` with ``role`` unless it is already known (start-up bootstrap).  A
    known token is left as it is: a revoked bootstrap token stays revoked."""
    if role not in ROLES:
        raise BadInput(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    with write_transaction(sf) as s:
        h = hash_token(token)
        if s.scalars(select(ApiToken).where(ApiToken.token_hash == h)).first() is None:
            pid = projects.project_id(s, DEFAULT_PROJECT_NAME) if role == "team" else None
            _add(s, token, role, label, actor, pid, None, DEFAULT_PROJECT_NAME if pid else None)


def state(row: ApiToken, now: datetime) -> str:
    """``revoked``, ``expired`` (``expires_at <= now``) or ``active``."""
    if row.revoked_at is not None:
        return "revoked"
    if row.expires_at is not None and row.expires_at <= now:
        return "expired"
    return "active"


def _info(row: ApiToken, names: dict[int, str], now: datetime) -> dict[str, Any]:
    return {
        "id": row.id,
        "role": row.role,
        "label": row.label,
        "project": None if row.project_id is None else names.get(row.project_id),
        "created_at": row.created_at,
        "expires_at": row.expires_at,
        "revoked_at": row.revoked_at,
        "state": state(row, now),
    }


def list_tokens(sf: sessionmaker[Session]) -> list[dict[str, Any]]:
    """Every token, oldest first: id, role, label, project, created_at, expires_at,
    revoked_at and state; never the token (only its hash is stored, and not shown)."""
    now = utcnow()
    with sf() as s:
        rows = list(s.scalars(select(ApiToken).order_by(ApiToken.id)))
        names = projects.project_names(s, {r.project_id for r in rows if r.project_id})
        return [_info(r, names, now) for r in rows]


def revoke_token(
    sf: sessionmaker[Session], token_id: int, actor: str, *, caller: int | None = None
) -> tuple[dict[str, Any], bool]:
    """Revoke token ``token_id`` (audited ``token.revoke``): it gets 401 from now on.
    Returns its row and whether it changed; revoking a revoked token changes nothing and
    keeps the first ``revoked_at``.  :class:`NotFound` for an unknown id;
    :class:`Conflict` when ``caller`` (the requesting token's id) revokes itself, which
    would lock an admin out mid-request (the CLI may)."""
    with write_transaction(sf) as s:
        row = s.get(ApiToken, token_id)
        if row is None:
            raise NotFound(f"token {token_id} does not exist")
        if caller is not None and caller == token_id:
            raise Conflict(
                f"token {token_id} is the token of this request; revoke it with another "
                "admin token or `ccert token revoke`"
            )
        changed = row.revoked_at is None
        if changed:
            row.revoked_at = utcnow()
            audit(
                s,
                actor=actor,
                action="token.revoke",
                entity="api_token",
                entity_id=token_id,
                before={"revoked_at": None},
                after={"revoked_at": row.revoked_at.isoformat()},
            )
            s.flush()
        names = projects.project_names(s, {row.project_id} if row.project_id else set())
        return _info(row, names, utcnow()), changed


@dataclass(frozen=True)
class Identity:
    """Who a valid token is: its id, role, label and (team tokens) project."""

    token_id: int
    role: str
    label: str | None
    project_id: int | None
    expires_at: datetime | None = None  # a cached identity is valid until then at most


def authenticate(sf: sessionmaker[Session], token: str) -> Identity:
    """The identity of a bearer token, or :class:`Unauthenticated`.

    The refusal says whether the token is unknown, revoked or expired.  Only the holder of
    that exact token string (256 random bits) can see the difference, and it names nothing
    else (no id, role, label, project or time): a guesser only ever sees "unknown", and a
    legitimate holder learns what to fix.  A team token with no project is refused too
    (migration 0002 gave every team token one; nothing else makes one without)."""
    with sf() as s:
        row = s.scalars(select(ApiToken).where(ApiToken.token_hash == hash_token(token))).first()
        if row is None:
            raise Unauthenticated("unknown token")
        st = state(row, utcnow())
        if st == "revoked":
            raise Unauthenticated("token revoked; ask an admin for a new one")
        if st == "expired":
            raise Unauthenticated("token expired; ask an admin for a new one")
        if row.role == "team" and row.project_id is None:
            raise Unauthenticated("team token without a project; ask an admin for a new one")
        return Identity(row.id, row.role, row.label, row.project_id, row.expires_at)
