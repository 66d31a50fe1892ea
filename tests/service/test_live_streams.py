"""Live tests streamed from a lab (``ccert lab run``) to ``ccert serve`` over Zenoh.

Real components: ``python -m ccert serve`` in its own process (SQLite, the embedded router
with its credentials and access-control list, one worker process), ``ccert lab run``
processes with the ``lab`` Zenoh credential and a team token, and the simulated rig.

What must hold: the stream becomes the record of exactly the simulated samples (the sha256
of the same record uploaded by hand); a lab that leaves mid-stream and a coordinator
restarted mid-stream lose and duplicate no sample; an unstable loop is stopped by the growth
rule within two periods, and the stop is stored with its reason; bad requests are refused
with a reason and store nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from sqlalchemy import func, select

from ccert.schemas.documents import load_system, parse_campaign
from ccert.schemas.excitation_design import design_to_model
from ccert.schemas.lab_stream import LabBatch, LabFinish, LabOpen
from ccert.schemas.lti import from_state_space
from ccert.schemas.messages import Keys
from ccert.schemas.record_io import make_record, save_design
from ccert.schemas.record_meta import RecordMeta
from ccert.schemas.record_upload import canonical_record, record_bytes
from ccert.service.campaigns.live import longer_record_changes_nothing
from ccert.service.certificate import digest
from ccert.service.db import AuditLog, LabStream, LabStreamBatch
from ccert.service.engine import Facts, TestFact
from ccert.service.projects import create_project
from ccert.service.tokens import create_token
from ccert.workers.excitation import standard_design, zippered_design
from ccert.workers.lti import StateSpace
from ccert.workers.rig import simulate
from tests.helpers import wait_until
from tests.live_flow import Served, child_env

REPO = Path(__file__).resolve().parents[2]
EX = REPO / "examples"
API = "/api/v1"
DEPLOYMENT = "live"
SUBSET = ["rho=(-0.125,0.5)", "rho=(0.125,0.5)", "rho=(0.125,0.25)", "rho=(-0.125,0.25)"]
TESTED = "rho=(-0.125,0.5)"
N, K, BATCH = 128, 6, 32
PRIORS = {"from_model_safety": 3.0, "u_bar": 0.0, "noise_amplitude": 1e-4}
NOISE, SEED = 1e-4, 5

# ``ccert serve`` and ``ccert lab run`` processes do the work: the background child pytest
pytestmark = pytest.mark.in_child


def spec(**over: Any) -> dict[str, Any]:
    d = json.loads((EX / "park_siso_campaign.json").read_text())
    d["controllers"] = [c for c in d["controllers"] if c["id"] in SUBSET]
    d["alpha"] = 0.2
    d["name"] = "Park SISO subset (live tests)"
    return {**d, **over}


def controller(name: str) -> StateSpace:
    camp = parse_campaign(spec(), "campaign")
    return next(
        e.system.to_state_space() for e in camp.controller_set().controllers if e.id == name
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("live")
    srv = Served(root)
    try:
        srv.start()
        with srv.client() as c:
            r = c.post("/campaigns", json=spec())
            assert r.status_code == 201, r.text
            cid = r.json()["id"]

            def ready() -> bool:
                return bool(c.get(f"/campaigns/{cid}").json()["status"] == "ready")

            wait_until(ready, 120, "the campaign's precompute")
        design = zippered_design(dt=1.0, n_inputs=2, n_period=N, periods=K, n_pre=N // 2)
        save_design(design_to_model(design, plant_outputs=1), root / "design.json")
        standard = standard_design(dt=1.0, n_inputs=2, n_period=N, periods=4, n_pre=N)
        save_design(design_to_model(standard, plant_outputs=1), root / "standard.json")
        (root / "C.json").write_text(
            json.dumps(from_state_space(controller(TESTED)).model_dump(mode="json"))
        )
        (root / "priors.json").write_text(json.dumps(PRIORS))
        (root / "token.txt").write_text(srv.token)
        T = load_system(EX / "park_siso_plant_true.json")
        flipped = StateSpace(T.A, T.B, -25.0 * T.C, -25.0 * T.D, T.dt)  # the loop diverges
        (root / "unstable.json").write_text(
            json.dumps(from_state_space(flipped).model_dump(mode="json"))
        )
        yield {"srv": srv, "cid": cid, "root": root, "design": design, "standard": standard}
    finally:
        srv.stop()


def lab_run(
    ctx: dict[str, Any],
    *extra: str,
    plant: str | None = None,
    design: str = "design.json",
    **kw: Any,
) -> Any:
    root: Path = ctx["root"]
    srv: Served = ctx["srv"]
    argv = [
        sys.executable,
        "-m",
        "ccert",
        "lab",
        "run",
        str(ctx["cid"]),
        "--controller",
        TESTED,
        "--design",
        str(root / design),
        "--simulate-plant",
        plant or str(EX / "park_siso_plant_true.json"),
        "--controller-system",
        str(root / "C.json"),
        "--priors",
        str(root / "priors.json"),
        "--config",
        str(srv.data / "zenoh" / "lab.json5"),
        "--deployment",
        DEPLOYMENT,
        "--token-file",
        str(root / "token.txt"),
        "--noise",
        str(NOISE),
        "--seed",
        str(SEED),
        "--batch",
        str(BATCH),
        "--speed",
        "1000",
        "--json",
        *extra,
    ]
    if not kw.get("stops"):
        # the zippered design's weak bound is stopped as useless at once (tested below):
        # tests of the transport record the whole design
        argv.append("--until-end")
    if kw.get("background"):
        return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=root)
    p = subprocess.run(argv, capture_output=True, text=True, cwd=root, timeout=300)
    return p


def expected_record(  # type: ignore[no-untyped-def]
    design: Any,
    periods: int,
    plant: Path = EX / "park_siso_plant_true.json",
    experiments: int | None = None,
):
    """The record of the lab's simulation cut to ``periods`` of the first ``experiments``
    (default all): (body arrays, sha256)."""
    P = load_system(plant)
    out = simulate(
        P,
        controller(TESTED),
        design,
        rng=np.random.default_rng(SEED),
        noise=NOISE,
        noise_kind="uniform",
        u_bar=max(design.u_max),
    )
    e = design.n_experiments if experiments is None else experiments
    cut = dataclasses.replace(design, periods=periods, Q=design.Q[:, :e])
    meta = RecordMeta(
        dt=1.0,
        controller_id=TESTED,
        output_names=["y1"],
        input_names=["u1"],
        injected_names=list(design.channel_names),
        design=design_to_model(cut, plant_outputs=1),
        notes=f"live test on the simulated rig: noise uniform {NOISE:g}, seed {SEED}",
    )
    L = periods * design.n_period  # per experiment
    w, z = out.injected[:e, :L], out.measured[:e, :L]
    rec = make_record(meta, w, z[:, :, :1], z[:, :, 1:])
    return rec, hashlib.sha256(record_bytes(canonical_record(rec))).hexdigest()


def _ok(p: Any) -> Any:
    """A finished ``ccert lab run``, asserted to have succeeded."""
    assert p.returncode == 0, p.stderr
    return p


def wait_test(ctx: dict[str, Any], test_id: str) -> dict[str, Any]:
    """The test once its estimate job is done."""
    with ctx["srv"].client() as c:

        def got() -> dict[str, Any] | None:
            t = c.get(f"/campaigns/{ctx['cid']}/tests/{test_id}").json()
            return t if t["status"] != "estimating" else None

        return wait_until(got, 60, f"the estimate of {test_id}")  # type: ignore[no-any-return]


def stream_count(ctx: dict[str, Any]) -> int:
    with ctx["srv"].sessions()() as s:
        return int(s.scalar(select(func.count()).select_from(LabStream)) or 0)


def stream_rows(ctx: dict[str, Any], stream_id: str) -> tuple[LabStream, list[LabStreamBatch]]:
    with ctx["srv"].sessions()() as s:
        row = s.scalars(select(LabStream).where(LabStream.stream_id == stream_id)).one()
        batches = list(
            s.scalars(
                select(LabStreamBatch)
                .where(LabStreamBatch.stream_pk == row.id)
                .order_by(LabStreamBatch.seq)
            )
        )
        s.expunge_all()
    return row, batches


def stored_batches(ctx: dict[str, Any], stream_id: str) -> int:
    """How many batches of the stream are stored (-1: not opened yet)."""
    with ctx["srv"].sessions()() as s:
        n = s.scalar(select(LabStream.next_seq).where(LabStream.stream_id == stream_id))
    return -1 if n is None else int(n)


def test_a_streamed_test_is_the_record_of_its_samples(served: dict[str, Any]) -> None:
    p = lab_run(served, "--stream-id", "clean-1")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    # the zippered bound (b⁻ ≈ 0.02 < α) is useless at once; --until-end records it all
    assert out["stop"]["rule"] == "useless" and out["stop"]["samples"] == N
    assert out["stored_samples"] == N * K == out["planned_samples"]
    assert out["batches_sent"] == N * K // BATCH and out["resent"] == 0
    rec, sha = expected_record(served["design"], K)
    assert out["test"]["sha256"] == sha and out["test"]["samples"] == N * K
    row, batches = stream_rows(served, "clean-1")
    assert row.state == "finished" and row.test_record_id is not None
    assert [b.seq for b in batches] == list(range(N * K // BATCH))
    stored = np.concatenate([b.array() for b in batches])
    np.testing.assert_array_equal(stored[:, :2], rec.injected[0])  # bit for bit
    np.testing.assert_array_equal(stored[:, 2:], rec.measured[0])
    # the same record uploaded by hand is the same test (content-addressed)
    from ccert.schemas.record_upload import make_upload

    body = make_upload(rec.meta, rec.injected, rec.y, rec.u, PRIORS)
    with served["srv"].client() as c:
        r = c.post(f"/campaigns/{served['cid']}/tests", json=body)
        assert r.status_code == 200 and r.json()["duplicate"] is True, r.text
        assert r.json()["test_id"] == out["test"]["test_id"]
    t = wait_test(served, out["test"]["test_id"])
    assert t["status"] == "done", t
    # the live bound of the last period is the estimate job's bound of the record
    assert out["bound"]["periods"] == K and out["bound"]["kind"] == "deterministic"
    assert out["bound"]["b_lower"] == pytest.approx(t["b_lower"], rel=1e-9)
    # finishing again is answered with the same test (a lost reply is safe to resend)
    again = lab_run(served, "--stream-id", "clean-1")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["test"]["sha256"] == sha


def test_a_standard_design_is_streamed_experiment_after_experiment(
    served: dict[str, Any],
) -> None:
    """Park's two-experiment design: the record of both experiments, and the live bound at
    the last period equals the estimate job's (a much tighter bound than the zippered one)."""
    d = served["standard"]
    p = lab_run(served, "--stream-id", "standard-1", design="standard.json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stored_samples"] == out["planned_samples"] == 2 * d.n_record
    rec, sha = expected_record(d, d.periods)
    assert rec.injected.shape == (2, d.n_record, 2)
    assert out["test"]["sha256"] == sha and out["test"]["samples"] == 2 * d.n_record
    t = wait_test(served, out["test"]["test_id"])
    assert t["status"] == "done", t
    assert out["bound"]["periods"] == d.periods
    assert out["bound"]["b_lower"] == pytest.approx(t["b_lower"], rel=1e-9)
    zippered = wait_test(
        served, json.loads(_ok(lab_run(served, "--stream-id", "clean-1")).stdout)["test"]["test_id"]
    )
    assert t["b_lower"] > 5 * zippered["b_lower"]
    row, _ = stream_rows(served, "standard-1")
    assert len(row.bounds) == d.periods and row.samples == 2 * d.n_record


@pytest.mark.slow
def test_a_lab_that_leaves_mid_stream_resumes_without_loss_or_duplicate(
    served: dict[str, Any],
) -> None:
    first = lab_run(served, "--stream-id", "drop-1", "--leave-after", "7")
    assert first.returncode == 0, first.stderr
    out = json.loads(first.stdout)
    assert out["left_open"] and out["test"] is None and out["stored_samples"] == 7 * BATCH
    # the lab process is killed mid-stream too (no clean exit at all)
    p = lab_run(served, "--stream-id", "drop-1", "--speed", "20", background=True)

    wait_until(lambda: stored_batches(served, "drop-1") >= 10, 60, "more batches")
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    row, _ = stream_rows(served, "drop-1")
    assert row.state == "open"
    last = lab_run(served, "--stream-id", "drop-1")
    assert last.returncode == 0, last.stderr
    out = json.loads(last.stdout)
    _, sha = expected_record(served["design"], K)
    assert out["test"]["sha256"] == sha  # the fault-free run's record
    row, batches = stream_rows(served, "drop-1")
    assert [b.seq for b in batches] == list(range(N * K // BATCH)) and row.samples == N * K


def test_an_unstable_loop_is_stopped_by_the_growth_rule_within_two_periods(
    served: dict[str, Any],
) -> None:
    p = lab_run(served, "--stream-id", "unstable-1", plant=str(served["root"] / "unstable.json"))
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stop"]["rule"] == "unsafe" and "growth" in out["stop"]["reason"]
    assert out["stop"]["samples"] <= 2 * N
    assert out["stored_samples"] <= 2 * N + BATCH  # the lab stopped sending
    row, _ = stream_rows(served, "unstable-1")
    assert row.stop_rule == "unsafe" and row.stop_reason and row.stop_samples <= 2 * N
    with served["srv"].sessions()() as s:
        n = s.scalar(
            select(func.count())
            .select_from(AuditLog)
            .where(AuditLog.action == "lab_stream.stop", AuditLog.entity_id == str(row.id))
        )
    assert n == 1
    assert row.state == "finished"
    if out["test"] is not None:  # stopped in the second period: the first is the record
        assert out["test"]["samples"] == N
        t = wait_test(served, out["test"]["test_id"])
        assert t["status"] == "done" and t["stable"] is False and t["b_lower"] == 0, t
    again = lab_run(
        served, "--stream-id", "unstable-1", plant=str(served["root"] / "unstable.json")
    )
    assert again.returncode == 0 and json.loads(again.stdout)["stop"]["rule"] == "unsafe"


def request(ctx: dict[str, Any], msg: Any) -> Any:
    from ccert.lab_client import LabError, LabStreamer
    from ccert.workers.runtime.worker import client_config

    srv: Served = ctx["srv"]
    cfg = client_config(
        [f"tcp/127.0.0.1:{srv.zenoh_port}"], config_file=srv.data / "zenoh" / "lab.json5"
    )
    with zenoh.open(cfg) as session:
        st = LabStreamer(session, Keys(DEPLOYMENT), msg.credential, timeout=10, retry_for=5)
        try:
            return st.request(msg)
        except LabError as exc:
            return str(exc)


def opening(ctx: dict[str, Any], credential: str, stream_id: str, **over: Any) -> LabOpen:
    d = over.pop("design", ctx["design"])
    meta = RecordMeta(
        dt=d.dt,
        controller_id=over.pop("controller", TESTED),
        output_names=["y1"],
        input_names=["u1"],
        injected_names=list(d.channel_names),
        design=design_to_model(d, plant_outputs=1),
    )
    return LabOpen(
        credential=credential,
        campaign_id=over.pop("campaign_id", ctx["cid"]),
        stream_id=stream_id,
        meta=meta,
        priors=PRIORS,  # type: ignore[arg-type]
    )


def test_bad_lab_requests_are_refused_and_store_nothing(served: dict[str, Any]) -> None:
    srv: Served = served["srv"]
    sf = srv.sessions()
    team = srv.token
    worker = create_token(sf, "worker", "w-live", "test")["token"]
    create_project(sf, "other-lab", "test")
    other = create_token(sf, "team", "lab-2", "test", project="other-lab")["token"]

    def counts() -> tuple[int, int]:
        with sf() as s:
            return (
                int(s.scalar(select(func.count()).select_from(LabStream)) or 0),
                int(s.scalar(select(func.count()).select_from(LabStreamBatch)) or 0),
            )

    before = counts()
    assert "unauthorized" in request(served, opening(served, "not-a-token", "bad-1"))
    assert "cannot stream" in request(served, opening(served, worker, "bad-1"))
    # another project's lab does not see this campaign
    assert "not-found" in request(served, opening(served, other, "bad-1"))
    assert "not in campaign" in request(served, opening(served, team, "bad-1", controller="C9"))
    slow = zippered_design(dt=2.0, n_inputs=2, n_period=N, periods=K, n_pre=N // 2)
    assert "sampled at 1 s" in request(served, opening(served, team, "bad-1", design=slow))
    assert "no lab stream" in request(
        served, LabFinish(credential=team, stream_id="never-opened", batches=0)
    )
    assert counts() == before
    # an open stream: a wrong channel count and a finish that does not match are refused,
    # a batch ahead of the stream is answered with where it is, nothing stored
    r = request(served, opening(served, team, "bad-2"))
    assert r.status == "ok" and r.next_seq == 0
    wrong = LabBatch.pack(
        credential=team, stream_id="bad-2", seq=0, start=0, data=np.zeros((BATCH, 3))
    )
    assert "4 channels" in request(served, wrong)
    ahead = LabBatch.pack(
        credential=team, stream_id="bad-2", seq=5, start=5 * BATCH, data=np.zeros((BATCH, 4))
    )
    assert request(served, ahead).next_seq == 0
    assert "resend from batch 0" in request(
        served, LabFinish(credential=team, stream_id="bad-2", batches=3)
    )
    longer = dataclasses.replace(served["design"], periods=K + 1)
    assert "other content" in request(served, opening(served, team, "bad-2", design=longer))
    # another project's lab cannot see the stream either
    assert "no lab stream" in request(
        served, LabFinish(credential=other, stream_id="bad-2", batches=0)
    )
    assert counts() == (before[0] + 1, before[1])


def test_the_lab_credential_reaches_only_the_lab_key(served: dict[str, Any]) -> None:
    """The ``lab`` Zenoh user may query ``…/lab`` and nothing else: a claim (which would
    hand out job payloads) or a heartbeat gets no reply; the lab key answers."""
    from ccert.schemas.messages import ClaimRequest, encode
    from ccert.workers.runtime.worker import client_config

    srv: Served = served["srv"]
    cfg = client_config(
        [f"tcp/127.0.0.1:{srv.zenoh_port}"], config_file=srv.data / "zenoh" / "lab.json5"
    )
    keys = Keys(DEPLOYMENT)
    claim = encode(ClaimRequest(worker_id="lab-x", credential=srv.token, capacity=1))
    with zenoh.open(cfg) as session:
        for key in (keys.claim, keys.heartbeat, keys.result):
            assert list(session.get(key, payload=claim, timeout=2.0)) == []
        got = list(session.get(keys.lab, payload=b"{}", timeout=5.0))
    assert len(got) == 1 and got[0].ok is not None
    assert b'"status":"error"' in got[0].ok.payload.to_bytes()


def test_a_longer_record_changes_nothing_only_when_every_what_if_plan_agrees() -> None:
    """Park (2.16) / (2.14) through the engine: c1 at exact δν = 0.2 from the tested c0."""

    def facts(*tests: TestFact) -> Facts:
        return Facts(
            ["c0", "c1"],
            np.array([0.7, 0.7]),
            np.array([[0.0, 0.2], [0.2, 0.0]]),
            list(tests),
            0.3,
            0.3,
            exact_gaps={(0, 1): (0.2, True)},
        )

    # b⁻ = 0.45 certifies c0 but not c1; b⁺ = 0.6 could certify c1 too: keep testing
    assert longer_record_changes_nothing(facts(), 0, 0.45, 0.6) is None
    # b⁻ = 0.55 certifies both: nothing more to gain
    assert longer_record_changes_nothing(facts(), 0, 0.55, 0.6) == 2
    # b⁺ = 0.2 rejects c0; b⁻ = 0.1 could reject c1 too (sin(asin 0.1 + asin 0.2) < 0.3)
    assert longer_record_changes_nothing(facts(), 0, 0.1, 0.2) is None
    assert longer_record_changes_nothing(facts(), 0, 0.05, 0.08) == 2
    # c1 already certified by its own test: once c0 is certified, its bound cannot add more
    own = TestFact("T1", 1, 0.35, 0.4, "deterministic", True)
    assert longer_record_changes_nothing(facts(own), 0, 0.31, 0.6) == 2
    assert longer_record_changes_nothing(facts(own), 0, 0.29, 0.6) is None
    # without the exact gap stored, a plan needs it: then it is computed on the spot
    bare = dataclasses.replace(facts(), exact_gaps={})
    assert longer_record_changes_nothing(bare, 0, 0.55, 0.6) is None  # a need, no gaps
    asked: list[tuple[int, int]] = []

    def gap(i: int, j: int) -> tuple[float, bool]:
        asked.append((i, j))
        return 0.2, True

    assert longer_record_changes_nothing(bare, 0, 0.55, 0.6, gap) == 2
    assert longer_record_changes_nothing(bare, 0, 0.45, 0.6, gap) is None
    assert set(asked) == {(0, 1)}


@pytest.mark.slow
def test_a_coordinator_restarted_mid_stream_loses_and_duplicates_nothing(
    served: dict[str, Any],
) -> None:
    """SIGKILL of ``ccert serve`` (its router with it) while a lab streams at 20× real time;
    the lab resends until the restarted coordinator answers, and the stored record is the
    fault-free run's, sample for sample."""
    srv: Served = served["srv"]
    p = lab_run(served, "--stream-id", "restart-1", "--speed", "20", background=True)
    wait_until(lambda: stored_batches(served, "restart-1") >= 6, 60, "six batches")
    srv.kill()
    time.sleep(2.0)  # the lab's requests go unanswered meanwhile
    srv.start()
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    out = json.loads(stdout)
    assert out["resent"] > 0  # it did notice the outage
    _, sha = expected_record(served["design"], K)
    assert out["test"]["sha256"] == sha
    row, batches = stream_rows(served, "restart-1")
    assert [b.seq for b in batches] == list(range(N * K // BATCH))
    assert row.samples == N * K and row.state == "finished"


@pytest.mark.slow
def test_the_live_view_follows_a_stream_in_the_terminal_and_in_chromium(
    served: dict[str, Any], tmp_path: Path
) -> None:
    """``ccert campaign watch`` and the dashboard (headless Chromium) both follow a stream
    as it runs, from the Server-Sent Events of ``GET /campaigns/{id}/live``."""
    from tests.service.test_dashboard import CHROMIUM, Browser

    srv: Served = served["srv"]
    cid = served["cid"]
    env = {**child_env(), "CCERT_CONFIG": str(srv.data / "client.json")}
    watch = subprocess.Popen(
        [
            *(sys.executable, "-m", "ccert", "campaign", "watch", str(cid)),
            *("--stream", "watch-1", "--until-finished", "--timeout", "120"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=served["root"],
    )
    have_browser = os.path.exists(CHROMIUM) or shutil.which(CHROMIUM) is not None
    b = Browser(tmp_path / "chromium-profile") if have_browser else None
    try:
        if b is not None:
            b.call("Page.navigate", url=srv.url + "/")
            b.wait("document.readyState === 'complete'", "the page")
            b.js(
                f"document.getElementById('token').value = {json.dumps(srv.token)};"
                "document.querySelector('#login-form button').click()"
            )
            b.wait(f"document.querySelector('#campaigns tr[data-id=\"{cid}\"]')", "the row")
            b.js(f"document.querySelector('#campaigns tr[data-id=\"{cid}\"]').click()")
            # the first view of the Server-Sent Events is on the page (no stream may exist yet)
            b.wait("document.getElementById('live-streams').dataset.views", "the live view")
        lab = lab_run(served, "--stream-id", "watch-1", "--speed", "100", background=True)
        seen: set[int] = set()
        if b is not None:
            sel = json.dumps('.live-stream[data-stream="watch-1"]')

            bins_while_open: list[int] = []

            def finished() -> bool:
                got = b.js(
                    f"(() => {{ const e = document.querySelector({sel}); if (!e) return null; "
                    "const f = e.querySelectorAll('.live-chart')[1]; "
                    "const l = f ? f.querySelector('.line') : null; "
                    "return [+e.dataset.samples, e.dataset.state, "
                    "l ? l.getAttribute('points').split(' ').length : 0]; })()"
                )
                if got:
                    seen.add(int(got[0]))
                    if got[1] == "open":
                        bins_while_open.append(int(got[2]))
                return bool(got and got[1] == "finished")

            wait_until(finished, 120, "the finished stream on the page")
        stdout, stderr = lab.communicate(timeout=120)
        assert lab.returncode == 0, stderr
        out = json.loads(stdout)
        if b is not None:
            # it followed the stream while it ran, not only at its end
            assert any(0 < x < N * K for x in seen), seen
            assert max(seen) == N * K
            card = f"document.querySelector({sel})"
            # this zippered design fills its other-channel bins by Park's Lipschitz step:
            # b⁻ ≈ 0.02 < α, so after one period the stop rule says `useless` (the lab goes
            # on: --until-end), and the card shows the rule and why
            assert out["stop"]["rule"] == "useless", out["stop"]
            text = b.js(f"{card}.textContent")
            assert b.js(f"{card}.dataset.rule") == "useless"
            assert out["stop"]["reason"] in text and out["test"]["test_id"] in text
            # b⁻ … b⁺ at each of the K periods, with the α line; while the stream ran,
            # ‖T̂e‖ ± 2σ over the design's bins (the recursive estimate of a finished stream
            # is gone: the card says so)
            assert b.js(f"{card}.querySelector('.live-chart .level') !== null")
            pts = b.js(f"{card}.querySelector('.live-chart .line').getAttribute('points')")
            assert len(pts.split()) == K
            n_bins = len(served["design"].excited_bins())
            assert n_bins in bins_while_open, bins_while_open
            assert b.js(f"{card}.querySelectorAll('.live-chart').length") == 1
            assert "the stream is finished" in text
            b.screenshot(tmp_path / "live.png")
            assert (tmp_path / "live.png").stat().st_size > 1000
        w_out, w_err = watch.communicate(timeout=120)
        assert watch.returncode == 0, w_err
        lines = [x for x in w_out.splitlines() if "watch-1" in x]
        assert len(lines) >= 3  # at the start, while it ran, at the end
        assert "finished, test " + out["test"]["test_id"] in lines[-1]
        assert f"{N * K}/{N * K} samples" in lines[-1] and "b ∈ [" in lines[-1]
        assert "; useless: after 1 of 6 periods" in lines[-1]
    finally:
        if watch.poll() is None:
            watch.kill()
        if b is not None:
            b.close()
    # without Accept: text/event-stream, one JSON snapshot
    with srv.client() as c:
        view = c.get(f"/campaigns/{cid}/live").json()
        assert c.get("/campaigns/999999/live").status_code == 404
    one = next(s for s in view["streams"] if s["stream_id"] == "watch-1")
    assert one["state"] == "finished" and one["samples"] == N * K and len(one["bounds"]) == K
    assert view["alpha"] == 0.2 and one["test_id"] == out["test"]["test_id"]


def settled(c: Any, cid: int) -> dict[str, Any] | None:
    """The campaign's outcomes once every controller is decided, else None."""
    dec = c.get(f"/campaigns/{cid}/decisions").json()
    got = {d["controller"]: d["outcome"] for d in dec["controllers"]}
    return None if None in got.values() else got


def created(srv: Served, *docs: dict[str, Any]) -> list[int]:
    """The ids of new campaigns of these documents, once each is ready."""
    with srv.client() as c:
        ids = []
        for doc in docs:
            r = c.post("/campaigns", json=doc)
            assert r.status_code == 201, r.text
            ids.append(int(r.json()["id"]))
        for cid in ids:
            wait_until(
                lambda cid=cid: c.get(f"/campaigns/{cid}").json()["status"] == "ready",
                120,
                "ready",
            )
    return ids


def test_a_decided_stop_saves_test_time_and_gives_the_full_record_s_decisions(
    served: dict[str, Any],
) -> None:
    """At α = 0.05 the first period of the second experiment already certifies the tested
    controller and its neighbours, whatever a longer record would show: the coordinator
    says ``decided`` and the lab stops.  The decisions equal those of another campaign of
    the same spec given the whole planned record, with less test time.  (With
    rho=(0.125,0.5) in the set, at δν = 0.47 from the tested one, it would not stop: the
    bound's b⁺ = 0.93 could still certify it, and only a longer record can tell.)"""
    srv: Served = served["srv"]
    d = served["standard"]
    pair = spec(alpha=0.05)
    keep = {TESTED, "rho=(-0.125,0.25)"}  # δν = 0.08 apart
    pair["controllers"] = [c for c in pair["controllers"] if c["id"] in keep]
    live_cid, batch_cid = created(srv, pair, pair)
    p = lab_run(
        {**served, "cid": live_cid}, "--stream-id", "decided-1", design="standard.json", stops=True
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stop"]["rule"] == "decided", out
    planned = out["planned_samples"]
    assert out["stop"]["samples"] < planned
    assert out["stored_samples"] <= 0.7 * planned  # ≥ 30 % less test time
    k = out["test"]["samples"] // (2 * N)
    assert k == 1  # the first period of the second experiment settles both
    row, _ = stream_rows(served, "decided-1")
    assert row.stop_rule == "decided" and "cannot change" in (row.stop_reason or "")
    # the batch flow: the same spec, the whole planned record uploaded by hand
    rec, _ = expected_record(d, d.periods)
    from ccert.schemas.record_upload import make_upload

    with srv.client() as c:
        r = c.post(
            f"/campaigns/{batch_cid}/tests",
            json=make_upload(rec.meta, rec.injected, rec.y, rec.u, PRIORS),
        )
        assert r.status_code == 202, r.text
        live_dec = wait_until(lambda: settled(c, live_cid), 120, "the live campaign's decisions")
        batch_dec = wait_until(lambda: settled(c, batch_cid), 120, "the batch campaign's decisions")
    assert live_dec == batch_dec
    assert list(live_dec.values()) == ["certified", "certified"]  # sound: both b ≫ 0.05


def test_through_the_controller_a_standard_test_stops_in_its_first_experiment(
    served: dict[str, Any],
) -> None:
    """A campaign with estimate_through_controller: T = X·[C, I] needs m = 1 of the standard
    design's 2 experiments, so the decided stop comes within experiment 1.  The stored
    record is those periods of experiment 1 (the hand-made cut's sha256); uploaded by hand
    to a twin campaign it gives the same decisions, and a campaign without the option
    refuses it (one experiment cannot separate T there)."""
    srv: Served = served["srv"]
    d = served["standard"]
    pair = spec(alpha=0.05, estimate_through_controller=True)
    keep = {TESTED, "rho=(-0.125,0.25)"}
    pair["controllers"] = [c for c in pair["controllers"] if c["id"] in keep]
    live_cid, batch_cid, plain_cid = created(
        srv, pair, pair, {**pair, "estimate_through_controller": False}
    )
    p = lab_run(
        {**served, "cid": live_cid}, "--stream-id", "through-1", design="standard.json", stops=True
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stop"]["rule"] == "decided", out
    assert "of 1 experiments" in out["stop"]["reason"]
    planned = out["planned_samples"]
    assert out["stored_samples"] <= d.n_record < planned  # within the first experiment
    k = out["test"]["samples"] // N
    assert 1 <= k <= d.periods and out["test"]["samples"] == k * N
    rec, sha = expected_record(d, k, experiments=1)
    assert out["test"]["sha256"] == sha
    done = wait_test({**served, "cid": live_cid}, out["test"]["test_id"])
    assert done["status"] == "done" and done["b_lower"] > 0.05
    from ccert.schemas.record_upload import make_upload

    body = make_upload(rec.meta, rec.injected, rec.y, rec.u, PRIORS)
    with srv.client() as c:
        r = c.post(f"/campaigns/{plain_cid}/tests", json=body)
        assert r.status_code == 422 and "estimate_through_controller" in r.text, r.text
        assert c.get(f"/campaigns/{plain_cid}/tests").json()["tests"] == []
        r = c.post(f"/campaigns/{batch_cid}/tests", json=body)
        assert r.status_code == 202, r.text
        batch = wait_test({**served, "cid": batch_cid}, r.json()["test_id"])
        assert (batch["b_lower"], batch["b_upper"]) == (done["b_lower"], done["b_upper"])
        live_dec = wait_until(lambda: settled(c, live_cid), 120, "the live campaign's decisions")
        batch_dec = wait_until(lambda: settled(c, batch_cid), 120, "the batch campaign's decisions")
        cert = c.get(f"/campaigns/{live_cid}/certificate").json()
    assert live_dec == batch_dec == {TESTED: "certified", "rho=(-0.125,0.25)": "certified"}
    # the certificate says the record was estimated through C, and verify re-derives it so
    from ccert.service.certificate import verify_certificate

    src = cert["tests"][0]["derived_from"]
    assert src["through_controller"] is True and "ran exactly the tested" in src["assumes"]
    assert verify_certificate(cert).ok
    bad = json.loads(json.dumps(cert))
    del bad["tests"][0]["derived_from"]["through_controller"]
    bad["digest"] = digest(bad)
    assert not verify_certificate(bad).ok  # Park (4.18) cannot estimate one experiment


def test_a_margin_floor_above_the_loop_s_margin_stops_the_test_as_unsafe(
    served: dict[str, Any],
) -> None:
    """--margin-floor 0.95 (and --connect, --noise-kind gaussian): the first bound of the
    standard design has b⁺ ≈ 0.93 < 0.95, so the coordinator stops the test as unsafe."""
    srv: Served = served["srv"]
    p = lab_run(
        served,
        "--stream-id",
        "floor-1",
        "--margin-floor",
        "0.95",
        "--noise-kind",
        "gaussian",
        "--connect",
        f"tcp/127.0.0.1:{srv.zenoh_port}",
        design="standard.json",
        stops=True,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stop"]["rule"] == "unsafe" and "floor 0.95" in out["stop"]["reason"]
    assert out["stored_samples"] < out["planned_samples"]
    row, _ = stream_rows(served, "floor-1")
    assert row.stop_rule == "unsafe" and row.request["margin_floor"] == 0.95


def noisy_lab_run(
    ctx: dict[str, Any], stream_id: str, noise_prior: dict[str, float] | None = None
) -> Any:
    """``ccert lab run`` of the standard design with |v| ≤ 0.06 (and that prior, or
    ``noise_prior``), obeying the coordinator's stops; the finished process."""
    root: Path = ctx["root"]
    priors = {k: v for k, v in PRIORS.items() if k != "noise_amplitude"}
    priors.update(noise_prior or {"noise_amplitude": 0.06})
    (root / f"{stream_id}-priors.json").write_text(json.dumps(priors))
    return lab_run(
        ctx,
        *("--stream-id", stream_id, "--noise", "0.06"),
        *("--priors", str(root / f"{stream_id}-priors.json")),
        design="standard.json",
        stops=True,
    )


def noisy_run(
    ctx: dict[str, Any], stream_id: str, noise_prior: dict[str, float] | None = None
) -> dict[str, Any]:
    """:func:`noisy_lab_run`'s JSON output (it must succeed)."""
    p = noisy_lab_run(ctx, stream_id, noise_prior)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)  # type: ignore[no-any-return]


def test_a_test_too_noisy_to_settle_anything_is_stopped_as_useless(
    served: dict[str, Any],
) -> None:
    """|v| ≤ 0.06 on the standard design: after the first period of the second experiment
    the whole record is predicted to give b⁻ < a_c = 0.2 and b⁺ = 1, so the coordinator
    stops the test as useless and says what noise would certify; the stop is stored, and
    the record cut there is estimated like any other (its bound certifies nothing)."""
    out = noisy_run(served, "useless-1")
    assert out["stop"]["rule"] == "useless", out
    assert (
        "a noise amplitude under" in out["stop"]["reason"] and "(now 0.06)" in out["stop"]["reason"]
    )
    d = served["standard"]
    assert out["stop"]["samples"] == d.n_record + d.n_period  # experiment 1, then one period
    assert out["stored_samples"] < out["planned_samples"]
    row, _ = stream_rows(served, "useless-1")
    assert row.stop_rule == "useless" and row.stop_samples == out["stop"]["samples"]
    with served["srv"].sessions()() as s:
        audited = s.scalars(
            select(AuditLog).where(
                AuditLog.action == "lab_stream.stop", AuditLog.entity_id == row.id
            )
        ).one()
        assert audited.after["rule"] == "useless"
    t = wait_test(served, out["test"]["test_id"])
    assert t["status"] == "done" and t["b_lower"] < 0.2 and t["b_upper"] >= 0.2, t


def test_where_statistical_bounds_are_allowed_a_noisy_test_stops_decided_on_one(
    served: dict[str, Any],
) -> None:
    """The noisy test above (|v| ≤ 0.06, standard design) in a campaign of the tested
    controller alone with ``allow_statistical``: its deterministic bound never reaches
    α = 0.2 (b⁻ ≈ 0.14), but the statistical bound of a cut (V̄ from the data, at
    1 − 0.05/L for the test's L looks; b⁻ ≈ 0.22 at three periods) certifies it, so the
    coordinator stops ``decided`` at that look.  The record is uploaded with
    ``noise_from_data`` 0.95 over the L looks, so the stored test is estimated at the
    look's level and labelled 0.95 (what the Bonferroni argument proves for the look the
    stop chose, not the look's own level); it brackets the sampled loop's b, and its
    certificate says so and verifies (with the looks altered, it does not).

    A stream whose own priors estimate V̄ from the data (``noise_from_data`` 0.95 in
    ``ccert lab run --priors``) has that bound at every cut: it stops at the same look with
    the same confidence, and its record gives the same fact.  A campaign without
    ``allow_statistical`` refuses such a stream at open, storing nothing."""
    from ccert.service.certificate import verify_certificate
    from ccert.workers.hinf import hinf_norm
    from ccert.workers.rig import true_loop

    srv: Served = served["srv"]
    alone = spec(allow_statistical=True)
    alone["controllers"] = [x for x in alone["controllers"] if x["id"] == TESTED]
    (cid,) = created(srv, alone)
    out = noisy_run({**served, "cid": cid}, "statistical-1")
    d = served["standard"]
    looks = d.periods  # the bounds come at the periods of the last experiment
    conf = 1 - 0.05 / looks
    stop = out["stop"]
    assert stop["rule"] == "decided" and "statistical" in stop["reason"], out
    assert stop["confidence"] == pytest.approx(conf, rel=1e-12)
    assert out["stored_samples"] < out["planned_samples"]
    row, _ = stream_rows(served, "statistical-1")
    assert row.stop_rule == "decided" and row.stop_confidence == stop["confidence"]
    t = wait_test({**served, "cid": cid}, out["test"]["test_id"])
    assert t["status"] == "done" and t["kind"] == "statistical", t
    assert t["confidence"] == 0.95
    assert t["b_lower"] > 0.2  # certifies what the deterministic bound could not
    h = hinf_norm(true_loop(load_system(EX / "park_siso_plant_true.json"), controller(TESTED), 1.0))
    assert t["b_lower"] <= 1 / h.value and t["b_upper"] >= 1 / h.upper, (t, h)
    with srv.client() as c:
        cert = c.get(f"/campaigns/{cid}/certificate").json()
    one = next(x for x in cert["tests"] if x["test_id"] == t["test_id"])
    priors = one["derived_from"]["priors"]
    assert (priors["confidence"], priors["looks"]) == (0.95, looks)
    assert f"among {looks} looks" in one["derived_from"]["assumes"]
    assert verify_certificate(cert).ok
    bad = json.loads(json.dumps(cert))
    next(x for x in bad["tests"] if x["test_id"] == t["test_id"])["derived_from"]["priors"][
        "looks"
    ] = 1
    bad["digest"] = digest(bad)
    assert not verify_certificate(bad).ok  # re-derived at 0.95 itself: a narrower bound

    (cid2,) = created(srv, alone)  # a fresh campaign: the first test settled this one
    own = noisy_run({**served, "cid": cid2}, "statistical-own", {"noise_from_data": 0.95})
    assert own["stop"]["rule"] == "decided" and "statistical" in own["stop"]["reason"], own
    assert (own["stop"]["samples"], own["stop"]["confidence"]) == (
        stop["samples"],
        stop["confidence"],
    )
    t2 = wait_test({**served, "cid": cid2}, own["test"]["test_id"])
    assert (t2["kind"], t2["confidence"]) == ("statistical", 0.95), t2
    assert (t2["b_lower"], t2["b_upper"]) == pytest.approx((t["b_lower"], t["b_upper"]), rel=1e-9)

    default = served["cid"]  # the subset campaign, without allow_statistical
    before = stream_count(served)
    refused = noisy_lab_run(
        {**served, "cid": default}, "statistical-refused", {"noise_from_data": 0.95}
    )
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert "noise_from_data" in refused.stderr and "allow_statistical" in refused.stderr
    assert stream_count(served) == before


def test_a_campaign_s_margin_floor_stops_live_tests_as_unsafe(served: dict[str, Any]) -> None:
    """margin_floor in the campaign (no --margin-floor from the lab): the first bound of the
    standard design has b⁺ ≈ 0.93 < 0.95, so the test stops as unsafe.  A floor out of
    (0, 1) is refused at POST with the field named, and nothing is created."""
    srv: Served = served["srv"]
    with srv.client() as c:
        before = len(c.get("/campaigns").json())
        bad = c.post("/campaigns", json=spec(margin_floor=1.5))
        assert bad.status_code == 422 and "margin_floor" in bad.text, bad.text
        assert len(c.get("/campaigns").json()) == before
        r = c.post("/campaigns", json=spec(margin_floor=0.95))
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        wait_until(lambda: c.get(f"/campaigns/{cid}").json()["status"] == "ready", 120, "ready")
    p = lab_run(
        {**served, "cid": cid},
        "--stream-id",
        "campaign-floor-1",
        design="standard.json",
        stops=True,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["stop"]["rule"] == "unsafe" and "floor 0.95" in out["stop"]["reason"], out
    row, _ = stream_rows(served, "campaign-floor-1")
    assert row.stop_rule == "unsafe" and row.request["margin_floor"] is None


BAD_LAB_RUN = [
    (["--speed", "0"], "--speed: must be a positive number"),
    (["--noise", "-1"], "--noise: must be a non-negative number"),
    (["--batch", "0"], "--batch: at least 1 sample"),
    (["--timeout", "nan"], "--timeout: must be a positive number"),
    (["--retry-for", "-1"], "--retry-for: must be a positive number"),
    (["--leave-after", "-2"], "--leave-after: a number of batches"),
    (["--margin-floor", "1.5"], "margin_floor: Input should be less than 1"),
    (["--token-file", "/nonexistent/token"], "--token-file /nonexistent/token"),
    (["--design", "/nonexistent/d.json"], "/nonexistent/d.json"),
    (["--priors", "/nonexistent/p.json"], "--priors /nonexistent/p.json"),
    (["--simulate-plant", str(EX / "park_mimo_plant.json")], "channels"),
]


def test_bad_lab_run_arguments_are_one_line_errors(tmp_path: Path) -> None:
    """Each is refused before any connection (exit 2, one line, no traceback)."""
    from tests.helpers import ccert_here

    design = zippered_design(dt=1.0, n_inputs=2, n_period=N, periods=K, n_pre=N // 2)
    save_design(design_to_model(design, plant_outputs=1), tmp_path / "design.json")
    (tmp_path / "token").write_text("t0ken\n")
    base = [
        *("lab", "run", "1", "--controller", TESTED),
        *("--design", str(tmp_path / "design.json")),
        *("--simulate-plant", str(EX / "park_siso_plant_true.json")),
        *("--controller-system", str(EX / "park_siso_record_controller.json")),
        *("--connect", "tcp/127.0.0.1:1", "--token-file", str(tmp_path / "token")),
    ]
    for extra, message in BAD_LAB_RUN:
        p = ccert_here(*base, *extra)
        assert p.returncode == 2, (extra, p.stdout, p.stderr)
        assert message in p.stderr and "Traceback" not in p.stderr, (extra, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    p = ccert_here(*base[:-4], "--token-file", str(tmp_path / "token"))  # no router given
    assert p.returncode == 2 and "--config lab.json5" in p.stderr


def test_campaign_watch_once_prints_the_view_now(
    served: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests.helpers import ccert_here

    srv: Served = served["srv"]
    monkeypatch.setenv("CCERT_CONFIG", str(srv.data / "client.json"))
    cid = str(served["cid"])
    p = ccert_here("campaign", "watch", cid, "--once", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["once"] is True and out["view"]["campaign_id"] == served["cid"]
    human = ccert_here("campaign", "watch", cid, "--once", "--stream", "no-such-stream")
    assert human.returncode == 0 and "no live tests yet" in human.stdout
    bad = ccert_here("campaign", "watch", cid, "--timeout", "-1")
    assert bad.returncode == 2 and "--timeout" in bad.stderr
    missing = ccert_here("campaign", "watch", "999999", "--once")
    assert missing.returncode == 2 and "404" in missing.stderr


def test_an_abandoned_stream_s_estimator_is_dropped_from_memory() -> None:
    """A lab that leaves without finishing: its estimator (all its samples) is dropped after
    ``idle_seconds`` without a request, a stream in use is kept; the next batch of a dropped
    stream rebuilds it from the stored batches (the restart path,
    test_a_coordinator_restarted_mid_stream_loses_and_duplicates_nothing)."""
    from ccert.service.campaigns.live import IDLE_SECONDS, LiveStreams, _Running

    streams = LiveStreams(None, idle_seconds=60.0)  # type: ignore[arg-type]
    assert LiveStreams(None).idle_seconds == IDLE_SECONDS >= 60  # type: ignore[arg-type]
    left = _Running(None, 0, None, 0.2, 0.2, used=1000.0)  # type: ignore[arg-type]
    busy = _Running(None, 1, None, 0.2, 0.2, used=1050.0)  # type: ignore[arg-type]
    streams._running.update({1: left, 2: busy})
    assert streams.drop_idle(1059.0) == [] and set(streams._running) == {1, 2}
    assert streams.drop_idle(1061.0) == [1] and set(streams._running) == {2}
    assert streams.drop_idle(2000.0) == [2] and streams._running == {}
