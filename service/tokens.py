"""API tokens: create one, or store a given one at start-up.  Only the sha256 is stored.

It loads no numerics (only the database models), so ``ccert token create``, which writes
straight into the database, calls it instead of starting the service.
"""

from __future__ import annotations

import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.api import MAX_LABEL, ROLES

from .db.models import ApiToken, add_audited, hash_token
from .db.session import write_transaction
from .errors import BadInput


def _add(s: Session, token: str, role: str, label: str | None, actor: str) -> int:
    row = ApiToken(token_hash=hash_token(token), role=role, label=label)
    after = {"role": role, "label": label}
    return add_audited(s, row, actor=actor, action="token.create", entity="api_token", after=after)


def create_token(
    sf: sessionmaker[Session], role: str, label: str | None, actor: str
) -> dict[str, int | str | None]:
    """A new random token with ``role`` (audited); ``{id, role, label, token}``.  The token
    itself is returned once and never stored."""
    if role not in ROLES:
        raise BadInput(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    if label is not None and len(label) > MAX_LABEL:
        raise BadInput(f"label: longer than {MAX_LABEL} characters")
    token = secrets.token_urlsafe(32)
    with write_transaction(sf) as s:
        tid = _add(s, token, role, label, actor)
    return {"id": tid, "role": role, "label": label, "token": token}


def ensure_token(
    sf: sessionmaker[Session], token: str, role: str, label: str, actor: str = "bootstrap"
) -> None:
    """Store ``token`` with ``role`` unless it is already known (start-up bootstrap)."""
    if role not in ROLES:
        raise BadInput(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    with write_transaction(sf) as s:
        h = hash_token(token)
        if s.scalars(select(ApiToken).where(ApiToken.token_hash == h)).first() is None:
            _add(s, token, role, label, actor)
