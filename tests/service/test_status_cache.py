"""GET /campaigns/{id}'s status and the bearer tokens from caches (service/campaigns/
service.py): while nothing changed, a status costs no SQL query; any committed change in
this process, or the time-to-live, rebuilds it.  A valid token is looked up once per
TOKEN_TTL; a revoke through the coordinator, and the token's expiry, take effect at once."""

from __future__ import annotations

import time
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import event

import ccert.service.campaigns.service as service_mod
from ccert.service import tokens
from ccert.service.campaigns.service import CampaignService
from ccert.service.db.models import utcnow
from ccert.service.db.session import make_engine, make_session_factory
from ccert.service.errors import Unauthenticated
from ccert.service.queue import JobQueue
from tests.helpers import migrated_url
from tests.service.test_precompute_chunks import siso_spec, wait_ready


class Queries:
    """SQL statements sent on an engine."""

    def __init__(self, engine: Any) -> None:
        self.n = 0
        event.listen(engine, "before_cursor_execute", self._count)

    def _count(self, *_args: Any) -> None:
        self.n += 1

    def during(self, fn: Any) -> tuple[int, Any]:
        before = self.n
        out = fn()
        return self.n - before, out


def ready_campaign(tmp_path: Path) -> tuple[Any, CampaignService, int]:
    """A migrated SQLite database, a service with its executor running, a ready campaign
    of 12 controllers.  The caller stops the executor and disposes of the engine."""
    engine = make_engine(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(make_session_factory(engine))
    svc.executor.start()
    cid = svc.create_campaign(siso_spec(12, 1), "admin").id
    wait_ready(svc, cid)
    return engine, svc, cid


def test_an_unchanged_status_costs_no_query_and_any_change_rebuilds_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, svc, cid = ready_campaign(tmp_path)
    try:
        # an idle poll of the queue commits without writing: the cache stays valid
        count = service_mod._Commits.count
        assert JobQueue(make_session_factory(engine)).claim("poller", ["sleep"]) is None
        assert service_mod._Commits.count == count
        # this test counts queries: nothing else may run
        svc.executor.stop()
        q = Queries(engine)
        svc._status.clear()
        n_first, first = q.during(lambda: svc.status(cid))
        n_again, again = q.during(lambda: svc.status(cid))
        assert n_again == 0 < n_first, (n_first, n_again)
        assert again is first
        assert svc.status_json(cid) == first.model_dump_json().encode()
        # a change committed by another session factory of this process (a job queued for
        # the campaign): the next status shows it
        JobQueue(make_session_factory(engine)).enqueue("sleep", {"seconds": 0}, campaign_id=cid)
        n_changed, changed = q.during(lambda: svc.status(cid))
        assert n_changed > n_again and changed.jobs.get("queued") == 1, changed.jobs
        assert first.jobs.get("queued") is None
        n_cached, _ = q.during(lambda: svc.status(cid))
        assert n_cached == n_again
        monkeypatch.setattr(service_mod, "STATUS_TTL", 0.0)  # expired: rebuilt
        n_expired, _ = q.during(lambda: svc.status(cid))
        assert n_expired == n_changed
    finally:
        svc.executor.stop()
        engine.dispose()


def test_tokens_are_looked_up_once_per_ttl_and_revoked_or_expired_at_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine = make_engine(migrated_url("sqlite", tmp_path, None))
    sf = make_session_factory(engine)
    svc = CampaignService(sf, background=False)
    try:
        made = svc.create_token("team", "lab", "admin")
        q = Queries(engine)
        n_first, who = q.during(lambda: svc.authenticate(made.token))
        n_again, again = q.during(lambda: svc.authenticate(made.token))
        assert n_first > 0 and n_again == 0 and again == who
        # revoked through the coordinator: refused at the next request
        svc.revoke_token(made.id, "admin", caller=0)
        with pytest.raises(Unauthenticated, match="revoked"):
            svc.authenticate(made.token)
        # revoked in the database by another process: refused once the TTL has passed
        other = svc.create_token("team", "rig", "admin")
        svc.authenticate(other.token)
        tokens.revoke_token(sf, other.id, "cli")  # not through this service
        assert svc.authenticate(other.token).token_id == other.id  # within the TTL
        monkeypatch.setattr(service_mod, "TOKEN_TTL", 0.0)
        with pytest.raises(Unauthenticated, match="revoked"):
            svc.authenticate(other.token)
        monkeypatch.setattr(service_mod, "TOKEN_TTL", 3600.0)
        # a cached identity never outlives its token's expiry
        short = svc.create_token(
            "team", "short", "admin", expires_at=utcnow() + timedelta(seconds=1)
        )
        svc.authenticate(short.token)
        time.sleep(1.1)
        with pytest.raises(Unauthenticated, match="expired"):
            svc.authenticate(short.token)
        # unknown tokens are never cached (a token created later works at once)
        with pytest.raises(Unauthenticated, match="unknown"):
            svc.authenticate("no-such-token")
    finally:
        engine.dispose()


def test_an_expired_status_is_rebuilt_once_while_the_others_are_served_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No stampede: when the status's TTL runs out, the event loop's first caller is sent
    to rebuild it and every caller meanwhile gets the expired one (32 clients ran 32
    rebuilds a second before: 650 req/s, p99 565 ms).  A newer commit is never served
    stale; threads that miss together run one rebuild; a rebuild that fails (an unknown
    campaign) releases its claim and keeps no lock."""
    import threading

    engine, svc, cid = ready_campaign(tmp_path)
    try:
        svc.executor.stop()
        body = svc.status_json(cid)
        assert svc.cached_status_json(cid) == body  # fresh
        monkeypatch.setattr(service_mod, "STATUS_TTL", 0.0)
        assert svc.cached_status_json(cid) is None  # expired: this caller rebuilds
        assert svc.cached_status_json(cid) == body  # the others: the expired one
        assert svc.cached_status_json(cid) == body
        q = Queries(engine)
        n, rebuilt = q.during(lambda: svc.status_json(cid))  # the rebuild lands
        assert n > 0 and rebuilt == body
        assert svc.cached_status_json(cid) is None  # expired again: the next one rebuilds
        monkeypatch.setattr(service_mod, "REFRESH_GRACE", 0.0)  # a rebuilder gone away
        assert svc.cached_status_json(cid) is None
        monkeypatch.setattr(service_mod, "REFRESH_GRACE", 5.0)
        svc.status_json(cid)
        # a commit of this process: never served from the cache, whoever rebuilds
        assert svc.cached_status_json(cid) is None
        JobQueue(make_session_factory(engine)).enqueue("sleep", {"seconds": 0}, campaign_id=cid)
        assert svc.cached_status_json(cid) is None
        assert svc.cached_status_json(cid) is None
        # eight threads missing at once: one rebuild (the others wait for it, then hit)
        monkeypatch.setattr(service_mod, "STATUS_TTL", 3600.0)
        builds: list[int] = []
        real = service_mod.create.status
        start = threading.Barrier(8)

        def counted(service: Any, campaign_id: int) -> Any:
            builds.append(campaign_id)
            time.sleep(0.2)
            return real(service, campaign_id)

        monkeypatch.setattr(service_mod.create, "status", counted)

        def miss() -> None:
            start.wait()
            svc.status_json(cid)

        threads = [threading.Thread(target=miss) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert builds == [cid]
        # a failed rebuild: not found, claim released, no lock kept for the id
        with pytest.raises(service_mod.NotFound):
            svc.status_json(999_999)
        assert 999_999 not in svc._status_locks and cid in svc._status_locks
        assert svc._status_rebuilds.claim(999_999, time.monotonic())
    finally:
        svc.executor.stop()
        engine.dispose()


def test_an_expired_token_is_looked_up_once_while_the_others_are_served_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The bearer-token cache the same way: the event loop's first caller after the TTL
    looks the token up (in the threadpool), the others keep the cached identity until it
    lands; a token past its expiry is never served, stale or not."""
    engine = make_engine(migrated_url("sqlite", tmp_path, None))
    sf = make_session_factory(engine)
    svc = CampaignService(sf, background=False)
    try:
        made = svc.create_token("team", "lab", "admin")
        who = svc.authenticate(made.token)
        assert svc.cached_identity(made.token) == who
        monkeypatch.setattr(service_mod, "TOKEN_TTL", 0.0)
        assert svc.cached_identity(made.token) is None  # this caller looks it up
        assert svc.cached_identity(made.token) == who  # the others meanwhile
        q = Queries(engine)
        n, again = q.during(lambda: svc.authenticate(made.token))  # the lookup itself
        assert n > 0 and again == who
        assert svc.cached_identity(made.token) is None  # claim released: this one looks
        # revoked by another process meanwhile: the lookup refuses it, and the cached
        # identity is gone for everyone (else the callers meanwhile would get it forever)
        tokens.revoke_token(sf, made.id, "cli")
        assert svc.cached_identity(made.token) == who  # another caller, during the lookup
        with pytest.raises(Unauthenticated, match="revoked"):
            svc.authenticate(made.token)
        assert svc.cached_identity(made.token) is None
        assert svc.cached_identity(made.token) is None
        # past its expiry: not even served stale
        short = svc.create_token(
            "team", "short", "admin", expires_at=utcnow() + timedelta(seconds=1)
        )
        monkeypatch.setattr(service_mod, "TOKEN_TTL", 3600.0)
        svc.authenticate(short.token)
        monkeypatch.setattr(service_mod, "TOKEN_TTL", 0.0)
        assert svc.cached_identity(short.token) is None
        time.sleep(1.1)
        assert svc.cached_identity(short.token) is None
    finally:
        engine.dispose()
