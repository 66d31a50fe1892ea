"""The coordinator's service layer: campaigns, precomputation, tests, decisions, certificates.

The HTTP routers only translate HTTP to these calls; :class:`CampaignService` holds the
state a running coordinator keeps (session factory, executor, caches, locks) and delegates
each call to the module of its concept:

- :mod:`.create`: a campaign spec in, its precomputation queued; list and status;
- :mod:`.precompute`: the precomputation's job results stored (model margins, the gap table
  chunk by chunk; ready in the transaction that stores the last part), and a ready
  campaign's prepared facts (:mod:`.prepared`);
- :mod:`.records`: test results in (precomputed bounds at once; a raw record with a
  ``campaign.estimate`` job whose result becomes the ``estimates`` row), and read back;
- :mod:`.decisions`: ``engine.plan`` over the stored facts, the exact facts it asks for as
  jobs, the next test, persisted decisions and the certificate;
- :mod:`.kcell`: k-cell campaigns (``kcell-campaign/1``), a parameter box run as one
  ``campaign.kcell`` job, its cells and certificate.

Every number the engine uses is a stored fact: the spec, plant model and controllers; the
model margins b(P̂, C) and the gap table; exact ν-gaps δν⁺ with their WNC outcome and
band-wise κ⁺ (results of ``campaign.exact_gap`` / ``campaign.kappa_bands`` jobs); test
results; decisions with their evidence, a cache of ``engine.plan`` over the above.

**The compute seam.**  All numerics the engine asks for are durable job rows with
self-contained payloads (:mod:`ccert.schemas.messages`), executed by
:func:`ccert.service.executor.compute_job`.  In embedded mode
(:class:`~ccert.service.executor.EmbeddedExecutor`) the coordinator claims and completes
those rows itself (a background thread for the precomputation; the request thread for the
exact facts a plan needs).  Zenoh workers claim the same kinds through the Dispatcher; their
results go through :meth:`CampaignService.store_worker_result`, which commits them with the
same writer as the embedded executor, in the transaction that completes the job under its
fencing token.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import event
from sqlalchemy.orm import ORMExecuteState, Session, sessionmaker

from ccert.schemas.api import (
    CampaignCreated,
    CampaignStatus,
    CampaignSummary,
    Decisions,
    NextTest,
    ProjectInfo,
    TokenCreated,
    TokenInfo,
)
from ccert.schemas.messages import JobResult

from .. import projects, tokens
from ..db.models import Job, hash_token
from ..errors import NotFound, Unauthenticated
from ..executor import EmbeddedExecutor, Executor
from ..replanner import Replanner
from . import create, decisions, kcell, precompute, records
from .live import LiveStreams
from .prepared import Prepared, TableAssemblies

log = logging.getLogger("ccert.campaigns")

STATUS_TTL = 1.0  # seconds a cached campaign status is served before it is rebuilt
# seconds one caller's rebuild of an expired cache entry lets the others serve it stale
# (then the claim is void: its caller went away)
REFRESH_GRACE = 5.0
STATUS_CACHE = 256  # campaigns whose status is cached
# seconds a valid token's identity is served from memory: a token revoked through this
# coordinator is dropped at once, one revoked in the database by another process at most
# this late; unknown, revoked and expired tokens are never cached
TOKEN_TTL = 2.0
TOKEN_CACHE = 1024


class _InFlight:
    """Keys of expired cache entries that one caller is rebuilding.  The first caller to
    find an entry expired rebuilds it; the others serve it stale meanwhile, so 32 clients
    polling a status do not run 32 rebuilds at once every ``STATUS_TTL`` (measured: 650
    req/s and a p99 of 565 ms).  Only an expiry is served stale, never a newer commit.
    Used under its owner's lock."""

    def __init__(self) -> None:
        self._since: dict[Any, float] = {}

    def claim(self, key: Any, now: float) -> bool:
        """True: the caller rebuilds ``key`` (and calls :meth:`done`); False: serve stale."""
        t = self._since.get(key)
        if t is not None and now - t < REFRESH_GRACE:
            return False
        self._since[key] = now
        return True

    def done(self, key: Any) -> None:
        self._since.pop(key, None)


class _Commits:
    """Committed ORM transactions *that wrote* in this process (any session, any session
    factory): a status cached at one count is stale at the next.  A session wrote if it
    flushed changes or ran an ORM INSERT/UPDATE/DELETE; the queue's idle polls (a SELECT …
    FOR UPDATE that finds nothing) commit without writing and leave the count, so they no
    longer rebuild every cached status a few times a second."""

    count = 0
    guard = threading.Lock()
    KEY = "ccert_wrote"

    @classmethod
    def wrote(cls, session: Session, *_: Any) -> None:
        session.info[cls.KEY] = True

    @classmethod
    def dml(cls, state: ORMExecuteState) -> None:
        if state.is_insert or state.is_update or state.is_delete:
            state.session.info[cls.KEY] = True

    @classmethod
    def bump(cls, session: Session) -> None:
        if session.info.pop(cls.KEY, False):
            with cls.guard:
                cls.count += 1


event.listen(Session, "after_flush", _Commits.wrote)
event.listen(Session, "do_orm_execute", _Commits.dml)
event.listen(Session, "after_commit", _Commits.bump)  # a rolled-back write: one extra bump


class CampaignService:
    def __init__(
        self,
        session_factory: sessionmaker[Session],
        *,
        n_bands: int = 24,
        executor: Executor | None = None,
        background: bool = True,
        warm_ready: bool = True,
        chunk_entries: int | None = None,
        margin_block: int | None = None,
        signing_key: Path | None = None,
    ) -> None:
        """``background=False``: no embedded precompute thread (Zenoh workers run those
        jobs); exact gaps / κ bands a request needs are still computed in the request
        thread unless a worker claimed them first.

        ``chunk_entries``: target (SISO-equivalent) entries per gap-table chunk job, and
        ``margin_block``: controllers per model-margin job (None: the workers' defaults,
        ``ccert.workers.gaptable.DEFAULT_CHUNK_ENTRIES`` / ``MARGIN_JOB_CONTROLLERS``).  A
        table of one chunk is computed by the precompute job itself.

        ``signing_key``: the Ed25519 key file that signs certificates (made on first use,
        mode 0600); None: certificates are unsigned.

        ``warm_ready``: load a campaign into the prepared cache in a background thread as
        soon as its precomputation commits, so that its first ``GET /next`` does not wait
        for its table to be read."""
        self.signing_key = signing_key
        self.warm_ready = warm_ready
        self._sf = session_factory
        self.session_factory = session_factory
        self.n_bands = n_bands
        self.chunk_entries = chunk_entries
        self.margin_block = margin_block
        self.executor: Executor = executor or EmbeddedExecutor(
            session_factory,
            lambda s, job, result: precompute.store_result(self, s, job, result),
            background=background,
        )
        # ready campaigns' prepared data (immutable once ready), least recently used last out:
        # unbounded, a long-running coordinator grew by megabytes per campaign
        self._prepared: OrderedDict[int, Prepared] = OrderedDict()
        self._prepared_guard = threading.Lock()
        self._loading: dict[int, threading.Lock] = {}  # one load of a campaign at a time
        # precomputing campaigns' engine tables, filled as their tiles commit
        self._assemblies = TableAssemblies(precompute.PREPARED_CACHE_BYTES)
        # campaign statuses by id: (commit count, monotonic time, status, JSON), newest last
        self._status: OrderedDict[int, tuple[int, float, CampaignStatus, bytes]] = OrderedDict()
        self._status_guard = threading.Lock()
        self._status_rebuilds = _InFlight()
        self._token_refreshes = _InFlight()
        self._status_locks: dict[int, threading.Lock] = {}  # one rebuild of a status at a time
        # valid tokens by hash: (monotonic time, identity); campaigns' owning projects
        self._tokens: OrderedDict[str, tuple[float, tokens.Identity]] = OrderedDict()
        self._owners: dict[int, int | None] = {}
        # certify/reject levels, accept_asserted_bounds and "is a k-cell campaign" by campaign
        self._levels: dict[int, tuple[float, float, bool, bool]] = {}
        self._locks: dict[int, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        # the recommended test length of a proposal (campaign, controller) → test_design
        self._designs: dict[tuple[int, int], dict[str, Any]] = {}
        # live tests streamed by labs (ccert.schemas.lab_stream)
        self.live = LiveStreams(self)
        # decisions of an uploaded record's estimate are stored when its job commits
        self.replanner = Replanner(lambda cid: decisions.plan_campaign(self, cid, "coordinator"))

    def _lock(self, campaign_id: int) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault(campaign_id, threading.Lock())

    # ------------------------------------------------------------------ tokens

    def create_token(
        self,
        role: str,
        label: str | None,
        actor: str,
        *,
        project: str | None = None,
        expires_at: datetime | None = None,
        expires_in: str | None = None,
    ) -> TokenCreated:
        """A new API token (:func:`ccert.service.tokens.create_token`)."""
        return TokenCreated.model_validate(
            tokens.create_token(
                self._sf,
                role,
                label,
                actor,
                project=project,
                expires_at=expires_at,
                expires_in=expires_in,
            )
        )

    def ensure_token(self, token: str, role: str, label: str, actor: str = "bootstrap") -> None:
        """Store ``token`` with ``role`` unless it is already known (start-up bootstrap)."""
        tokens.ensure_token(self._sf, token, role, label, actor)

    def list_tokens(self) -> list[TokenInfo]:
        """Every token without its secret (:func:`ccert.service.tokens.list_tokens`)."""
        return [TokenInfo.model_validate(t) for t in tokens.list_tokens(self._sf)]

    def revoke_token(self, token_id: int, actor: str, caller: int) -> TokenInfo:
        """Revoke a token (idempotent; :func:`ccert.service.tokens.revoke_token`)."""
        row, _changed = tokens.revoke_token(self._sf, token_id, actor, caller=caller)
        with self._status_guard:
            self._tokens.clear()
        return TokenInfo.model_validate(row)

    def cached_identity(self, token: str) -> tokens.Identity | None:
        """The identity of a bearer token from memory (valid for up to ``TOKEN_TTL``
        seconds, never past its expiry), or None: then :meth:`authenticate` asks the
        database.  Never blocks (the API's event loop calls it)."""
        return self._known_identity(hash_token(token), rebuild=True)

    def _known_identity(self, key: str, rebuild: bool) -> tokens.Identity | None:
        """The cached identity of token hash ``key`` if it is fresh, or (``rebuild``) if it
        expired while another caller's refresh of it is in flight; never past its expiry."""
        now = time.monotonic()
        with self._status_guard:
            hit = self._tokens.get(key)
            if hit is None:
                return None
            fresh = now - hit[0] < TOKEN_TTL or (
                rebuild and not self._token_refreshes.claim(key, now)
            )
        exp = hit[1].expires_at
        if fresh and (exp is None or exp > datetime.now(UTC)):
            return hit[1]
        return None

    def authenticate(self, token: str) -> tokens.Identity:
        """The identity of a bearer token, or :class:`~ccert.service.errors.Unauthenticated`
        (a valid one from memory for up to ``TOKEN_TTL`` seconds, never past its expiry)."""
        key = hash_token(token)
        hit = self._known_identity(key, rebuild=False)
        if hit is not None:
            return hit
        now = time.monotonic()
        try:
            who = tokens.authenticate(self._sf, token)
        except Unauthenticated:
            with self._status_guard:  # revoked elsewhere: served to nobody, stale or not
                self._tokens.pop(key, None)
            raise
        finally:
            with self._status_guard:
                self._token_refreshes.done(key)
        with self._status_guard:
            self._tokens[key] = (now, who)
            self._tokens.move_to_end(key)
            while len(self._tokens) > TOKEN_CACHE:
                self._tokens.popitem(last=False)
        return who

    # ------------------------------------------------------------------ projects

    def create_project(self, name: str, actor: str) -> ProjectInfo:
        """A new project (:func:`ccert.service.projects.create_project`)."""
        return ProjectInfo.model_validate(projects.create_project(self._sf, name, actor))

    def list_projects(self) -> list[ProjectInfo]:
        return [ProjectInfo.model_validate(p) for p in projects.list_projects(self._sf)]

    def owner_known(self, campaign_id: int) -> bool:
        """Whether the campaign's project is in memory (then
        :meth:`check_campaign_project` does not touch the database)."""
        return campaign_id in self._owners

    def check_campaign_project(self, campaign_id: int, project_id: int | None) -> None:
        """:class:`~ccert.service.errors.NotFound` unless campaign ``campaign_id`` exists
        and belongs to project ``project_id`` (the same message as for no campaign).  A
        campaign's project never changes, so it is looked up once."""
        owner = self._owners.get(campaign_id)
        if owner is None:
            owner = create.campaign_project(self, campaign_id)
            if owner is not None:
                self._owners[campaign_id] = owner
        if owner is None or project_id is None or owner != project_id:
            raise NotFound(f"campaign {campaign_id} does not exist")

    # ------------------------------------------------------------------ delegated

    def create_campaign(
        self,
        data: Any,
        actor: str,
        *,
        project_id: int | None = None,
        project: str | None = None,
    ) -> CampaignCreated:
        """Validate a campaign spec, store it and queue its precomputation (one transaction).

        It belongs to project ``project_id`` (a team token's own), else to the project named
        ``project`` (admin), else to ``default``; naming a project together with
        ``project_id`` is refused."""
        return CampaignCreated.model_validate(
            create.create_campaign(self, data, actor, project_id=project_id, project=project)
        )

    def list_campaigns(self, project_id: int | None = None) -> list[CampaignSummary]:
        """The campaigns of project ``project_id`` (None: every project's), oldest first."""
        return [CampaignSummary.model_validate(c) for c in create.list_campaigns(self, project_id)]

    def status(self, campaign_id: int) -> CampaignStatus:
        """State, counts, and what a lab needs to build test results (``GET /campaigns/{id}``).

        Served from a cache while nothing changed, with no SQL: the status is rebuilt after
        any transaction of this process commits (every change a status shows is written by
        the coordinator) or after ``STATUS_TTL`` seconds (a bound on the lag behind writes
        by other processes)."""
        return self._cached_status(campaign_id)[0]

    def status_json(self, campaign_id: int) -> bytes:
        """:meth:`status` as JSON, serialized once per cached status."""
        return self._cached_status(campaign_id)[1]

    def cached_status_json(self, campaign_id: int) -> bytes | None:
        """The cached status's JSON if it is current and no re-plan of the campaign is
        pending, else None (then :meth:`status_json`).  Never blocks: the API's event loop
        serves a hit without a thread hop."""
        if not self.replanner.settled(campaign_id):
            return None
        version = _Commits.count
        now = time.monotonic()
        with self._status_guard:
            hit = self._status.get(campaign_id)
            if hit is None or hit[0] != version:
                return None
            if now - hit[1] < STATUS_TTL or not self._status_rebuilds.claim(campaign_id, now):
                self._status.move_to_end(campaign_id)
                return hit[3]
        return None  # expired: this caller rebuilds it (the others are served it meanwhile)

    def _cached_status(self, campaign_id: int) -> tuple[CampaignStatus, bytes]:
        self.replanner.settle(campaign_id)  # include the decisions of committed estimates
        with self._status_guard:
            lock = self._status_locks.setdefault(campaign_id, threading.Lock())
        try:
            with lock:  # concurrent misses wait for one rebuild, then hit
                now = time.monotonic()
                version = _Commits.count  # read before the status it will key
                with self._status_guard:
                    hit = self._status.get(campaign_id)
                    if hit is not None and hit[0] == version and now - hit[1] < STATUS_TTL:
                        self._status.move_to_end(campaign_id)
                        return hit[2], hit[3]
                st = CampaignStatus.model_validate(create.status(self, campaign_id))
                body = st.model_dump_json().encode()
                with self._status_guard:
                    self._status[campaign_id] = (version, now, st, body)
                    self._status.move_to_end(campaign_id)
                    while len(self._status) > STATUS_CACHE:
                        old, _ = self._status.popitem(last=False)
                        self._status_locks.pop(old, None)
                return st, body
        finally:
            with self._status_guard:
                self._status_rebuilds.done(campaign_id)
                if campaign_id not in self._status:  # e.g. not found: keep no lock for it
                    self._status_locks.pop(campaign_id, None)

    def store_worker_result(self, s: Session, job: Job, result: JobResult) -> dict[str, Any] | None:
        """The Dispatcher's result writer: campaign kinds go through the embedded executor's
        writer, in the transaction ``queue.complete`` opened after checking the fencing
        token; the protocol's other kinds keep the default."""
        return precompute.store_worker_result(self, s, job, result)

    def mark_failed_precomputes(self, actor: str = "coordinator") -> list[int]:
        """Campaigns still precomputing one of whose precompute, margin or table-chunk jobs
        failed for good → ``failed`` with that job's error."""
        return precompute.mark_failed_precomputes(self, actor)

    def _prepare(self, campaign_id: int) -> Prepared:
        return precompute.prepare(self, campaign_id)

    def _load_lock(self, campaign_id: int) -> threading.Lock:
        with self._locks_guard:
            return self._loading.setdefault(campaign_id, threading.Lock())

    def warm(self, campaign_id: int) -> threading.Thread | None:
        """Load a campaign that just turned ready into the prepared cache, in the
        background (after the transaction that made it ready committed); None when
        ``warm_ready`` is off."""
        if not self.warm_ready:
            return None

        def run() -> None:
            try:
                self._prepare(campaign_id)
            except Exception:  # the next request loads it and reports the error
                log.exception("warming campaign %d failed", campaign_id)

        t = threading.Thread(target=run, name=f"ccert-warm-{campaign_id}", daemon=True)
        t.start()
        return t

    def forget(self, campaign_id: int) -> None:
        """Drop a campaign's prepared data and proposal designs from the caches (it is
        done: nothing more is planned for it; a later request loads it again)."""
        with self._prepared_guard:
            self._prepared.pop(campaign_id, None)
        self._assemblies.drop(campaign_id)
        for key in [k for k in list(self._designs) if k[0] == campaign_id]:
            self._designs.pop(key, None)

    def next_test(self, campaign_id: int, actor: str) -> NextTest:
        """The proposed test, or done (``GET /campaigns/{id}/next``)."""
        return NextTest.model_validate(decisions.next_test(self, campaign_id, actor))

    def record_test(
        self, campaign_id: int, data: Any, actor: str, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        """Store a test result (idempotent on its content and on ``idempotency_key``), then
        re-plan.  Returns the response and whether the result is new."""
        if kcell.is_kcell_campaign(self, campaign_id):
            raise kcell.not_finite(campaign_id)
        return records.record_test(self, campaign_id, data, actor, idempotency_key)

    def upload_record(
        self, campaign_id: int, data: Any, actor: str, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        """Store a raw test record (``test-upload/1``) and queue its ``campaign.estimate``
        job; returns the response and whether the record is new."""
        if kcell.is_kcell_campaign(self, campaign_id):
            raise kcell.not_finite(campaign_id)
        return records.upload_record(self, campaign_id, data, actor, idempotency_key)

    def tests(self, campaign_id: int) -> dict[str, Any]:
        """The campaign's tests: uploaded results and records, their status and bounds."""
        return records.list_tests(self, campaign_id)

    def test(self, campaign_id: int, test_id: str) -> dict[str, Any]:
        """One test: its estimate and bounds, warnings, and the estimate job."""
        return records.get_test(self, campaign_id, test_id)

    def decisions(self, campaign_id: int) -> Decisions:
        """Status and evidence per controller (``GET /campaigns/{id}/decisions``)."""
        return Decisions.model_validate(decisions.decisions(self, campaign_id))

    def cells(self, campaign_id: int) -> dict[str, Any]:
        """A done k-cell campaign's cells and tests (``GET /campaigns/{id}/cells``)."""
        return kcell.cells(self, campaign_id)

    def certificate(self, campaign_id: int, actor: str) -> dict[str, Any]:
        """The certificate of the stored facts (``service.certificate`` format; a k-cell
        campaign's: ``ccert-kcell-certificate/1``), signed with the site key when the
        service has one."""
        key = None
        if self.signing_key is not None:
            from ..signing import load_or_create_key

            self.signing_key.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            key, _made = load_or_create_key(self.signing_key)
        if kcell.is_kcell_campaign(self, campaign_id):
            return kcell.certificate(self, campaign_id, key)
        doc = decisions.certificate(self, campaign_id, actor)
        if key is None:
            return doc
        from ..certificate import sign_certificate

        return sign_certificate(doc, key)
