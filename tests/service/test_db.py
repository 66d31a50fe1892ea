"""Database layer: migrations on SQLite and PostgreSQL, the migrated-check, the models.

Every test runs against a temporary SQLite file and a real PostgreSQL.  The PostgreSQL
server is the one named by CCERT_TEST_DATABASE_URL (default: trust auth on 127.0.0.1:5432,
database ``test``); each test session creates its own ``ccert_test_<random>`` databases and
drops them at the end.  The PostgreSQL variants are skipped only if the server is unreachable.
"""

from __future__ import annotations

import argparse
import hashlib
import os
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import func, inspect, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.documents import SchemaError
from ccert.service.db import (
    AuditLog,
    Base,
    Campaign,
    Controller,
    GapTableChunk,
    Job,
    NotMigratedError,
    TestBlob,
    TestRecord,
    current_revision,
    ensure_migrated,
    hash_token,
    head_revision,
    make_engine,
    make_session_factory,
    store_test_record,
    upgrade,
)
from ccert.service.db.models import ApiToken, floor_float32
from tests.helpers import PgServer

# --------------------------------------------------------------------------- fixtures
# pg_server: tests/conftest.py; backend, engine, sessions, pg_migrated_url: tests/service/conftest.py


@pytest.fixture
def empty_url(backend: str, request: pytest.FixtureRequest, tmp_path) -> str:  # type: ignore[no-untyped-def]
    """A URL of a fresh, empty (un-migrated) database."""
    if backend == "sqlite":
        return f"sqlite:///{tmp_path / 'empty.db'}"
    server: PgServer = request.getfixturevalue("pg_server")
    return server.create()


def make_campaign(sf: Callable[[], Session], n_controllers: int = 2) -> tuple[int, list[int]]:
    with sf() as s, s.begin():
        c = Campaign(name="park-siso", spec={"alpha": 0.1}, alpha=0.1, strategy="park")
        s.add(c)
        s.flush()
        ctrls = [
            Controller(
                campaign_id=c.id,
                name=f"C{i}",
                index=i,
                system={"A": [[-1.0]], "B": [[1.0]], "C": [[1.0]], "D": [[0.0]]},
            )
            for i in range(n_controllers)
        ]
        s.add_all(ctrls)
        s.flush()
        return c.id, [k.id for k in ctrls]


# --------------------------------------------------------------------------- migrations


def test_migrations_upgrade_an_empty_database_and_match_the_models(empty_url: str) -> None:
    eng = make_engine(empty_url)
    try:
        assert current_revision(eng) is None
        upgrade(eng)
        assert current_revision(eng) == head_revision()
        tables = set(inspect(eng).get_table_names())
        assert {t.name for t in Base.metadata.sorted_tables} <= tables
        # `alembic check`: no drift between the head schema and the models
        with eng.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
        upgrade(eng)  # idempotent
        assert ensure_migrated(eng) == head_revision()
    finally:
        eng.dispose()


def test_unmigrated_database_is_refused_with_a_clear_error(empty_url: str) -> None:
    eng = make_engine(empty_url)
    try:
        with pytest.raises(NotMigratedError, match=r"empty .*ccert db upgrade"):
            ensure_migrated(eng)
        with eng.begin() as conn:  # a database at an unknown revision is refused too
            conn.execute(text("CREATE TABLE alembic_version (version_num VARCHAR(32))"))
            conn.execute(text("INSERT INTO alembic_version VALUES ('deadbeef')"))
        with pytest.raises(NotMigratedError, match="at deadbeef"):
            ensure_migrated(eng)
    finally:
        eng.dispose()


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path) -> None:  # type: ignore[no-untyped-def]
    eng = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with eng.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    eng.dispose()


def test_begin_immediate_takes_the_sqlite_write_lock_up_front(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import sqlite3

    from ccert.service.db import begin_immediate

    path = tmp_path / "lock.db"
    eng = make_engine(f"sqlite:///{path}")
    upgrade(eng)
    sf = make_session_factory(eng)
    with sf() as s, s.begin():
        begin_immediate(s)
        s.execute(select(func.count()).select_from(Job))  # a read only, yet the lock is held
        other = sqlite3.connect(path, timeout=0, isolation_level=None)
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            other.execute("BEGIN IMMEDIATE")
        other.close()
    eng.dispose()


# --------------------------------------------------------------------------- CLI


def _run_cli(*argv: str) -> dict:  # type: ignore[type-arg]
    from ccert import cmd_db

    ap = argparse.ArgumentParser()
    cmd_db.register(ap.add_subparsers(dest="command"))
    args = ap.parse_args(list(argv))
    out: dict = args.func(args)  # type: ignore[type-arg]
    args.human(dict(out))  # the plain-text printer accepts it
    return out


def test_cli_db_check_and_upgrade(empty_url: str) -> None:
    out = _run_cli("db", "check", "--url", empty_url)
    assert out["current"] is None and out["at_head"] is False and out["_exit"] == 4
    out = _run_cli("db", "upgrade", "--url", empty_url)
    assert out["changed"] and out["from"] is None and out["to"] == head_revision()
    out = _run_cli("db", "upgrade", "--url", empty_url)
    assert not out["changed"] and out["at_head"]
    out = _run_cli("db", "check", "--url", empty_url)
    assert out["at_head"] and out["_exit"] == 0


@pytest.mark.parametrize(
    "url",
    [
        "mysql://x@y/z",
        "not a url",
        "sqlite:////nonexistent/dir/x.db",
        "postgresql+psycopg://postgres@127.0.0.1:1/nope",
    ],
)
def test_cli_db_bad_url_is_a_one_line_schema_error(url: str) -> None:
    with pytest.raises(SchemaError) as ei:
        _run_cli("db", "check", "--url", url)
    assert "\n" not in str(ei.value) and str(ei.value)


# --------------------------------------------------------------------------- models


def test_test_records_are_stored_once_by_sha256(sessions: sessionmaker[Session]) -> None:
    cid, (k0, _k1) = make_campaign(sessions)
    raw = os.urandom(4096)
    with sessions() as s, s.begin():
        r1, new1 = store_test_record(
            s,
            campaign_id=cid,
            controller_id=k0,
            raw=raw,
            meta={"samples": 2048},
            idempotency_key="upload-1",
        )
    with sessions() as s, s.begin():  # the same bytes uploaded again
        r2, new2 = store_test_record(s, campaign_id=cid, controller_id=k0, raw=raw)
    with sessions() as s, s.begin():  # the same idempotency key, even with other bytes
        r3, new3 = store_test_record(
            s, campaign_id=cid, controller_id=k0, raw=b"other", idempotency_key="upload-1"
        )
    assert new1 and not new2 and not new3 and r1.id == r2.id == r3.id
    cid2, (k2, _) = make_campaign(sessions)
    with sessions() as s, s.begin():  # another campaign: a new record, the same blob
        r4, new4 = store_test_record(s, campaign_id=cid2, controller_id=k2, raw=raw)
    assert new4 and r4.id != r1.id
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(TestBlob)) == 1
        assert s.scalar(select(func.count()).select_from(TestRecord)) == 2
        blob = s.get(TestBlob, hashlib.sha256(raw).hexdigest())
        assert blob is not None and blob.content == raw and blob.size == 4096
        n_audit = s.scalar(
            select(func.count())
            .select_from(AuditLog)
            .where(AuditLog.action == "test_record.create")
        )
        assert n_audit == 2


def test_gap_table_chunk_round_trips_values_and_exact_flags(
    sessions: sessionmaker[Session],
) -> None:
    cid, _ = make_campaign(sessions)
    rng = np.random.default_rng(0)
    vals = rng.random((37, 53))
    vals[3, 4] = np.nan
    exact = rng.random((37, 53)) < 0.1
    with sessions() as s, s.begin():
        s.add(
            GapTableChunk.pack(campaign_id=cid, row_start=0, col_start=53, values=vals, exact=exact)
        )
    with sessions() as s:
        ch = s.scalars(select(GapTableChunk)).one()
        v, e = ch.unpack()
    assert (ch.row_stop, ch.col_stop) == (37, 106)
    assert ch.encoding == "f4le-floor+bits" and len(ch.values) == 4 * 37 * 53
    # float32, rounded down: still lower bounds, within one float32 ulp
    ok = ~np.isnan(vals)
    assert np.isnan(v[3, 4]) and np.array_equal(np.isnan(v), ~ok)
    assert np.all(v[ok] <= vals[ok])
    assert np.all(vals[ok] - v[ok] <= vals[ok] * 2.0**-23)
    assert np.array_equal(v, v.astype(np.float32).astype(float), equal_nan=True)
    np.testing.assert_array_equal(e, exact)
    assert len(ch.exact_flags) == (37 * 53 + 7) // 8  # one bit per pair
    with pytest.raises(IntegrityError), sessions() as s, s.begin():  # one row per block
        s.add(
            GapTableChunk.pack(campaign_id=cid, row_start=0, col_start=53, values=vals, exact=exact)
        )


def test_gap_table_chunks_in_the_older_float64_encoding_still_read(
    sessions: sessionmaker[Session],
) -> None:
    cid, _ = make_campaign(sessions)
    vals = np.random.default_rng(1).random((4, 6))
    exact = np.eye(4, 6, dtype=bool)
    with sessions() as s, s.begin():
        s.add(
            GapTableChunk(
                campaign_id=cid,
                row_start=2,
                row_stop=6,
                col_start=0,
                col_stop=6,
                encoding="f8le-rowmajor+bits",
                values=vals.astype("<f8").tobytes(),
                exact_flags=np.packbits(exact.ravel()).tobytes(),
            )
        )
    with sessions() as s:
        v, e = s.scalars(select(GapTableChunk)).one().unpack()
    np.testing.assert_array_equal(v, vals)  # bit for bit
    np.testing.assert_array_equal(e, exact)
    with sessions() as s, s.begin():
        s.scalars(select(GapTableChunk)).one().encoding = "f2le"
    with sessions() as s, pytest.raises(ValueError, match="unknown gap chunk encoding 'f2le'"):
        s.scalars(select(GapTableChunk)).one().unpack()


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=0.0, max_value=1.0, allow_subnormal=True))
def test_floor_float32_is_the_largest_float32_not_above(x: float) -> None:
    f = floor_float32(np.array([x]))[0]
    assert f.dtype == np.float32 and float(f) <= x
    assert float(np.nextafter(f, np.float32(np.inf))) > x  # the next float32 is above


def test_foreign_keys_are_enforced(sessions: sessionmaker[Session]) -> None:
    with pytest.raises(IntegrityError), sessions() as s, s.begin():
        s.add(Controller(campaign_id=999, name="C", index=0, system={}))


def test_datetimes_are_aware_utc_and_json_round_trips(sessions: sessionmaker[Session]) -> None:
    t = datetime(2024, 5, 1, 12, 0, 0, 123456, tzinfo=UTC)
    spec = {"alpha": 0.1, "controllers": ["C0", "C1"], "nested": {"x": [1.5, None, True]}}
    with sessions() as s, s.begin():
        c = Campaign(name="x", spec=spec, created_at=t + timedelta(hours=0))
        s.add(c)
        s.add(ApiToken(token_hash=hash_token("secret"), role="team"))
    with sessions() as s:
        got = s.scalars(select(Campaign)).one()
        assert got.created_at == t and got.created_at.tzinfo is not None
        assert got.spec == spec
        tok = s.scalars(select(ApiToken)).one()
        assert tok.token_hash == hashlib.sha256(b"secret").hexdigest() and "secret" not in str(
            tok.token_hash
        )


def test_migration_0002_moves_existing_data_into_the_default_project(empty_url: str) -> None:
    """A database at 0001 with a campaign, a team, an admin and a worker token, upgraded to
    head: the campaign and the team token are in project ``default`` (id 1), the others in
    none; the old team token still authenticates and still sees its campaign; the next
    project gets id 2 (PostgreSQL's sequence was advanced past the explicit id 1)."""
    from ccert.service import projects, tokens
    from ccert.service.db.models import DEFAULT_PROJECT_ID, DEFAULT_PROJECT_NAME, Project

    eng = make_engine(empty_url)
    try:
        upgrade(eng, "0001")
        now = datetime.now(UTC).replace(tzinfo=None)  # naive UTC, as 0001's rows were written
        with eng.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO campaigns (name, state, spec, created_at, updated_at) "
                    "VALUES ('old', 'done', '{}', :t, :t)"
                ),
                {"t": now},
            )
            for secret, role in (("old-team", "team"), ("old-admin", "admin"), ("old-w", "worker")):
                conn.execute(
                    text(
                        "INSERT INTO api_tokens (token_hash, role, label, created_at) "
                        "VALUES (:h, :r, 'before 0002', :t)"
                    ),
                    {"h": hash_token(secret), "r": role, "t": now},
                )
        upgrade(eng)
        assert current_revision(eng) == head_revision()
        sf = make_session_factory(eng)
        with sf() as s:
            assert [(p.id, p.name) for p in s.scalars(select(Project))] == [
                (DEFAULT_PROJECT_ID, DEFAULT_PROJECT_NAME)
            ]
            old = s.scalars(select(Campaign)).one()
            assert old.project_id == DEFAULT_PROJECT_ID
            by_role = {t.role: t for t in s.scalars(select(ApiToken))}
            assert by_role["team"].project_id == DEFAULT_PROJECT_ID
            assert by_role["admin"].project_id is None and by_role["worker"].project_id is None
            assert all(t.expires_at is None and t.revoked_at is None for t in by_role.values())
        who = tokens.authenticate(sf, "old-team")
        assert (who.role, who.project_id) == ("team", DEFAULT_PROJECT_ID)
        listed = {t["role"]: t for t in tokens.list_tokens(sf)}
        assert listed["team"]["project"] == DEFAULT_PROJECT_NAME and listed["team"]["state"] == (
            "active"
        )
        assert projects.create_project(sf, "next", "test")["id"] == 2
        names = {p["name"]: p for p in projects.list_projects(sf)}
        assert names[DEFAULT_PROJECT_NAME]["campaigns"] == 1
        assert names[DEFAULT_PROJECT_NAME]["team_tokens"] == 1
    finally:
        eng.dispose()
