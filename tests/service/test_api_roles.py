"""The role matrix (issue 8): every operation of the coordinator's OpenAPI document, called
with no token, an unknown token and each role's token, on a real uvicorn server.

``ROLES_OF`` below is the declared contract, read off the routers' dependencies
(``service/api/deps.py``: ``AnyRole`` = team | worker | admin, ``Team`` = team | admin,
``Admin`` = admin).  The test fails when a route is missing from the table (a new route
must state who may call it) or the table names a route that no longer exists.  An allowed
call may still be refused for its dummy body or state (404 / 409 / 422), which counts as
allowed; none of these calls may change the database.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from ccert.service.db import Base, make_engine, make_session_factory
from ccert.service.settings import Settings
from tests.helpers import ADMIN, Live, migrated_url, park_spec, start_server

READ = frozenset({"team", "worker", "admin"})
TEAM = frozenset({"team", "admin"})
ADMIN_ONLY = frozenset({"admin"})
PUBLIC = None

ROLES_OF: dict[tuple[str, str], frozenset[str] | None] = {
    ("GET", "/healthz"): PUBLIC,
    ("GET", "/api/v1/campaigns"): READ,
    ("POST", "/api/v1/campaigns"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/next"): READ,
    ("POST", "/api/v1/campaigns/{campaign_id}/tests"): TEAM,
    ("GET", "/api/v1/campaigns/{campaign_id}/tests"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/tests/{test_id}"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/decisions"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/controllers"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/certificate"): READ,
    ("GET", "/api/v1/campaigns/{campaign_id}/report-data"): READ,
    ("POST", "/api/v1/tokens"): ADMIN_ONLY,
    ("GET", "/api/v1/jobs"): READ,
    ("GET", "/api/v1/workers"): READ,
}
ROLES = ("team", "worker", "admin")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Live, dict[str, str], int]]:
    url = migrated_url("sqlite", tmp_path_factory.mktemp("roles"), None)
    # no embedded executor: the campaign stays precomputing and nothing runs behind our back
    live = start_server(Settings(database_url=url, admin_token=ADMIN, embedded=False))
    assert live.server.started, "server did not start"
    tokens = {"admin": ADMIN}
    with live.client(ADMIN) as c:
        for role in ("team", "worker"):
            tokens[role] = c.post("/tokens", json={"role": role}).json()["token"]
        cid = c.post("/campaigns", json=park_spec()).json()["id"]
    yield live, tokens, cid
    live.stop()


def operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (method.upper(), path, op)
        for path, ops in doc["paths"].items()
        for method, op in ops.items()
    ]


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


def call(
    live: Live, method: str, path: str, op: dict[str, Any], cid: int, token: str | None
) -> httpx.Response:
    url = re.sub(r"\{[^}]*\}", str(cid), path)
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    params = {
        p["name"]: "1" for p in op.get("parameters", []) if p["in"] == "query" and p.get("required")
    }
    body = {} if "requestBody" in op else None
    return httpx.request(
        method, live.base + url, headers=headers, params=params, json=body, timeout=60
    )


def test_the_table_covers_every_route(server: tuple[Live, dict[str, str], int]) -> None:
    live, _tokens, _cid = server
    doc = httpx.get(live.base + "/openapi.json").json()
    routes = {(m, p) for m, p, _op in operations(doc)}
    assert routes - set(ROLES_OF) == set(), "routes without a ROLES_OF entry"
    assert set(ROLES_OF) - routes == set(), "ROLES_OF entries that are no routes"
    # the document says which operations need a token
    for m, p, op in operations(doc):
        assert bool(op.get("security")) == (ROLES_OF[(m, p)] is not PUBLIC), (m, p)


@pytest.mark.parametrize("campaign", ["real", "unknown"])
def test_role_matrix(server: tuple[Live, dict[str, str], int], campaign: str) -> None:
    live, tokens, cid = server
    target = cid if campaign == "real" else 999999
    doc = httpx.get(live.base + "/openapi.json").json()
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
