"""The role × project matrix (issues 8 and 13): every route of the coordinator, called with
no token, an unknown token, each role's token and team tokens of two projects, on a real
uvicorn server; and the token lifecycle (expiry, revocation) and project API.

``ROLES_OF`` below is the declared contract, read off the routers' dependencies
(``service/api/deps.py``: ``AnyRole`` = team | worker | admin, ``Team`` = team | admin,
``Admin`` = admin).  The test fails when a route is missing from the table (a new route
must state who may call it) or the table names a route that no longer exists.  An allowed
call may still be refused for its dummy body or state (404 / 409 / 422), which counts as
allowed; none of these calls may change the database.

Projects: every route of the app's route table with a ``{campaign_id}`` is called by a team
token of project A on project B's campaign (404, word for word the answer for a campaign
that does not exist), by each project's team token on its own campaign, by admin on both
and by a worker token (403: worker tokens read no campaign data over HTTP).  Every other
route must be listed in ``NOT_CAMPAIGN_SCOPED`` with how it is confined, so a new route
is covered or fails the test.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import pytest
from fastapi.routing import iter_route_contexts
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from ccert.client import ApiError, Client
from ccert.schemas.api import ProjectInfo, TokenCreated, TokenInfo
from ccert.service import tokens
from ccert.service.campaigns.service import TOKEN_TTL
from ccert.service.db import AuditLog, Base, Campaign, make_engine, make_session_factory
from ccert.service.db.models import ApiToken, utcnow
from ccert.service.errors import Unauthenticated
from ccert.service.settings import Settings
from ccert.service.tokens import state
from tests.helpers import ADMIN, Live, migrated_url, park_spec, start_server

READ = frozenset({"team", "worker", "admin"})
TEAM = frozenset({"team", "admin"})
ADMIN_ONLY = frozenset({"admin"})
PUBLIC = None

ROLES_OF: dict[tuple[str, str], frozenset[str] | None] = {
    ("GET", "/healthz"): PUBLIC,
    ("GET", "/api/v1/campaigns"): TEAM,
    ("POST", "/api/v1/campaigns"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/next"): TEAM,
    ("POST", "/api/v1/campaigns/{campaign_id}/tests"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/tests"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/tests/{test_id}"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/decisions"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/controllers"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/cells"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/certificate"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/report-data"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/live"): TEAM,
    ("POST", "/api/v1/tokens"): ADMIN_ONLY,
    ("GET", "/api/v1/tokens"): ADMIN_ONLY,
    ("POST", "/api/v1/tokens/{token_id}/revoke"): ADMIN_ONLY,
    ("POST", "/api/v1/projects"): ADMIN_ONLY,
    ("GET", "/api/v1/projects"): ADMIN_ONLY,
    ("GET", "/api/v1/jobs"): READ,
    ("GET", "/api/v1/workers"): READ,
}
ROLES = ("team", "worker", "admin")

# Routes of the app's route table without a {campaign_id}: how each keeps a team token to
# its project, or why it need not.  Every campaign-scoped route is in the matrix instead.
NOT_CAMPAIGN_SCOPED: dict[tuple[str, str], str] = {
    ("GET", "/api/v1/campaigns"): "lists the token's project only (test_lists_are_filtered)",
    ("POST", "/api/v1/campaigns"): "creates in the token's project (test_campaign_creation)",
    ("GET", "/api/v1/jobs"): "the token's project's jobs only (test_lists_are_filtered)",
    ("GET", "/api/v1/workers"): "shared compute, no campaign data: ids, hosts, job ids",
    ("POST", "/api/v1/tokens"): "admin only",
    ("GET", "/api/v1/tokens"): "admin only",
    ("POST", "/api/v1/tokens/{token_id}/revoke"): "admin only",
    ("POST", "/api/v1/projects"): "admin only",
    ("GET", "/api/v1/projects"): "admin only",
    ("GET", "/healthz"): "public liveness, no data",
    ("GET", "/"): "the dashboard's static page (its data calls carry the token)",
    ("GET", "/dashboard/"): "the dashboard's static page",
    ("GET", "/dashboard/{name}"): "the dashboard's script and style sheet",
    ("GET", "/openapi.json"): "FastAPI's API document",
    ("GET", "/docs"): "FastAPI's API document",
    ("GET", "/docs/oauth2-redirect"): "FastAPI's API document",
    ("GET", "/redoc"): "FastAPI's API document",
}
UNKNOWN = 999999


@dataclass
class World:
    live: Live
    tokens: dict[str, str]  # admin, team (project default), worker, team_b (project b)
    cid: int  # the default project's campaign
    cid_b: int  # project b's campaign


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    url = migrated_url("sqlite", tmp_path_factory.mktemp("roles"), None)
    # no embedded executor: the campaigns stay precomputing and nothing runs behind our back
    live = start_server(Settings(database_url=url, admin_token=ADMIN, embedded=False))
    assert live.server.started, "server did not start"
    tokens = {"admin": ADMIN}
    with live.client(ADMIN) as c:
        for role in ("team", "worker"):
            tokens[role] = c.post("/tokens", json={"role": role}).json()["token"]
        assert c.post("/projects", json={"name": "b"}).status_code == 201
        r = c.post("/tokens", json={"role": "team", "label": "team b", "project": "b"})
        assert r.status_code == 201 and r.json()["project"] == "b", r.text
        tokens["team_b"] = r.json()["token"]
    with live.client(tokens["team"]) as c:
        cid = c.post("/campaigns", json=park_spec()).json()["id"]
    with live.client(tokens["team_b"]) as c:
        r = c.post("/campaigns", json=park_spec())
        assert r.status_code == 201 and r.json()["project"] == "b", r.text
        cid_b = r.json()["id"]
    yield World(live, tokens, cid, cid_b)
    _http.close()
    live.stop()


def operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (method.upper(), path, op)
        for path, ops in doc["paths"].items()
        for method, op in ops.items()
    ]


def route_table(live: Live) -> set[tuple[str, str]]:
    """(method, path) of every route the app serves, in or out of the OpenAPI document
    (included routers flattened as FastAPI's OpenAPI generator does); ``{x:path}`` written
    ``{x}`` as the document does."""
    out: set[tuple[str, str]] = set()
    for route in iter_route_contexts(live.app.routes):
        path = re.sub(r"\{(\w+):\w+\}", r"{\1}", route.path or "")
        for m in set(route.methods or ()) - {"HEAD"}:
            out.add((m, path))
    return out


@contextmanager
def session(live: Live) -> Iterator[Session]:
    engine = make_engine(live.db_url)
    try:
        with make_session_factory(engine)() as s:
            yield s
    finally:
        engine.dispose()


def all_rows(url: str) -> dict[str, int]:
    engine = make_engine(url)
    try:
        with make_session_factory(engine)() as s:
            return {
                t.name: int(s.scalar(select(func.count()).select_from(t)) or 0)
                for t in Base.metadata.sorted_tables
            }
    finally:
        engine.dispose()


# one keep-alive connection pool for the matrix calls (a new connection each costs a third)
_http = httpx.Client(timeout=60)


def call(
    live: Live, method: str, path: str, op: dict[str, Any], cid: int, token: str | None
) -> httpx.Response:
    # {token_id} is never a real token: a matrix call must not revoke one
    url = path.replace("{token_id}", str(UNKNOWN))
    url = re.sub(r"\{[^}]*\}", str(cid), url)
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    params = {
        p["name"]: "1" for p in op.get("parameters", []) if p["in"] == "query" and p.get("required")
    }
    body = {} if "requestBody" in op else None
    return _http.request(method, live.base + url, headers=headers, params=params, json=body)


def openapi(live: Live) -> dict[str, Any]:
    doc: dict[str, Any] = httpx.get(live.base + "/openapi.json").json()
    return doc


# --------------------------------------------------------------------------- roles


def test_the_table_covers_every_route(world: World) -> None:
    doc = openapi(world.live)
    routes = {(m, p) for m, p, _op in operations(doc)}
    assert routes - set(ROLES_OF) == set(), "routes without a ROLES_OF entry"
    assert set(ROLES_OF) - routes == set(), "ROLES_OF entries that are no routes"
    # the document says which operations need a token
    for m, p, op in operations(doc):
        assert bool(op.get("security")) == (ROLES_OF[(m, p)] is not PUBLIC), (m, p)


@pytest.mark.parametrize("campaign", ["real", "unknown"])
def test_role_matrix(world: World, campaign: str) -> None:
    live = world.live
    tokens = {k: world.tokens[k] for k in ROLES}
    target = world.cid if campaign == "real" else UNKNOWN
    doc = openapi(live)
    before = all_rows(live.db_url)
    seen: dict[tuple[str, str, str], int] = {}
    for method, path, op in operations(doc):
        allowed = ROLES_OF[(method, path)]
        for who, token in (("none", None), ("bad", "not-a-token"), *tokens.items()):
            r = call(live, method, path, op, target, token)
            seen[(method, path, who)] = r.status_code
            where = f"{method} {path} as {who}: {r.status_code} {r.text[:200]}"
            assert r.status_code < 500, where
            if allowed is PUBLIC:
                assert r.status_code == 200, where
            elif who in ("none", "bad"):
                assert r.status_code == 401, where
                assert r.headers["www-authenticate"] == "Bearer", where
                assert r.json()["error"], where
            elif who in allowed:
                assert r.status_code not in (401, 403), where
            else:
                assert r.status_code == 403, where
                assert f"a {who!r} token may not do this" in r.json()["error"], where
    assert all_rows(live.db_url) == before
    # every role was refused somewhere and allowed somewhere (the matrix is not trivial)
    for who in ROLES:
        codes = [c for (_m, _p, w), c in seen.items() if w == who]
        assert any(c not in (401, 403) for c in codes), who
        assert who == "admin" or 403 in codes, who


# --------------------------------------------------------------------------- projects


def test_every_route_is_project_scoped_or_exempt(world: World) -> None:
    routes = route_table(world.live)
    scoped = {r for r in routes if "{campaign_id}" in r[1]}
    assert len(scoped) >= 9, scoped  # the matrix below is not empty
    assert routes - scoped - set(NOT_CAMPAIGN_SCOPED) == set(), (
        "routes neither campaign-scoped nor listed in NOT_CAMPAIGN_SCOPED"
    )
    assert set(NOT_CAMPAIGN_SCOPED) - routes == set(), "NOT_CAMPAIGN_SCOPED names no route"
    assert scoped & set(NOT_CAMPAIGN_SCOPED) == set()


def test_project_matrix_on_every_campaign_route(world: World) -> None:
    """Team A on project B's campaign: 404, the same answer as for a campaign that does not
    exist, on every {campaign_id} route; each project's team on its own: allowed; admin on
    both: allowed; a worker token: 403 on both."""
    live, t = world.live, world.tokens
    ops = {(m, p): op for m, p, op in operations(openapi(live))}
    routes = sorted(r for r in route_table(live) if "{campaign_id}" in r[1])
    before = all_rows(live.db_url)
    for method, path in routes:
        op = ops.get((method, path), {})

        def go(
            cid: int, who: str, method: str = method, path: str = path, op: Any = op
        ) -> httpx.Response:
            r = call(live, method, path, op, cid, t[who])
            assert r.status_code < 500, (method, path, who, r.text)
            return r

        def hidden(r: httpx.Response, cid: int) -> bool:
            return r.status_code == 404 and r.json() == {"error": f"campaign {cid} does not exist"}

        where = f"{method} {path}"
        for own, other, cid_other in (
            ("team", "team_b", world.cid_b),
            ("team_b", "team", world.cid),
        ):
            cross = go(cid_other, own)
            assert hidden(cross, cid_other), f"{where}: {own} on {other}'s: {cross.text}"
            missing = go(UNKNOWN, own)
            assert hidden(missing, UNKNOWN), f"{where}: {own} on none: {missing.text}"
            assert cross.headers.get("content-type") == missing.headers.get("content-type")
        for who, cid in (("team", world.cid), ("team_b", world.cid_b)):
            r = go(cid, who)
            assert r.status_code not in (401, 403) and not hidden(r, cid), f"{where} {who}"
        for cid in (world.cid, world.cid_b):
            r = go(cid, "admin")
            assert r.status_code not in (401, 403) and not hidden(r, cid), f"{where} admin"
            r = go(cid, "worker")
            assert r.status_code == 403, f"{where} worker: {r.text}"
    assert all_rows(live.db_url) == before


def test_lists_are_filtered(world: World) -> None:
    live, t = world.live, world.tokens

    def get(who: str, path: str, **params: Any) -> Any:
        with live.client(t[who]) as c:
            r = c.get(path, params=params)
        assert r.status_code == 200, r.text
        return r.json()

    a = get("team", "/campaigns")
    b = get("team_b", "/campaigns")
    assert world.cid in {x["id"] for x in a} and world.cid_b not in {x["id"] for x in a}
    assert {x["project"] for x in a} == {"default"}
    assert world.cid_b in {x["id"] for x in b} and {x["project"] for x in b} == {"b"}
    everything = {x["id"]: x["project"] for x in get("admin", "/campaigns")}
    assert everything[world.cid] == "default" and everything[world.cid_b] == "b"
    assert set(everything) == {x["id"] for x in a} | {x["id"] for x in b}
    # jobs: a team token sees its project's campaigns' jobs only
    with session(live) as s:
        in_b = set(s.scalars(select(Campaign.id).where(Campaign.project_id != 1)))
    jobs_a = get("team", "/jobs")["jobs"]
    assert jobs_a and {j["campaign_id"] for j in jobs_a} <= {x["id"] for x in a}
    assert not {j["campaign_id"] for j in jobs_a} & in_b
    assert {j["campaign_id"] for j in get("team_b", "/jobs")["jobs"]} <= in_b
    counts_a = get("team", "/jobs")["counts"]
    assert sum(counts_a.values()) == len(jobs_a)
    seen_by_worker = {j["campaign_id"] for j in get("worker", "/jobs")["jobs"]}
    assert {world.cid, world.cid_b} <= seen_by_worker  # as designed: jobs carry no data
    assert get("team", "/jobs", campaign=world.cid)["jobs"]
    with live.client(t["team"]) as c:
        cross = c.get("/jobs", params={"campaign": world.cid_b})
        missing = c.get("/jobs", params={"campaign": UNKNOWN})
    assert cross.status_code == missing.status_code == 404
    assert cross.json()["error"] == f"campaign {world.cid_b} does not exist"
    assert missing.json()["error"] == f"campaign {UNKNOWN} does not exist"


def test_campaign_creation_picks_the_project(world: World) -> None:
    live, t = world.live, world.tokens
    with live.client(t["team_b"]) as c:
        r = c.post("/campaigns", json=park_spec())
        assert r.status_code == 201 and r.json()["project"] == "b"
        cid = r.json()["id"]
    with live.client(t["team"]) as c:
        assert c.get(f"/campaigns/{cid}").status_code == 404
    with live.client(ADMIN) as c:
        r = c.post("/campaigns", json=park_spec(), params={"project": "b"})
        assert r.status_code == 201 and r.json()["project"] == "b", r.text
        r = c.post("/campaigns", json=park_spec())
        assert r.status_code == 201 and r.json()["project"] == "default"
    with live.client(t["team_b"]) as c:
        assert c.get(f"/campaigns/{r.json()['id']}").status_code == 404
    before = all_rows(live.db_url)
    with live.client(ADMIN) as c:
        r = c.post("/campaigns", json=park_spec(), params={"project": "nope"})
        assert r.status_code == 422 and "no project named 'nope'" in r.json()["error"]
        r = c.post("/campaigns", json=park_spec(), params={"project": "not a name"})
        assert r.status_code == 422 and "is not a project name" in r.json()["error"]
    with live.client(t["team"]) as c:  # a team token cannot place a campaign elsewhere
        for name in ("b", "default", "nope"):
            r = c.post("/campaigns", json=park_spec(), params={"project": name})
            assert r.status_code == 422, r.text
            assert "only an admin token may name one" in r.json()["error"]
    assert all_rows(live.db_url) == before


# --------------------------------------------------------------------------- tokens


def _token_row(live: Live, token_id: int) -> dict[str, Any]:
    with live.client(ADMIN) as c:
        rows = c.get("/tokens").json()["tokens"]
    return next(r for r in rows if r["id"] == token_id)


def test_revoked_token_gets_401(world: World) -> None:
    live = world.live
    with live.client(ADMIN) as c:
        made = c.post("/tokens", json={"role": "team", "label": "to revoke"}).json()
    with live.client(made["token"]) as c:
        assert c.get(f"/campaigns/{world.cid}").status_code == 200
    with live.client(ADMIN) as c:
        r = c.post(f"/tokens/{made['id']}/revoke")
        assert r.status_code == 200, r.text
        first = r.json()
        assert first["state"] == "revoked" and first["revoked_at"]
        assert first["project"] == "default" and "token" not in first
        again = c.post(f"/tokens/{made['id']}/revoke")  # idempotent: nothing changes
        assert again.status_code == 200 and again.json() == first
        r = c.post(f"/tokens/{UNKNOWN}/revoke")
        assert r.status_code == 404 and r.json()["error"] == f"token {UNKNOWN} does not exist"
    for path in ("/campaigns", f"/campaigns/{world.cid}", "/jobs"):
        with live.client(made["token"]) as c:
            r = c.get(path)
        assert r.status_code == 401, r.text
        assert r.json()["error"] == "token revoked; ask an admin for a new one"
        assert r.headers["www-authenticate"] == "Bearer"
    with session(live) as s:
        audits = s.scalars(
            select(AuditLog).where(
                AuditLog.action == "token.revoke", AuditLog.entity_id == str(made["id"])
            )
        ).all()
    assert [(a.actor, a.before) for a in audits] == [("admin:bootstrap", {"revoked_at": None})]
    assert datetime.fromisoformat(audits[0].after["revoked_at"]) == datetime.fromisoformat(
        first["revoked_at"]
    )


def test_an_admin_cannot_revoke_its_own_token_over_http(world: World) -> None:
    with world.live.client(ADMIN) as c:
        rows = c.get("/tokens").json()["tokens"]
        own = next(r for r in rows if r["role"] == "admin" and r["label"] == "bootstrap")
        r = c.post(f"/tokens/{own['id']}/revoke")
        assert r.status_code == 409 and "the token of this request" in r.json()["error"]
        assert c.get("/tokens").status_code == 200  # still works
    assert _token_row(world.live, own["id"])["state"] == "active"


def test_expired_token_gets_401_and_an_unexpired_one_works(world: World) -> None:
    live = world.live
    soon = (datetime.now(UTC) + timedelta(days=1)).isoformat()
    with live.client(ADMIN) as c:
        by_duration = c.post("/tokens", json={"role": "team", "expires_in": "1h30m"}).json()
        by_time = c.post("/tokens", json={"role": "worker", "expires_at": soon}).json()
    left = datetime.fromisoformat(by_duration["expires_at"]) - datetime.now(UTC)
    assert timedelta(minutes=89) < left <= timedelta(minutes=90)
    assert datetime.fromisoformat(by_time["expires_at"]) == datetime.fromisoformat(soon)
    with live.client(by_duration["token"]) as c:
        assert c.get(f"/campaigns/{world.cid}").status_code == 200
    with live.client(by_time["token"]) as c:
        assert c.get("/workers").status_code == 200
    assert _token_row(live, by_duration["id"])["state"] == "active"
    # time passes: the stored expiry moves to a second ago
    engine = make_engine(live.db_url)
    with make_session_factory(engine)() as s, s.begin():
        s.execute(
            update(ApiToken)
            .where(ApiToken.id.in_([by_duration["id"], by_time["id"]]))
            .values(expires_at=utcnow() - timedelta(seconds=1))
        )
    engine.dispose()
    for tok, path in ((by_duration, f"/campaigns/{world.cid}"), (by_time, "/workers")):
        # changed in the database, not through the coordinator: refused within TOKEN_TTL
        deadline = time.monotonic() + TOKEN_TTL + 2.0
        with live.client(tok["token"]) as c:
            while (r := c.get(path)).status_code == 200 and time.monotonic() < deadline:
                time.sleep(0.1)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert r.json()["error"] == "token expired; ask an admin for a new one"
        assert _token_row(live, tok["id"])["state"] == "expired"
    with live.client("never-issued") as c:
        assert c.get("/campaigns").json()["error"] == "unknown token"


def test_expiry_is_at_expires_at_itself() -> None:
    now = utcnow()
    row = ApiToken(role="team", token_hash="x", expires_at=now)
    assert state(row, now) == "expired"
    assert state(row, now - timedelta(microseconds=1)) == "active"
    row.revoked_at = now - timedelta(days=1)
    assert state(row, now - timedelta(days=2)) == "revoked"


def test_token_list_shows_no_secret(world: World) -> None:
    with world.live.client(ADMIN) as c:
        r = c.get("/tokens")
    assert r.status_code == 200
    for secret in world.tokens.values():
        assert secret not in r.text
    assert re.search(r"[0-9a-f]{64}", r.text) is None  # nor a stored hash
    rows = r.json()["tokens"]
    assert {
        "id",
        "role",
        "label",
        "project",
        "created_at",
        "expires_at",
        "revoked_at",
        "state",
    } <= set(rows[0])
    by_role = {(x["role"], x["project"]) for x in rows}
    assert ("admin", None) in by_role and ("worker", None) in by_role
    assert ("team", "default") in by_role and ("team", "b") in by_role


@pytest.mark.parametrize(
    ("body", "word"),
    [
        ({"role": "team", "project": "nope"}, "no project named 'nope'"),
        ({"role": "worker", "project": "b"}, "only team tokens belong to a project"),
        ({"role": "admin", "project": "default"}, "only team tokens belong to a project"),
        ({"role": "team", "expires_in": "soon"}, "is not a duration"),
        ({"role": "team", "expires_in": "0h"}, "is zero"),
        ({"role": "team", "expires_in": "99999w"}, "longer than"),
        ({"role": "team", "expires_at": "2020-01-01T00:00:00Z"}, "is not in the future"),
        ({"role": "team", "expires_at": "2030-01-01T00:00:00"}, "timezone"),
        ({"role": "team", "expires_at": "2030-01-01T00:00:00Z", "expires_in": "1d"}, "at most one"),
        ({"role": "team", "project": "x" * 101}, "at most 100 characters"),
    ],
)
def test_bad_token_requests_store_nothing(world: World, body: dict[str, Any], word: str) -> None:
    before = all_rows(world.live.db_url)
    with world.live.client(ADMIN) as c:
        r = c.post("/tokens", json=body)
    assert r.status_code == 422, r.text
    assert word in r.json()["error"], r.json()
    assert all_rows(world.live.db_url) == before


def test_projects_api(world: World) -> None:
    live = world.live
    with live.client(ADMIN) as c:
        r = c.post("/projects", json={"name": "gamma"})
        assert r.status_code == 201, r.text
        assert r.json()["name"] == "gamma" and r.json()["campaigns"] == 0
        before = all_rows(live.db_url)
        dup = c.post("/projects", json={"name": "gamma"})
        assert dup.status_code == 409 and "exists already" in dup.json()["error"]
        for bad in ("", "a b", "-x", "x" * 101):
            assert c.post("/projects", json={"name": bad}).status_code == 422, bad
        assert all_rows(live.db_url) == before
        listed = {p["name"]: p for p in c.get("/projects").json()["projects"]}
    assert listed["default"]["id"] == 1 and listed["b"]["campaigns"] >= 1
    assert listed["b"]["team_tokens"] == 1 and listed["gamma"]["team_tokens"] == 0
    with live.client(world.tokens["team"]) as c:
        assert c.get("/projects").status_code == 403
        assert c.post("/projects", json={"name": "mine"}).status_code == 403
    with session(live) as s:
        actor = s.scalars(
            select(AuditLog.actor).where(
                AuditLog.action == "project.create", AuditLog.entity_id == str(r.json()["id"])
            )
        ).one()
    assert actor == "admin:bootstrap"


def test_a_revoked_bootstrap_token_stays_revoked(world: World) -> None:
    """Start-up stores its admin token only when it is unknown: a revoked one stays
    revoked when the coordinator restarts with the same value."""
    engine = make_engine(world.live.db_url)
    sf = make_session_factory(engine)
    try:
        tokens.ensure_token(sf, "bootstrap-two", "admin", "bootstrap-two")
        who = tokens.authenticate(sf, "bootstrap-two")
        _row, changed = tokens.revoke_token(sf, who.token_id, "test")
        assert changed
        tokens.ensure_token(sf, "bootstrap-two", "admin", "bootstrap-two")  # a restart
        with pytest.raises(Unauthenticated, match="revoked"):
            tokens.authenticate(sf, "bootstrap-two")
        assert [t["id"] for t in tokens.list_tokens(sf) if t["label"] == "bootstrap-two"] == [
            who.token_id
        ]
    finally:
        engine.dispose()


def test_the_python_client_manages_accounts(world: World) -> None:
    """ccert.client.Client: the admin API, typed; a refusal is an ApiError."""
    with Client(world.live.base, ADMIN) as cl:
        made = cl.create_project("delta")
        assert isinstance(made, ProjectInfo) and made.name == "delta"
        assert "delta" in {p.name for p in cl.projects().projects}
        tok = cl.create_token("team", "via client", project="delta", expires_in="2d")
        assert isinstance(tok, TokenCreated) and tok.project == "delta" and tok.expires_at
        with Client(world.live.base, tok.token) as team:
            cid = team.create(park_spec()).id
        created = cl.create(park_spec(), project="delta")
        assert created.project == "delta"
        listed = {t.id: t for t in cl.tokens().tokens}
        assert isinstance(listed[tok.id], TokenInfo) and listed[tok.id].state == "active"
        revoked = cl.revoke_token(tok.id)
        assert revoked.state == "revoked" and revoked.revoked_at is not None
        with pytest.raises(ApiError) as err:
            cl.revoke_token(UNKNOWN)
        assert err.value.status == 404
    with Client(world.live.base, world.tokens["team"]) as other:
        with pytest.raises(ApiError) as err:
            other.status(cid)  # another project's campaign
        assert str(err.value) == f"HTTP 404: campaign {cid} does not exist"
    with Client(world.live.base, tok.token) as gone, pytest.raises(ApiError) as err:
        gone.campaigns()
    assert str(err.value) == "HTTP 401: token revoked; ask an admin for a new one"
