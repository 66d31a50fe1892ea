"""``ccert token create|list|revoke`` and ``ccert project create|list`` (issue 13), through
``ccert.cli.main`` in this process on a migrated database (SQLite; the main flow on
PostgreSQL too).  What the commands write is read back with the service layer that the
coordinator authenticates with (``ccert.service.tokens.authenticate``)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from ccert.service import tokens
from ccert.service.db import AuditLog, make_engine, make_session_factory
from ccert.service.db.models import ApiToken, hash_token
from ccert.service.errors import Unauthenticated
from tests.helpers import PgServer, ccert_here, migrated_url, row_counts

LATER = (datetime.now(UTC) + timedelta(days=30)).replace(microsecond=0)


@pytest.fixture(scope="module")
def sqlite_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("token-cli")
    migrated_url("sqlite", tmp, None)  # tmp/ccert.db, so --data-dir tmp finds it
    return tmp


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request: pytest.FixtureRequest, sqlite_dir: Path) -> list[str]:
    """The database options of a migrated database."""
    if request.param == "sqlite":
        return ["--data-dir", str(sqlite_dir)]
    pg: PgServer = request.getfixturevalue("pg_server")
    return ["--database-url", migrated_url("postgresql", sqlite_dir, pg)]


def url_of(db: list[str]) -> str:
    return f"sqlite:///{db[1]}/ccert.db" if db[0] == "--data-dir" else db[1]


def ok(*args: str) -> str:
    p = ccert_here(*args)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    return p.stdout


def refused(*args: str) -> str:
    """The one-line message of a refusal (exit 2, nothing on stdout, no traceback)."""
    p = ccert_here(*args)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert p.stdout == "" and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    if not p.stderr.startswith("usage: "):
        assert len(lines) == 1 and lines[0].startswith("ccert: error: "), p.stderr
    return lines[-1]


@pytest.fixture
def sessions(db: list[str]) -> Iterator[Any]:
    engine = make_engine(url_of(db))
    yield make_session_factory(engine)
    engine.dispose()


def row_of(sf: Any, token: str) -> ApiToken:
    with sf() as s:
        row: ApiToken = s.scalars(
            select(ApiToken).where(ApiToken.token_hash == hash_token(token))
        ).one()
        return row


def test_create_list_revoke(db: list[str], sessions: Any) -> None:
    out = ok("project", "create", "lab-a", *db)
    assert out.startswith("project lab-a (id ") and out.endswith(" created\n")
    # --project: the team token is lab-a's
    team = ok("token", "create", "--role", "team", "--project", "lab-a", "--label", "rig", *db)
    team = team.removesuffix("\n")
    assert len(team) >= 40 and " " not in team
    lab_a = next(
        p["id"]
        for p in json.loads(ok("project", "list", "--json", *db))["projects"]
        if p["name"] == "lab-a"
    )
    who = tokens.authenticate(sessions, team)
    row = row_of(sessions, team)
    assert (row.role, row.label, row.expires_at, row.project_id) == ("team", "rig", None, lab_a)
    assert lab_a != 1 and who.project_id == lab_a
    # no --project: a team token is the default project's; admin and worker: none
    plain = ok("token", "create", "--role", "team", *db).strip()
    assert row_of(sessions, plain).project_id == 1
    worker = json.loads(ok("token", "create", "--role", "worker", "--json", *db))
    assert worker["project"] is None and worker["expires_at"] is None
    # --expires-in and --expires-at
    soon = json.loads(ok("token", "create", "--role", "team", "--expires-in", "2h", "--json", *db))
    left = datetime.fromisoformat(soon["expires_at"]) - datetime.now(UTC)
    assert timedelta(minutes=119) < left <= timedelta(hours=2)
    assert row_of(sessions, soon["token"]).expires_at == datetime.fromisoformat(soon["expires_at"])
    at = ok("token", "create", "--role", "admin", "--expires-at", LATER.isoformat(), *db)
    assert row_of(sessions, at.strip()).expires_at == LATER
    tokens.authenticate(sessions, soon["token"])  # not yet expired: it works
    # list: every token, never a secret nor a hash
    listed = json.loads(ok("token", "list", "--json", *db))["tokens"]
    text = ok("token", "list", *db)
    for secret in (team, plain, worker["token"], soon["token"], at.strip()):
        assert secret not in text and secret not in json.dumps(listed)
        assert hash_token(secret) not in text and hash_token(secret) not in json.dumps(listed)
    mine = next(t for t in listed if t["id"] == row.id)
    assert (mine["role"], mine["label"], mine["project"], mine["state"]) == (
        "team",
        "rig",
        "lab-a",
        "active",
    )
    assert mine["revoked_at"] is None and mine["created_at"]
    header = text.splitlines()[0].split()
    assert header == ["ID", "ROLE", "LABEL", "PROJECT", "CREATED", "EXPIRES", "REVOKED", "STATE"]
    line = next(x for x in text.splitlines()[1:] if x.split()[0] == str(row.id))
    assert "rig" in line and "lab-a" in line and line.split()[-1] == "active"
    # revoke: 401 from now on; again: nothing changes; the audit log has one entry
    out = ok("token", "revoke", str(row.id), *db)
    assert out.startswith(f"token {row.id} (team, rig) revoked at ")
    with pytest.raises(Unauthenticated, match="revoked"):
        tokens.authenticate(sessions, team)
    again = json.loads(ok("token", "revoke", str(row.id), "--json", *db))
    assert again["changed"] is False and again["state"] == "revoked"
    assert ok("token", "revoke", str(row.id), *db).endswith("; nothing changed\n")
    with sessions() as s:
        revokes = s.scalars(
            select(AuditLog).where(
                AuditLog.action == "token.revoke", AuditLog.entity_id == str(row.id)
            )
        ).all()
        created = s.scalars(
            select(AuditLog).where(
                AuditLog.action == "token.create", AuditLog.entity_id == str(row.id)
            )
        ).one()
    assert len(revokes) == 1 and revokes[0].actor.startswith("cli:")
    assert created.after == {"role": "team", "label": "rig", "project": "lab-a"}
    assert f"{row.id}" in ok("token", "list", *db) and "revoked" in ok("token", "list", *db)
    # projects: listed with their campaigns and active team tokens
    projects = {p["name"]: p for p in json.loads(ok("project", "list", "--json", *db))["projects"]}
    assert projects["lab-a"]["team_tokens"] == 0  # its only team token is revoked
    assert projects["default"]["id"] == 1 and projects["default"]["team_tokens"] >= 2
    assert "lab-a" in ok("project", "list", *db)


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["token", "create", "--role", "team", "--project", "nope"], "no project named 'nope'"),
        (["token", "create", "--role", "worker", "--project", "default"], "only team tokens"),
        (["token", "create", "--role", "admin", "--project", "default"], "only team tokens"),
        (["token", "create", "--role", "team", "--expires-in", "soon"], "--expires-in: 'soon'"),
        (["token", "create", "--role", "team", "--expires-in", "1y"], "is not a duration"),
        (["token", "create", "--role", "team", "--expires-in", "0d"], "is zero"),
        (["token", "create", "--role", "team", "--expires-in", "9999w"], "longer than"),
        (["token", "create", "--role", "team", "--expires-at", "tomorrow"], "not an ISO 8601"),
        (
            ["token", "create", "--role", "team", "--expires-at", "2020-01-01T00:00:00Z"],
            "--expires-at: 2020-01-01T00:00:00+00:00 is not in the future",
        ),
        (
            ["token", "create", "--role", "team", "--expires-at", "2099-01-01T00:00:00"],
            "has no time zone",
        ),
        (
            ["token", "create", "--role", "team", "--expires-in", "1d", "--expires-at", "x"],
            "not allowed with argument",
        ),
        (["token", "revoke", "999999"], "token 999999 does not exist"),
        (["token", "revoke", "abc"], "not a token id: 'abc'"),
        (["token", "revoke", "0"], "not a token id: '0'"),
        (["project", "create", "default"], "a project named 'default' exists already"),
        (["project", "create", "two words"], "is not a project name"),
        (["project", "create", "x" * 101], "longer than 100"),
    ],
)
def test_bad_input_is_refused_and_stores_nothing(
    sqlite_dir: Path, args: list[str], word: str
) -> None:
    url = f"sqlite:///{sqlite_dir}/ccert.db"
    before = row_counts(url)
    msg = refused(*args, "--data-dir", str(sqlite_dir))
    assert word in msg, msg
    assert row_counts(url) == before


def test_a_missing_database_is_refused(tmp_path: Path) -> None:
    for args in (["token", "list"], ["token", "revoke", "1"], ["project", "list"]):
        msg = refused(*args, "--data-dir", str(tmp_path))
        assert "no database at" in msg and "ccert db upgrade" in msg
    assert list(tmp_path.iterdir()) == []


def test_a_new_token_never_begins_with_a_dash(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--token -x…`` is an option to argparse: a token beginning with ``-`` failed
    ``ccert campaign controllers`` in CI (1 draw in 64), so such draws are drawn again."""
    draws = iter(["-first", "-second", "third"])
    monkeypatch.setattr(tokens.secrets, "token_urlsafe", lambda n: next(draws))
    assert tokens.new_token() == "third"
    monkeypatch.undo()
    fresh = [tokens.new_token() for _ in range(2000)]
    assert not any(t.startswith("-") for t in fresh)
    assert {len(t) for t in fresh} == {43}
