"""A campaign's precomputation split into model-margin and gap-table chunk jobs.

The precompute job lays out ``campaign.margins`` and ``campaign.gap_chunk`` jobs; each chunk
computes rows [r0, r1) of the upper triangle with the table engine's own kernels.  Checked
against the one-shot ``gap_table`` (the precompute job's inline path) bit for bit, values and
exact flags:

- the block function itself (SISO with the Lemma 3.3.1 pruning, F100 MIMO);
- the embedded executor on SQLite and PostgreSQL;
- two real Zenoh worker processes on loopback (the chunks are spread over both, a duplicate
  or stale submission is refused and stores nothing);
- a worker SIGKILLed in the middle of a chunk (one stored chunk per block at the end; in
  tests/fault/test_loopback_kills.py, slow);
- fencing at the queue (an expired lease's late result stores nothing) and a chunk that
  fails for good failing its campaign.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.signal as sig
import zenoh
from pydantic import TypeAdapter
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.documents import load_controller_set, parse_system
from ccert.schemas.messages import (
    JobPayload,
    Keys,
    MarginsOutcome,
    PrecomputeJob,
    PrecomputeOutcome,
    ResultAck,
    ResultSubmission,
    TableChunkOutcome,
    decode,
    encode,
)
from ccert.service.campaigns import CampaignService
from ccert.service.db import (
    AuditLog,
    Campaign,
    Controller,
    GapTableChunk,
    Job,
    ModelMargin,
    PlantModel,
    make_engine,
    make_session_factory,
)
from ccert.service.db.models import floor_float32
from ccert.service.errors import Conflict
from ccert.service.executor import CampaignJobQueue, EmbeddedExecutor
from ccert.service.gap_matrix import QuantizedGaps
from ccert.service.job_kinds import KIND_GAP_CHUNK, KIND_MARGINS, KIND_PRECOMPUTE, KINDS
from ccert.service.queue import DuplicateCompletionError, StaleLeaseError
from ccert.service.tokens import create_token
from ccert.service.zenoh_transport import LocalWorkers, ResultKindError, client_config
from ccert.workers import gaptable as gt
from ccert.workers import table_wnc
from ccert.workers.lti import StateSpace, ss
from ccert.workers.margin import diag_scaling, scale_controller
from ccert.workers.runtime import jobs
from tests.conftest import EXAMPLES, example
from tests.helpers import free_port, migrated_url

_payload: TypeAdapter[Any] = TypeAdapter(JobPayload)
ALL_FIELDS = ("nugap", "exact", "kappa_grid", "wnc", "wnc_source")


# --------------------------------------------------------------------------- helpers


def park_family(n: int, seed: int) -> list[tuple[float, float]]:
    """(ρ1, ρ2) of Park's SISO family C(z) = ρ1 z/(z + ρ2), dt = 1, ρ ~ U[−0.6, 0.6]: some
    loops with P̂ are unstable, so the WNC is settled both by Lemma 3.3.1 and by counting."""
    return [
        (float(a), float(b)) for a, b in np.random.default_rng(seed).uniform(-0.6, 0.6, size=(n, 2))
    ]


def park_systems(n: int, seed: int) -> list[StateSpace]:
    out = []
    for r1, r2 in park_family(n, seed):
        A, B, C, D = sig.tf2ss([r1, 0.0], [1.0, r2])
        out.append(ss(A, B, C, D, 1.0))
    return out


def siso_spec(n: int, seed: int) -> dict[str, Any]:
    plant = json.loads((EXAMPLES / "park_siso_plant_model.json").read_text())
    ctrls = [
        {"id": f"rho{k}", "system": {"type": "tf", "num": [r1, 0.0], "den": [1.0, r2], "dt": 1.0}}
        for k, (r1, r2) in enumerate(park_family(n, seed))
    ]
    return {
        "name": f"park family n={n}",
        "plant": plant,
        "controllers": ctrls,
        "alpha": 0.3,
        "strategy": "ccert",
    }


_REFERENCE: dict[str, PrecomputeOutcome] = {}


def reference(stored_spec: dict[str, Any]) -> PrecomputeOutcome:
    """The one-shot precomputation (``gap_table`` over the whole set) of a stored spec."""
    key = json.dumps(stored_spec, sort_keys=True)
    if key not in _REFERENCE:
        out = jobs.run_job(
            PrecomputeJob(campaign_id=0, spec=stored_spec, n_bands=24, chunk_entries=2**26)
        )
        assert isinstance(out, PrecomputeOutcome) and not out.chunked
        _REFERENCE[key] = out
    return _REFERENCE[key]


def session_factory(url: str) -> sessionmaker[Session]:
    return make_session_factory(make_engine(url))


def wait_for(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def wait_ready(svc: CampaignService, cid: int, timeout: float = 120.0) -> dict[str, Any]:
    def state() -> str | None:
        with svc.session_factory() as s:
            got = s.scalar(select(Campaign.state).where(Campaign.id == cid))
        return None if got == "precomputing" else got

    wait_for(state, timeout, f"campaign {cid} to leave precomputing")
    st = svc.status(cid).model_dump(mode="json")
    assert st["status"] == "ready", st
    return st


def stored(sf: sessionmaker[Session], cid: int) -> dict[str, Any]:
    """The campaign's stored table (values and exact flags, assembled), chunks and margins."""
    with sf() as s:
        c = s.get(Campaign, cid)
        assert c is not None
        n = int(
            s.scalar(
                select(func.count()).select_from(Controller).where(Controller.campaign_id == cid)
            )
            or 0
        )
        rows = s.scalars(
            select(GapTableChunk)
            .where(GapTableChunk.campaign_id == cid)
            .order_by(GapTableChunk.row_start)
        ).all()
        V = np.full((n, n), np.nan)
        E = np.zeros((n, n), dtype=bool)
        known = np.zeros((n, n), dtype=bool)
        for ch in rows:
            v, e = ch.unpack()
            block = np.s_[ch.row_start : ch.row_stop, ch.col_start : ch.col_stop]
            assert not known[block].any(), "two chunks cover one entry"
            V[block], E[block], known[block] = v, e, True
        assert (known | known.T).all(), "the chunks do not cover the table"
        V = np.where(known, V, V.T)
        E = np.where(known, E, E.T)
        ctrl = {
            x.id: x.index
            for x in s.scalars(select(Controller).where(Controller.campaign_id == cid))
        }
        margins = sorted(
            (ctrl[m.controller_id], m.b, m.b_lower, m.stable, m.omega_peak, m.bound_kind)
            for m in s.scalars(select(ModelMargin).where(ModelMargin.campaign_id == cid))
        )
        chunk_jobs = s.scalars(
            select(Job).where(Job.campaign_id == cid, Job.kind == KIND_GAP_CHUNK).order_by(Job.id)
        ).all()
        return {
            "n": n,
            "spec": c.spec,
            "state": c.state,
            "nugap": V,
            "exact": E,
            "chunks": [
                (ch.row_start, ch.row_stop, ch.col_start, ch.col_stop, ch.job_id) for ch in rows
            ],
            "margins": margins,
            "chunk_jobs": [
                (
                    j.id,
                    j.dedup_key,
                    j.status,
                    j.lease_owner,
                    j.priority,
                    j.payload["row_start"],
                    j.payload["row_stop"],
                    j.payload.get("col_start", j.payload["row_start"]),
                    j.payload.get("col_stop", n),
                    len(j.payload["controllers"]),
                )
                for j in chunk_jobs
            ],
            "ready_audits": int(
                s.scalar(
                    select(func.count())
                    .select_from(AuditLog)
                    .where(AuditLog.action == "campaign.ready", AuditLog.entity_id == str(cid))
                )
                or 0
            ),
        }


def assert_equals_one_shot(got: dict[str, Any]) -> None:
    ref = reference(got["spec"])
    assert ref.nugap is not None and ref.exact is not None
    assert ref.b_model is not None and ref.margins is not None
    # bit for bit, after the storage's rounding down to float32 (GapTableChunk)
    np.testing.assert_array_equal(got["nugap"], floor_float32(np.array(ref.nugap)))
    np.testing.assert_array_equal(got["exact"], np.array(ref.exact))
    want = [
        (k, b, m.b_lower, m.stable, m.omega_peak, m.bound_kind)
        for k, (b, m) in enumerate(zip(ref.b_model, ref.margins, strict=True))
    ]
    assert got["margins"] == want


def assert_one_chunk_per_block(got: dict[str, Any]) -> None:
    cid_jobs = {j[0]: j for j in got["chunk_jobs"]}
    assert len(got["chunk_jobs"]) > 1
    assert len(got["chunks"]) == len(cid_jobs)
    edges = sorted({(r0, r1) for r0, r1, _c0, _c1, _j in got["chunks"]})
    assert edges[0][0] == 0 and edges[-1][1] == got["n"]
    assert all(a[1] == b[0] for a, b in itertools.pairwise(edges))
    for r0, r1, c0, c1, job_id in got["chunks"]:
        _jid, key, status, _owner, priority, jr0, jr1, jc0, jc1, n_ctrl = cid_jobs[job_id]
        assert (r0, r1, c0, c1) == (jr0, jr1, jc0, jc1)
        assert (c0, c1) in edges and c0 >= r0  # a square tile of the layout, k ≤ l
        # a tile's job carries its own controllers only (a strip carried n − r0)
        assert n_ctrl == (r1 - r0) + (0 if c0 == r0 else c1 - c0)
        assert status == "done" and priority == 0
        assert key.endswith(f":chunk:{r0}:{c0}")
    assert len(got["chunks"]) == len(edges) * (len(edges) + 1) // 2
    assert got["ready_audits"] == 1 and got["state"] == "ready"


# --------------------------------------------------------------------------- the numerics


def test_chunk_layout_covers_the_upper_triangle() -> None:
    for n, q, c, target in (
        (1, 2, 1, 10),
        (7, 2, 1, 1),
        (96, 2, 1, 400),
        (2000, 2, 1, 131_072),
        (81, 10, 5, 131_072),
        (200, 10, 5, 50_000),
        (45, 4, 2, 10),
    ):
        chunks = gt.table_chunks(n, q, c, target)
        assert chunks[0][0] == 0 and chunks[-1][1] == n
        assert all(a[1] == b[0] and a[0] < a[1] for a, b in itertools.pairwise(chunks))
        align = 1 if c == 1 else gt.kernel_rows(n, q, c)
        w = gt.entry_weight(q, c)
        for r0, r1 in chunks:
            assert r0 % align == 0 and (r1 % align == 0 or r1 == n)
            entries = sum(n - i for i in range(r0, r1))
            one_block = sum(n - i for i in range(r0, min(n, r0 + align)))
            assert entries * w <= max(target, one_block * w)
    assert len(gt.table_chunks(2000, 2, 1)) > 8  # a 2,000-controller set is many jobs
    assert gt.margin_blocks(10, 4) == [(0, 4), (4, 8), (8, 10)]


def _blocks_equal_table(
    ctrls: list[StateSpace], plant: StateSpace, target: int, n_omega: int, max_block_bytes: int
) -> int:
    t = gt.gap_table(ctrls, plant=plant, n_omega=n_omega, max_block_bytes=max_block_bytes)
    n = len(ctrls)
    q, c = ctrls[0].n_outputs + ctrls[0].n_inputs, ctrls[0].n_inputs
    chunks = gt.table_chunks(n, q, c, target, max_block_bytes)
    data = gt.controller_data(ctrls, t.omega, plant=plant, max_block_bytes=max_block_bytes)
    got = {f: np.zeros_like(getattr(t, f)) for f in ALL_FIELDS}
    for r0, r1 in chunks:
        # the controllers r0 … n − 1 only, their data computed apart from the others'
        part = (
            gt.controller_data(ctrls[r0:], t.omega, plant=plant, max_block_bytes=max_block_bytes)
            if r0 % 2
            else data[r0:]
        )
        blk = gt.gap_block(
            part, t.omega, rows=r1 - r0, n=n, row_start=r0, max_block_bytes=max_block_bytes
        )
        assert blk.shape == (r1 - r0, n - r0)
        for f in ALL_FIELDS:
            x = getattr(blk, f)
            got[f][r0:r1, r0:] = x
            got[f][r0:, r0:r1] = x.T
    for f in ALL_FIELDS:
        np.testing.assert_array_equal(got[f], getattr(t, f), err_msg=f)
    return len(chunks)


def test_gap_block_equals_gap_table_siso() -> None:
    ctrls = park_systems(70, 3)
    plant = example("park_siso_plant_model.json")
    assert _blocks_equal_table(ctrls, plant, 300, 256, gt.DEFAULT_MAX_BLOCK_BYTES) >= 8
    # rows of one controller per chunk, tiny memory blocks (kernel row blocks of 1 row)
    assert _blocks_equal_table(ctrls[:20], plant, 1, 64, 1) == 20


def test_gap_block_equals_gap_table_mimo_f100() -> None:
    _, allc = load_controller_set(EXAMPLES / "f100_controllers.json")
    ctrls = [allc[k] for k in range(28, 45)]  # 17 controllers around the nominal
    plant = example("f100_plant.json")
    # a memory bound of 4-row kernel blocks: MIMO chunks start on multiples of 4
    mbb = 4 * 2464 * len(ctrls)
    assert gt.kernel_rows(len(ctrls), 10, 5, mbb) == 4
    assert _blocks_equal_table(ctrls, plant, 500, 64, mbb) >= 3


# --------------------------------------------------------------------------- embedded


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_embedded_chunked_precompute_equals_one_shot(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    pg = request.getfixturevalue("pg_server") if backend == "postgresql" else None
    sf = session_factory(migrated_url(backend, tmp_path, pg))
    svc = CampaignService(sf, chunk_entries=400, margin_block=20)
    svc.executor.start()
    try:
        cid = svc.create_campaign(siso_spec(96, 7), "admin").id
        st = wait_ready(svc, cid)
        nxt = svc.next_test(cid, "admin")
    finally:
        svc.executor.stop()
    got = stored(sf, cid)
    assert_equals_one_shot(got)
    assert_one_chunk_per_block(got)
    assert {j[3] for j in got["chunk_jobs"]} == {EmbeddedExecutor.WORKER_ID}
    pre = st["precompute"]
    n_margins = 5  # 96 controllers, 20 per job
    assert pre["status"] == "done" and pre["error"] is None
    assert pre["jobs_total"] == pre["jobs_done"] == 1 + n_margins + len(got["chunk_jobs"])
    assert pre["jobs_failed"] == 0 and pre["chunks_stored"] == pre["chunks_total"] > 1
    assert st["band_edges"] and st["points"] and st["scaling"]["how"] == "none"
    # the campaign is usable: the planner proposes a test from the assembled table
    assert nxt.done is False and nxt.controller in st["controller_ids"]
    # the engine's table: the stored values' 16-bit lower bounds, every entry filled
    compact = svc._prepare(cid).nugap
    np.testing.assert_array_equal(compact.codes, QuantizedGaps.from_dense(got["nugap"]).codes)
    assert compact.missing() == 0
    # it was assembled as the tiles committed, not read back; a restarted coordinator reads
    # the stored chunks and gets the same codes
    assert svc._assemblies.hits == 1 and svc._assemblies.nbytes == 0
    again = CampaignService(sf)._prepare(cid).nugap
    np.testing.assert_array_equal(again.codes, compact.codes)


def test_a_chunked_mimo_campaign_settles_the_wnc_through_the_pivot(tmp_path: Path) -> None:
    """Park's 81 F100 controllers in tiles: the precompute job names the middle controller
    as the pivot, the margin jobs compute δν⁺ to it for their controllers (in parallel),
    the tiles are enqueued once the last margin job is stored, each carrying its
    controllers' bounds, and the assembled table equals the one-shot ``gap_table`` (which
    settles the WNC the same way) value for value and flag for flag."""
    spec = json.loads((EXAMPLES / "f100_campaign.json").read_text())
    spec.pop("scaling", None)
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, chunk_entries=40 * 10 * 40, margin_block=40)
    svc.executor.start()
    try:
        cid = svc.create_campaign(spec, "admin").id
        wait_ready(svc, cid, timeout=300)
    finally:
        svc.executor.stop()
    got = stored(sf, cid)
    assert_equals_one_shot(got)
    assert_one_chunk_per_block(got)
    n = got["n"]
    with sf() as s:
        pre = s.scalars(select(Job).where(Job.campaign_id == cid, Job.kind == KIND_PRECOMPUTE))
        layout = pre.one().result["layout"]
        margin_jobs = s.scalars(
            select(Job).where(Job.campaign_id == cid, Job.kind == KIND_MARGINS).order_by(Job.id)
        ).all()
        margins = [(j.id, j.finished_at, j.payload, j.result) for j in margin_jobs]
        tile_jobs = s.scalars(select(Job).where(Job.campaign_id == cid, Job.kind == KIND_GAP_CHUNK))
        tiles = [(j.id, j.created_at, j.payload) for j in tile_jobs]
        pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == cid)).one()
        scaling = pm.scaling
    assert layout["pivot"] == n // 2 and layout["pivot_uppers"] is None
    assert len(margins) > 1 and all(p["pivot_index"] == n // 2 for _i, _t, p, _r in margins)
    uppers = [x for _i, _t, _p, r in margins for x in r["pivot_uppers"]]
    # the margin jobs' bounds are the whole set's pivot_uppers, computed here directly
    scaled = [
        scale_controller(
            parse_system(c, "c"), diag_scaling(scaling["W_i"]), diag_scaling(scaling["W_o"])
        )
        for _i, _f, p, _r in margins
        for c in p["controllers"]
    ]
    want = table_wnc.pivot_uppers(scaled, n // 2)
    np.testing.assert_array_equal(uppers, want)
    assert uppers[n // 2] == 0.0
    assert max(uppers) < 0.5  # the F100 family is close: every pair goes by the triangle
    # the tiles came after the margin jobs: enqueued by the last one's transaction
    assert min(i for i, _c, _p in tiles) > max(i for i, _f, _p, _r in margins)
    finished = sorted(f for _i, f, _p, _r in margins)
    assert min(c for _i, c, _p in tiles) >= finished[-2]
    for _i, _c, p in tiles:
        r0, r1, c0, c1 = p["row_start"], p["row_stop"], p["col_start"], p["col_stop"]
        cols = uppers[c0:c1] if c0 != r0 else []
        assert p["uppers"] == uppers[r0:r1] + cols


def test_small_table_is_computed_by_the_precompute_job(tmp_path: Path) -> None:
    """A table of one chunk (Park's 73 controllers by default) needs no chunk jobs."""
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf)
    svc.executor.start()
    try:
        cid = svc.create_campaign(siso_spec(40, 1), "admin").id
        st = wait_ready(svc, cid)
    finally:
        svc.executor.stop()
    assert st["precompute"]["jobs_total"] == 1 and st["precompute"]["chunks_total"] == 0
    with sf() as s:
        kinds = set(s.scalars(select(Job.kind).where(Job.campaign_id == cid)))
    assert kinds == {KIND_PRECOMPUTE}
    got = stored(sf, cid)
    assert_equals_one_shot(got)


def test_prepared_campaigns_are_a_bounded_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A long-running coordinator keeps ready campaigns' prepared data within
    PREPARED_CACHE_BYTES (the soak benchmark saw it grow by megabytes per campaign; a large
    table is gigabytes); an evicted campaign is prepared again, equal, from the database,
    and one larger than the whole budget is still served."""
    import ccert.service.campaigns.precompute as svc_mod

    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, warm_ready=False)  # the cache's order is this test's alone
    svc.executor.start()
    try:
        cids = [svc.create_campaign(siso_spec(12, k), "admin").id for k in range(3)]
        for cid in cids:
            wait_ready(svc, cid)
        size = svc._prepare(cids[0]).nbytes()
        assert size >= 12 * 12 * 2  # at least the table
        monkeypatch.setattr(svc_mod, "PREPARED_CACHE_BYTES", int(2.5 * size))  # room for 2
        svc._prepared.clear()
        first = [svc._prepare(cid).nugap.codes.copy() for cid in cids]
        assert list(svc._prepared) == cids[1:]  # the least recently used went first
        again = svc._prepare(cids[0])  # evicted: rebuilt from the stored table
        assert list(svc._prepared) == [cids[2], cids[0]]
        np.testing.assert_array_equal(again.nugap.codes, first[0])
        assert svc.next_test(cids[1], "admin").controller is not None
        monkeypatch.setattr(svc_mod, "PREPARED_CACHE_BYTES", size // 2)  # smaller than one
        assert svc.next_test(cids[2], "admin").controller is not None
        assert list(svc._prepared) == [cids[2]]  # only the one in use stays
    finally:
        svc.executor.stop()


def test_finished_campaigns_loaded_again_are_kept_few(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A done campaign is dropped from the cache when it finishes; one read again later (a
    report, a duplicate upload) stays only among the MAX_FINISHED_PREPARED most recent, so
    a long-running coordinator does not keep every finished campaign up to the byte budget
    (the soak's steady growth).  Ready campaigns are not affected."""
    import ccert.service.campaigns.precompute as svc_mod
    from ccert.service.db import Campaign

    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, warm_ready=False)
    svc.executor.start()
    try:
        cids = [svc.create_campaign(siso_spec(12, k), "admin").id for k in range(4)]
        for cid in cids:
            wait_ready(svc, cid)
        with sf() as s, s.begin():  # three of them finished (the state a last plan stores)
            for cid in cids[:3]:
                s.get(Campaign, cid).state = "done"  # type: ignore[union-attr]
        monkeypatch.setattr(svc_mod, "MAX_FINISHED_PREPARED", 2)
        svc._prepared.clear()
        assert svc._prepare(cids[3]).finished is False
        for cid in cids[:3]:
            assert svc._prepare(cid).finished is True
        assert list(svc._prepared) == [cids[3], cids[1], cids[2]]  # the oldest done went
        assert svc.decisions(cids[0]).controllers  # still served, loaded again
    finally:
        svc.executor.stop()


# --------------------------------------------------------------------------- fencing, failure


def _prepared_service(
    tmp_path: Path, n: int, seed: int, **kw: Any
) -> tuple[CampaignService, sessionmaker[Session], int]:
    """A service without the background thread whose campaign's precompute job has run (in
    this thread, through the embedded executor): its margin and chunk jobs are queued."""
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, background=False, **kw)
    cid = svc.create_campaign(siso_spec(n, seed), "admin").id
    ex = svc.executor
    assert isinstance(ex, EmbeddedExecutor)
    assert ex.run_one([KIND_PRECOMPUTE])
    return svc, sf, cid


def _chunk_rows(sf: sessionmaker[Session], cid: int) -> int:
    with sf() as s:
        return int(
            s.scalar(
                select(func.count())
                .select_from(GapTableChunk)
                .where(GapTableChunk.campaign_id == cid)
            )
            or 0
        )


def test_stale_and_duplicate_chunk_results_store_nothing(tmp_path: Path) -> None:
    svc, sf, cid = _prepared_service(tmp_path, 60, 2, chunk_entries=300, margin_block=30)
    queue = CampaignJobQueue(svc, backoff_base=0.0)
    first = queue.claim("w1", [KIND_GAP_CHUNK], lease_seconds=0.05)
    assert first is not None
    payload = _payload.validate_python({**first.payload, "kind": first.kind})
    result = jobs.run_job(payload)
    assert isinstance(result, TableChunkOutcome)
    time.sleep(0.1)
    assert queue.expire_leases() == [first.id]  # w1's lease ran out: the job is re-queued
    second = queue.claim("w2", [KIND_GAP_CHUNK], lease_seconds=60)
    assert second is not None and second.id == first.id
    assert second.fencing_token > first.fencing_token

    def writer(s: Session, job: Job) -> dict[str, Any] | None:
        return svc.store_worker_result(s, job, result)

    # a result for another block is refused, stores nothing, and leaves the lease alone
    other = jobs.run_job(
        _payload.validate_python(
            {**first.payload, "kind": first.kind, "row_stop": first.payload["row_stop"] - 1}
        )
    )
    with pytest.raises(ResultKindError):
        queue.complete(
            second.id, second.fencing_token, lambda s, job: svc.store_worker_result(s, job, other)
        )
    assert _chunk_rows(sf, cid) == 0
    queue.complete(second.id, second.fencing_token, writer)  # w2's result is stored
    assert _chunk_rows(sf, cid) == 1
    with pytest.raises(StaleLeaseError):  # w1's late result (expired lease)
        queue.complete(first.id, first.fencing_token, writer)
    with pytest.raises(DuplicateCompletionError):  # w2 retrying its submission
        queue.complete(second.id, second.fencing_token, writer)
    assert _chunk_rows(sf, cid) == 1
    with sf() as s:
        ch = s.scalars(select(GapTableChunk).where(GapTableChunk.campaign_id == cid)).one()
        assert ch.job_id == second.id
        v, e = ch.unpack()
    rv, re_ = result.arrays()
    np.testing.assert_array_equal(v, floor_float32(rv))  # stored rounded down
    np.testing.assert_array_equal(e, re_)
    assert svc.status(cid).status == "precomputing"


def test_a_margins_result_without_the_asked_pivot_bounds_is_refused(tmp_path: Path) -> None:
    """The tiles of a pivot layout wait for the margin jobs' bounds: a margins result that
    leaves them out (a worker that does not know the field) stores nothing, and no tile
    job is enqueued before every margin job is stored (the status counts them already)."""
    spec = json.loads((EXAMPLES / "f100_campaign.json").read_text())
    spec.pop("scaling", None)
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, background=False, chunk_entries=40 * 10 * 40, margin_block=40)
    cid = svc.create_campaign(spec, "admin").id
    ex = svc.executor
    assert isinstance(ex, EmbeddedExecutor) and ex.run_one([KIND_PRECOMPUTE])
    queue = CampaignJobQueue(svc, backoff_base=0.0)
    claimed = queue.claim("w1", [KIND_MARGINS], lease_seconds=60)
    assert claimed is not None and "pivot" in claimed.payload
    result = jobs.run_job(_payload.validate_python({**claimed.payload, "kind": claimed.kind}))
    assert isinstance(result, MarginsOutcome) and result.pivot_uppers is not None
    bare = result.model_copy(update={"pivot_uppers": None})
    with pytest.raises(ResultKindError, match="no pivot bounds"):
        queue.complete(
            claimed.id, claimed.fencing_token, lambda s, job: svc.store_worker_result(s, job, bare)
        )

    def counts() -> tuple[int, int]:
        with sf() as s:
            margins = s.scalar(
                select(func.count()).select_from(ModelMargin).where(ModelMargin.campaign_id == cid)
            )
            tiles = s.scalar(
                select(func.count())
                .select_from(Job)
                .where(Job.campaign_id == cid, Job.kind == KIND_GAP_CHUNK)
            )
            return int(margins or 0), int(tiles or 0)

    assert counts() == (0, 0)
    # the status counts the tiles still to be enqueued
    pre = svc.status(cid).model_dump(mode="json")["precompute"]
    assert pre["chunks_total"] > 1 and pre["chunks_stored"] == 0
    queue.complete(
        claimed.id, claimed.fencing_token, lambda s, job: svc.store_worker_result(s, job, result)
    )
    assert counts() == (40, 0)  # one of the margin jobs stored: the tiles still wait
    while ex.run_one([KIND_MARGINS]):
        pass
    n_margins, n_tiles = counts()
    assert n_margins == 81 and n_tiles == pre["chunks_total"]


def test_a_chunk_that_fails_for_good_fails_its_campaign(tmp_path: Path) -> None:
    svc, sf, cid = _prepared_service(tmp_path, 40, 4, chunk_entries=200, margin_block=40)
    with sf.begin() as s:  # fault injection: one chunk job whose payload cannot be run
        jid = s.scalars(
            select(Job.id)
            .where(Job.campaign_id == cid, Job.kind == KIND_GAP_CHUNK)
            .order_by(Job.id.desc())
        ).first()
        job = s.get(Job, jid)
        assert job is not None
        job.payload = {**job.payload, "omega": [0.0]}
    ex = svc.executor
    assert isinstance(ex, EmbeddedExecutor)

    def failed() -> bool:
        ex.run_one(KINDS)
        return svc.status(cid).status == "failed"

    wait_for(failed, 60, "the campaign to fail")
    st = svc.status(cid).model_dump(mode="json")
    pre = st["precompute"]
    assert pre["jobs_failed"] == 1 and "gap-table chunk rows" in pre["error"]
    assert "ValidationError" in pre["error"]  # as the executor recorded the job's error
    with pytest.raises(Conflict, match="gap-table chunk rows"):
        svc._prepare(cid)
    with sf() as s:
        bad = s.get(Job, jid)
        assert bad is not None and bad.status == "failed" and bad.attempts == 3
        audit = s.scalars(
            select(AuditLog).where(
                AuditLog.action == "campaign.precompute_failed", AuditLog.entity_id == str(cid)
            )
        ).all()
    assert [a.after["job"] for a in audit if a.after] == [jid]

    # the workers' path: a margins job failing for good through the Dispatcher's queue
    (tmp_path / "b").mkdir()
    svc2, _sf2, cid2 = _prepared_service(tmp_path / "b", 40, 5, chunk_entries=200, margin_block=40)
    queue = CampaignJobQueue(svc2, backoff_base=0.0)
    for _ in range(3):
        c = queue.claim("w", [KIND_MARGINS])
        assert c is not None
        queue.fail(c.id, c.fencing_token, "w: LinAlgError: singular")
    st2 = svc2.status(cid2).model_dump(mode="json")
    assert st2["status"] == "failed"
    assert st2["precompute"]["error"].startswith("model margins of controllers [0, 40): ")


# --------------------------------------------------------------------------- Zenoh workers


class Coordinator:
    """A CampaignService without the embedded thread, its Dispatcher (in-process router on a
    free loopback port) and ``n`` real worker processes."""

    def __init__(self, tmp: Path, n_workers: int, **kw: Any) -> None:
        self.url = migrated_url("sqlite", tmp, None)
        self.sf = session_factory(self.url)
        self.svc = CampaignService(self.sf, background=False, **kw)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = Keys("pc-test")
        self.workers = LocalWorkers(
            [self.endpoint],
            CampaignJobQueue(self.svc),
            self.keys,
            n_workers=n_workers,
            store_result=self.svc.store_worker_result,
            lease_seconds=30.0,
            log_dir=str(tmp),
        )

    def __enter__(self) -> Coordinator:
        self.workers.start()
        assert self.workers.wait_alive(60), "workers did not connect"
        return self

    def __exit__(self, *_exc: object) -> None:
        self.workers.stop()


@pytest.fixture
def two_workers(tmp_path: Path) -> Iterator[Coordinator]:
    with Coordinator(tmp_path, 2, chunk_entries=400, margin_block=22) as co:
        yield co


def test_two_zenoh_workers_share_the_chunks(two_workers: Coordinator) -> None:
    co = two_workers
    cid = co.svc.create_campaign(siso_spec(110, 8), "admin").id
    st = wait_ready(co.svc, cid)
    got = stored(co.sf, cid)
    assert_equals_one_shot(got)
    assert_one_chunk_per_block(got)
    owners = {j[3] for j in got["chunk_jobs"]}
    assert owners == {"local-1", "local-2"}, got["chunk_jobs"]
    by = st["completed_by"]
    assert sum(by.get(w, {}).get(KIND_GAP_CHUNK, 0) for w in owners) == len(got["chunk_jobs"])
    assert EmbeddedExecutor.WORKER_ID not in by

    # over the wire, from another worker (its own token, the shared transport credential):
    # the completing token without the holder's lease secret is refused, an old token is
    # stale; neither stores anything
    jid = got["chunk_jobs"][0][0]
    with co.sf() as s:
        row = s.get(Job, jid)
        assert row is not None and row.completed_token is not None
        token, payload = row.completed_token, {**row.payload, "kind": row.kind}
    result = jobs.run_job(_payload.validate_python(payload))
    tester = str(create_token(co.sf, "worker", "tester", "test")["token"])
    session = zenoh.open(client_config([co.endpoint], config_file=co.workers.worker_config))
    try:
        acks = []
        for tok in (token, token - 1):
            sub = ResultSubmission(
                job_id=jid,
                lease_token=tok,
                lease_secret="0" * 32,
                worker_id="tester",
                credential=tester,
                result=result,
            )
            replies = list(session.get(co.keys.result, payload=encode(sub), timeout=10.0))
            assert replies and replies[0].ok is not None
            acks.append(decode(replies[0].ok.payload.to_bytes(), ResultAck))
    finally:
        session.close()  # type: ignore[no-untyped-call]
    assert [a.status for a in acks] == ["error", "stale"]
    assert acks[0].error is not None and acks[0].error.code == "unauthorized"
    assert stored(co.sf, cid)["chunks"] == got["chunks"]


@pytest.mark.slow
def test_two_zenoh_workers_compute_a_mimo_table_through_the_pivot(tmp_path: Path) -> None:
    """The pivot path over the wire: Park's 81 F100 controllers on two worker processes.
    Both compute margin jobs with the pivot's bounds, the last stored enqueues the tiles,
    both compute tiles, and the table equals the one-shot ``gap_table`` flag for flag."""
    spec = json.loads((EXAMPLES / "f100_campaign.json").read_text())
    spec.pop("scaling", None)
    with Coordinator(tmp_path, 2, chunk_entries=40 * 10 * 40, margin_block=10) as co:
        cid = co.svc.create_campaign(spec, "admin").id
        wait_ready(co.svc, cid, timeout=300)
        got = stored(co.sf, cid)
        with co.sf() as s:
            margin_jobs = s.scalars(
                select(Job).where(Job.campaign_id == cid, Job.kind == KIND_MARGINS)
            ).all()
            margins = [(j.lease_owner, j.result) for j in margin_jobs]
    assert_equals_one_shot(got)
    assert_one_chunk_per_block(got)
    assert {w for w, _r in margins} == {"local-1", "local-2"}
    assert all(len(r["pivot_uppers"]) == r["stop"] - r["start"] for _w, r in margins)
    assert {j[3] for j in got["chunk_jobs"]} == {"local-1", "local-2"}


# A worker SIGKILLed in the middle of a chunk: tests/fault/test_loopback_kills.py (slow).


@pytest.mark.parametrize("chunked", [False, True])
def test_a_campaign_is_loaded_into_the_cache_when_it_turns_ready(
    tmp_path: Path, chunked: bool
) -> None:
    """The commit that makes a campaign ready starts loading it (one table, one chunked),
    so its first GET /next does not read the table; a second load waits for the first."""
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, chunk_entries=400 if chunked else None, margin_block=20)
    svc.executor.start()
    try:
        cid = svc.create_campaign(siso_spec(40, 2), "admin").id
        wait_ready(svc, cid)
        deadline = time.monotonic() + 30
        while cid not in svc._prepared and time.monotonic() < deadline:
            time.sleep(0.05)
        assert cid in svc._prepared
        first = svc._prepared[cid]
        assert svc._prepare(cid) is first  # served from the cache, not loaded again
    finally:
        svc.executor.stop()
    with sf() as s:
        n_chunks = len(
            s.scalars(select(GapTableChunk.id).where(GapTableChunk.campaign_id == cid)).all()
        )
        n_jobs = len(
            s.scalars(
                select(Job.id).where(Job.campaign_id == cid, Job.kind == KIND_GAP_CHUNK)
            ).all()
        )
    assert (n_jobs > 0) == chunked and n_chunks >= 1


def test_a_done_campaign_leaves_the_prepared_cache(tmp_path: Path) -> None:
    """Once a campaign is done its prepared data (table, bases) is freed at the commit,
    so a long-running coordinator does not hold every finished campaign; asking again
    loads it again and gives the same answer."""
    sf = session_factory(migrated_url("sqlite", tmp_path, None))
    svc = CampaignService(sf, warm_ready=False)
    svc.executor.start()
    try:
        spec = {**siso_spec(12, 3), "alpha": 0.99}  # no b(P̂, C) reaches it: done at once
        cid = svc.create_campaign(spec, "admin").id
        other = svc.create_campaign(siso_spec(12, 4), "admin").id
        wait_ready(svc, cid)
        wait_ready(svc, other)
        assert not svc.next_test(other, "admin").done
        assert other in svc._prepared
        first = svc.next_test(cid, "admin")
        assert first.done
        assert cid not in svc._prepared and other in svc._prepared
        assert svc.next_test(cid, "admin") == first  # loaded again, the same answer
        with sf() as s:
            assert s.get(Campaign, cid).state == "done"  # type: ignore[union-attr]
    finally:
        svc.executor.stop()
