"""Raw test records through the HTTP API: upload → ``campaign.estimate`` job → fact → plan.

The lab is the simulated rig (``service/rig_lab.py``): each proposed test is simulated with
``make_recipe`` / ``simulate_recipe`` exactly as ``RigLab.run_test`` would (same seeds), the
record is uploaded with its priors to a real uvicorn server, and the coordinator estimates it
(embedded, or on real Zenoh worker processes).  The stored facts must equal ``RigLab``'s
for the same records, and the decisions those of the offline ``run_campaign`` with
``RigLab``.  Campaign: a 13-controller subset of Park's discrete SISO example (§2.6.1) at
α = 0.2, priors from the model with safety 3 (as ``RigLab`` derives them), uniform noise
|v| ≤ 1e-4 (V̄ from the amplitude).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from ccert.client import Client
from ccert.schemas.documents import load_system, parse_campaign
from ccert.schemas.excitation_design import design_to_model
from ccert.schemas.messages import EstimateJob
from ccert.schemas.record_meta import RecordMeta
from ccert.schemas.record_upload import MAX_RECORD_VALUES, make_upload
from ccert.service.certificate import digest, verify_certificate
from ccert.service.db import AuditLog, Job, make_engine, make_session_factory
from ccert.service.offline import run_campaign
from ccert.service.queue import JobQueue
from ccert.service.rig_lab import (
    RigConfig,
    RigLab,
    execute_recipe,
    make_recipe,
    simulate_recipe,
)
from ccert.service.settings import Settings
from ccert.workers.excitation import standard_design
from ccert.workers.lti import StateSpace
from ccert.workers.margin import b_margin, scale_controller, scale_plant
from ccert.workers.runtime.estimate_job import run_estimate_job
from tests.conftest import EXAMPLES
from tests.helpers import (
    ADMIN,
    Live,
    edges_of,
    free_port,
    migrated_url,
    row_counts,
    start_server,
    wait_ready,
)

SUBSET = [
    "rho=(-0.125,0.5)",
    "rho=(0.125,0.5)",
    "rho=(0.125,0.25)",
    "rho=(0.375,0.5)",
    "rho=(0.625,0.5)",
    "rho=(0.875,0.5)",
    "rho=(1.125,0.5)",
    "rho=(1.375,0.5)",
    "rho=(0.875,-0.5)",
    "rho=(0.875,-0.25)",
    "rho=(0.625,-0.75)",
    "rho=(1.125,-0.25)",
    "rho=(1.125,-0.5)",
]
ALPHA = 0.2
CFG = RigConfig(n_period=2048, noise=1e-4, seed=7, safety=3.0, on_prior_violation="withdraw")
# what the rig's team states: the envelope from the model with safety 3, the amplitude of
# the design, at rest before the experiment, |v| ≤ 1e-4 on every measured channel
PRIORS = {"from_model_safety": 3.0, "u_max": 1.0, "u_bar": 0.0, "noise_amplitude": 1e-4}
LOCAL = {"local-1", "local-2"}


def _true_margins() -> dict[str, float]:
    P = load_system(EXAMPLES / "park_siso_plant_true.json")
    camp = parse_campaign(small_spec(), "campaign")
    return {
        e.id: b_margin(P, e.system.to_state_space()).b for e in camp.controller_set().controllers
    }


def small_spec() -> dict[str, Any]:
    spec = json.loads((EXAMPLES / "park_siso_campaign.json").read_text())
    spec["controllers"] = [c for c in spec["controllers"] if c["id"] in SUBSET]
    spec["alpha"] = ALPHA
    spec["name"] = "Park SISO subset (rig records)"
    return spec


TRUE_B = _true_margins()


@pytest.fixture(scope="module")
def offline() -> dict[str, Any]:
    """The reference: run_campaign with RigLab, the same configuration."""
    camp = parse_campaign(small_spec(), "campaign")
    labs: list[RigLab] = []

    def factory(truth: Any, edges: Any, points: Any, model: Any) -> RigLab:
        labs.append(RigLab(truth, edges, points, CFG, model=model))
        return labs[-1]

    run = run_campaign(
        camp, load_system(EXAMPLES / "park_siso_plant_true.json"), lab_factory=factory
    )
    assert labs[0].violations == []  # the records carry no prior the truth breaks
    dec = {
        run.ids[j]: (d.status, list(d.tests), d.inequality) for j, d in run.final.decisions.items()
    }
    return {
        "run": run,
        "summary": run.summary(),
        "facts": {t.test_id: t for t in run.facts.tests},
        "decisions": dec,
    }


class RigTeam:
    """The test team with the simulated rig: one record per proposed test, as RigLab."""

    def __init__(self, st: dict[str, Any], cfg: RigConfig = CFG) -> None:
        self.cfg = cfg
        camp = parse_campaign(small_spec(), "campaign")
        sc = st["scaling"]
        W_i = None if sc["W_i"] is None else np.diag(sc["W_i"])
        W_o = None if sc["W_o"] is None else np.diag(sc["W_o"])
        self.truth = scale_plant(load_system(EXAMPLES / "park_siso_plant_true.json"), W_i, W_o)
        self.model = scale_plant(camp.plant.to_state_space(), W_i, W_o)  # type: ignore[union-attr]
        self.ctrls = {
            e.id: scale_controller(e.system.to_state_space(), W_i, W_o)
            for e in camp.controller_set().controllers
        }
        self.points = np.array(st["points"], dtype=float)
        self.count = 0

    def record(self, name: str) -> dict[str, Any]:
        seed = int(np.random.SeedSequence([self.cfg.seed, self.count]).generate_state(1)[0])
        self.count += 1
        C = self.ctrls[name]
        recipe, why = make_recipe(self.cfg, self.truth, C, self.points, self.model, seed)
        assert recipe is not None, why
        design, out = simulate_recipe(recipe, self.truth, C)
        p = self.truth.n_outputs
        meta = RecordMeta(
            dt=design.dt,
            controller_id=name,
            output_names=["y1"],
            input_names=["u1"],
            injected_names=list(design.channel_names),
            design=design_to_model(design, plant_outputs=p),
            notes=f"simulated rig, seed {seed}",
        )
        return make_upload(
            meta, out.injected, out.measured[:, :, :p], out.measured[:, :, p:], PRIORS
        )


def wait_test(c: httpx.Client, cid: int, tid: str, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        r = c.get(f"/campaigns/{cid}/tests/{tid}")
        assert r.status_code == 200, r.text
        t = r.json()
        if t["status"] != "estimating" or time.monotonic() > deadline:
            return t  # type: ignore[no-any-return]
        time.sleep(0.05)


def play(live: Live, before_first_upload: Any = None) -> dict[str, Any]:
    """Create the campaign, then upload a rig record for each proposed test to the end."""
    uploads: list[dict[str, Any]] = []
    with live.client(ADMIN) as c:
        r = c.post("/campaigns", json=small_spec())
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        st = wait_ready(c, cid, timeout=90)
        assert st["status"] == "ready", st
        team = RigTeam(st)
        for k in range(1, 30):
            nxt = c.get(f"/campaigns/{cid}/next").json()
            if nxt["done"]:
                break
            body = team.record(nxt["controller"])
            if k == 1 and before_first_upload is not None:
                before_first_upload(live)
            r = c.post(
                f"/campaigns/{cid}/tests", json=body, headers={"Idempotency-Key": f"rig-{k}"}
            )
            assert r.status_code == 202, r.text
            got = r.json()
            assert (
                got["status"] == "estimating"
                and got["test_id"] == f"T{k}:{nxt['controller']}"
                and len(got["sha256"]) == 64
            ), got
            t = wait_test(c, cid, got["test_id"])
            assert t["status"] == "done", t
            uploads.append({"body": body, "reply": got, "test": t})
        else:
            raise AssertionError("campaign not done")
        tests = c.get(f"/campaigns/{cid}/tests").json()
        decisions = c.get(f"/campaigns/{cid}/decisions").json()
        status = c.get(f"/campaigns/{cid}").json()
    return {
        "cid": cid,
        "uploads": uploads,
        "tests": tests,
        "decisions": decisions,
        "status": status,
        "edges": edges_of(st),
        "points": st["points"],
    }


def check_against_offline(got: dict[str, Any], offline: dict[str, Any]) -> None:
    s = offline["summary"]
    assert [u["test"]["controller"] for u in got["uploads"]] == s["tested"]
    assert got["status"]["status"] == "done"
    for u in got["uploads"]:
        t = u["test"]
        ref = offline["facts"][t["test_id"]]
        assert t["kind"] == ref.kind == "deterministic" and t["source"] == "record"
        assert t["stable"] == ref.stable
        np.testing.assert_allclose(
            [t["b_lower"], t["b_upper"]], [ref.b_lower, ref.b_upper], rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(t["band_lower"], ref.band_lower, rtol=0, atol=1e-12)
        np.testing.assert_allclose(t["point_upper"], ref.point_upper, rtol=0, atol=1e-12)
        assert t["points"] == [float(x) for x in ref.points]
        ev = t["evidence"]
        assert ev["bound"] == "deterministic" and ev["sha256"] == t["sha256"]
        assert ev["priors"]["envelope"] == "model" and ev["priors"]["safety"] == 3.0
        assert ev["priors_used"]["source"] == "model"
        # and sound against the exact truth (the discrete loop the rig simulated)
        b_true = TRUE_B[t["controller"]]
        assert t["b_lower"] <= b_true + 1e-9 <= t["b_upper"] + 2e-9, (t["test_id"], b_true)
    dec = {
        d["controller"]: (d["outcome"], d["tests"], d["inequality"])
        for d in got["decisions"]["controllers"]
        if d["outcome"] is not None
    }
    assert dec == {k: tuple(v) for k, v in offline["decisions"].items()}
    assert sorted(c for c, v in dec.items() if v[0] == "certified") == sorted(s["certified"])
    assert sorted(c for c, v in dec.items() if v[0] == "rejected") == sorted(s["rejected"])
    assert s["certified"] and s["rejected"]  # the subset decides both ways
    listed = got["tests"]
    assert listed["counts"] == {"estimating": 0, "done": len(got["uploads"]), "failed": 0}
    assert [x["test_id"] for x in listed["tests"]] == [u["test"]["test_id"] for u in got["uploads"]]


def estimate_jobs(url: str, cid: int) -> list[Job]:
    engine = make_engine(url)
    try:
        with make_session_factory(engine)() as s:
            rows = list(
                s.scalars(
                    select(Job)
                    .where(Job.campaign_id == cid, Job.kind == "campaign.estimate")
                    .order_by(Job.id)
                )
            )
            for j in rows:
                s.expunge(j)
            return rows
    finally:
        engine.dispose()


# --------------------------------------------------------------------------- embedded


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Any:
    url = migrated_url("sqlite", tmp_path_factory.mktemp("records"), None)
    srv = start_server(
        Settings(database_url=url, admin_token=ADMIN, max_body_bytes=4 * 1024 * 1024)
    )
    assert srv.server.started, "server did not start"
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def embedded(live: Live) -> dict[str, Any]:
    return play(live)


def test_uploaded_records_give_riglab_facts_and_offline_decisions(
    embedded: dict[str, Any], offline: dict[str, Any], live: Live
) -> None:
    check_against_offline(embedded, offline)
    jobs = estimate_jobs(live.db_url, embedded["cid"])
    assert len(jobs) == len(embedded["uploads"])
    assert all(
        j.status == "done" and j.priority == 30 and j.lease_owner == "embedded" for j in jobs
    )


def test_a_diverging_record_is_not_stable_and_matches_the_rig(live: Live) -> None:
    """A record of a loop that diverged (the rig's plant gain far off, or its sign wrong):
    growth ⇒ stable False, b_lower 0, the same numbers as RigLab's offline fact for it."""
    with live.client(ADMIN) as c:
        r = c.post("/campaigns", json=small_spec())
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        st = wait_ready(c, cid, timeout=90)
        team = RigTeam(st)
        T = team.truth
        name, team.truth = next(
            (n, G)
            for g in (-1.0, 2.0, -2.0, 4.0, -4.0, 8.0)
            for n in SUBSET
            if b_margin(G := StateSpace(T.A, T.B, g * T.C, g * T.D, T.dt), team.ctrls[n]).b == 0.0
        )
        team.count = 100  # a seed no campaign test used
        body = team.record(name)
        r = c.post(f"/campaigns/{cid}/tests", json=body)
        assert r.status_code == 202, r.text
        t = wait_test(c, cid, r.json()["test_id"])
    assert t["status"] == "done", t
    assert t["stable"] is False and t["b_lower"] == 0.0
    assert any("output growth" in w for w in t["warnings"]), t["warnings"]
    seed = int(np.random.SeedSequence([CFG.seed, 100]).generate_state(1)[0])
    recipe, _ = make_recipe(CFG, team.truth, team.ctrls[name], team.points, team.model, seed)
    assert recipe is not None
    edges = edges_of(st)
    ref, _ = execute_recipe(recipe, team.truth, team.ctrls[name], edges, team.points)
    assert ref.stable is False
    np.testing.assert_allclose(
        [t["b_lower"], t["b_upper"]], [ref.b_lower, ref.b_upper], rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(t["point_upper"], ref.point_upper, rtol=0, atol=1e-12)


def test_estimate_job_is_a_pure_function_of_its_payload(
    embedded: dict[str, Any], live: Live
) -> None:
    """The stored job payload alone reproduces the stored fact (no coordinator needed)."""
    job = estimate_jobs(live.db_url, embedded["cid"])[0]
    out = run_estimate_job(EstimateJob.model_validate({**job.payload, "kind": job.kind}))
    t = embedded["uploads"][0]["test"]
    assert (out.b_lower, out.b_upper, out.stable) == (t["b_lower"], t["b_upper"], t["stable"])
    assert out.band_lower == t["band_lower"] and out.point_upper == t["point_upper"]


def test_reupload_returns_the_original(live: Live, embedded: dict[str, Any]) -> None:
    cid, first = embedded["cid"], embedded["uploads"][0]
    before = row_counts(live.db_url)
    with live.client(ADMIN) as c:
        r = c.post(f"/campaigns/{cid}/tests", json=first["body"])
        assert r.status_code == 200, r.text
        got = r.json()
        for k in ("test_id", "job_id", "sha256", "test_record_id"):
            assert got[k] == first["reply"][k], k
        assert got["duplicate"] is True and got["status"] == "done"
        # the same record spelled as nested lists is the same content
        rec = first["body"]["record"]
        import base64

        def lists(a: dict[str, Any]) -> list[Any]:
            x = np.frombuffer(base64.b64decode(a["data"]), dtype="<f8").reshape(a["shape"])
            return x.tolist()  # type: ignore[no-any-return]

        body = {
            **first["body"],
            "record": {**rec, **{k: lists(rec[k]) for k in ("injected", "y", "u")}},
        }
        r = c.post(f"/campaigns/{cid}/tests", json=body)
        assert r.status_code == 200 and r.json()["test_id"] == first["reply"]["test_id"]
        # same Idempotency-Key, same record: the original again
        r = c.post(
            f"/campaigns/{cid}/tests", json=first["body"], headers={"Idempotency-Key": "rig-1"}
        )
        assert r.status_code == 200 and r.json()["job_id"] == first["reply"]["job_id"]
    assert row_counts(live.db_url) == before


def test_bad_records_are_refused_and_store_nothing(live: Live, embedded: dict[str, Any]) -> None:
    cid = embedded["cid"]
    good = embedded["uploads"][0]["body"]
    rec = good["record"]
    meta = rec["meta"]
    q, L, _ = rec["injected"]["shape"]

    def with_record(**kw: Any) -> dict[str, Any]:
        return {**good, "record": {**rec, **kw}}

    def with_priors(**kw: Any) -> dict[str, Any]:
        pr = {k: v for k, v in {**good["priors"], **kw}.items() if v is not None}
        return {**good, "priors": pr}

    y_lists = np.zeros((q, L, 1)).tolist()
    y_lists[0][5][0] = float("nan")
    design_dt = {**meta, "dt": 0.5, "design": {**meta["design"], "dt": 0.5}}
    huge = {"encoding": "f8le-base64", "shape": [4, 1_000_000, 1], "data": ""}
    cases = [
        (with_record(y={**rec["y"], "shape": [q, L, 2]}), 422, "record.y"),
        (with_record(y=np.zeros((q, L - 1, 1)).tolist()), 422, "record.y"),
        (with_record(y=y_lists), 422, "record.y: contains non-finite values"),
        (with_record(u={**rec["u"], "data": "not base64!"}), 422, "record.u"),
        (with_record(meta=design_dt), 422, "record.meta.dt"),
        (with_record(meta={**meta, "dt": 2.0}), 422, "dt"),
        (with_record(meta={**meta, "controller_id": "nope"}), 422, "controller_id"),
        ({**good, "controller_id": "rho=(0.125,0.5)"}, 422, "controller_id"),
        (with_record(meta={**meta, "output_names": ["y1", "y2"]}), 422, "injected_names"),
        (with_record(y=huge), 422, f"at most {MAX_RECORD_VALUES}"),
        (
            with_record(meta={**meta, "design": {**meta["design"], "n_period": 10**9}}),
            422,
            "meta.design",
        ),
        (with_priors(noise_amplitude=None), 422, "priors.noise_bound"),
        (with_priors(u_bar=None), 422, "priors.u_bar"),
        (with_priors(from_model_safety=None), 422, "priors.M"),
        (with_priors(M=2.0), 422, "priors"),
        (with_priors(u_max=0.5), 422, "priors.u_max"),
        (with_priors(noise_amplitude=float("nan")), 422, "non-finite"),
        (with_priors(rho=1.5, from_model_safety=None, M=1.0), 422, "priors.rho"),
        ({**good, "priors": {**good["priors"], "u_bar": 0.5}}, 409, "uploaded before"),
    ]
    before = row_counts(live.db_url)
    with live.client(ADMIN) as c:
        for body, code, word in cases:
            r = c.post(
                f"/campaigns/{cid}/tests",
                content=json.dumps(body),
                headers={"Content-Type": "application/json"},
            )
            assert r.status_code == code, (word, r.text[:300])
            msg = r.json()["error"]
            assert word in msg and "\n" not in msg, (word, msg)
        # an Idempotency-Key used for another record
        other = with_record(y={**rec["y"], "data": rec["u"]["data"]})
        r = c.post(f"/campaigns/{cid}/tests", json=other, headers={"Idempotency-Key": "rig-1"})
        assert r.status_code == 409 and "Idempotency-Key" in r.json()["error"], r.text
        # a body over the server's limit
        big = with_record(y=np.zeros((q, 4 * L, 100)).tolist())
        r = c.post(f"/campaigns/{cid}/tests", json=big)
        assert r.status_code == 413, r.text[:200]
        assert c.post("/campaigns/999999/tests", json=good).status_code == 404
        assert c.get(f"/campaigns/{cid}/tests/T999:none").status_code == 404
        assert c.get("/campaigns/999999/tests").status_code == 404
    assert row_counts(live.db_url) == before


def test_continuous_time_campaign_refuses_raw_records(live: Live) -> None:
    spec = {
        "name": "Park MIMO (continuous)",
        "plant": json.loads((EXAMPLES / "park_mimo_plant.json").read_text()),
        "controllers": [
            {"id": n, "system": json.loads((EXAMPLES / f"park_mimo_{n}.json").read_text())}
            for n in ("C0", "C1")
        ],
        "alpha": 0.1,
    }
    d = standard_design(dt=0.1, n_inputs=4, n_period=64, n_pre=64)
    meta = RecordMeta(
        dt=0.1,
        controller_id="C0",
        output_names=["y1", "y2"],
        input_names=["u1", "u2"],
        injected_names=list(d.channel_names),
        design=design_to_model(d),
    )
    z = np.zeros((d.n_experiments, 64, 2))
    body = make_upload(meta, np.ones((d.n_experiments, 64, 4)), z, z, PRIORS)
    with live.client(ADMIN) as c:
        r = c.post("/campaigns", json=spec)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        assert wait_ready(c, cid, timeout=90)["status"] == "ready"
        before = row_counts(live.db_url)
        r = c.post(f"/campaigns/{cid}/tests", json=body)
        assert r.status_code == 422 and "continuous-time" in r.json()["error"], r.text
    assert row_counts(live.db_url) == before


def test_client_methods_and_certificate(live: Live, embedded: dict[str, Any]) -> None:
    cid = embedded["cid"]
    first = embedded["uploads"][0]
    with Client(live.base, ADMIN) as cl:
        listed = cl.tests(cid)
        assert [t["test_id"] for t in listed["tests"]] == [
            u["test"]["test_id"] for u in embedded["uploads"]
        ]
        t = cl.test(cid, first["test"]["test_id"])
        assert t["b_lower"] == first["test"]["b_lower"] and t["job"]["status"] == "done"
        again = cl.upload_record(cid, first["body"])
        assert again["duplicate"] is True and again["test_id"] == first["reply"]["test_id"]
        cert = cl.certificate(cid)
    # the certificate carries each record and its priors; verify re-runs the estimates
    assert {t["derived_from"]["type"] for t in cert["tests"]} == {"test_record"}
    rep = verify_certificate(cert)
    assert rep.ok, rep.failures[:3]
    bad = json.loads(json.dumps(cert))
    bad["tests"][0]["band_lower"][3] += 1e-3
    bad["digest"] = digest(bad)
    assert any("band_lower" in f for f in verify_certificate(bad).failures)
    bad = json.loads(json.dumps(cert))
    bad["tests"][0]["derived_from"]["priors"]["safety"] = 1.0
    bad["digest"] = digest(bad)
    assert any("prior" in f for f in verify_certificate(bad).failures)
    # which between-bin bound each band used is part of the evidence, and re-derived
    src = cert["tests"][0]["derived_from"]
    assert src["interpolation"] in ("periodic", "lipschitz", "cap")
    assert len(src["band_interpolation"]) == len(cert["band_edges"]) - 1
    assert "periodic" in src["band_interpolation"]
    bad = json.loads(json.dumps(cert))
    flip = {"periodic": "lipschitz", "lipschitz": "periodic", "cap": "periodic"}
    bad["tests"][0]["derived_from"]["band_interpolation"] = [
        flip[x] for x in src["band_interpolation"]
    ]
    bad["digest"] = digest(bad)
    assert any("band_interpolation" in f for f in verify_certificate(bad).failures)


def test_cli_upload_record_and_tests(live: Live, embedded: dict[str, Any], tmp_path: Path) -> None:
    """``ccert campaign upload-record`` (an NPZ record, or arrays with --meta) and ``tests``."""
    import subprocess
    import sys

    from ccert.schemas.record_io import save_record
    from ccert.schemas.record_upload import RecordDoc, decode_record

    cid, first = embedded["cid"], embedded["uploads"][0]
    rec = decode_record(RecordDoc.model_validate(first["body"]["record"]))
    save_record(rec, tmp_path / "rec.npz")
    np.savez(tmp_path / "arrays.npz", injected=rec.injected, y=rec.y, u=rec.u)
    (tmp_path / "meta.json").write_text(rec.meta.model_dump_json())
    (tmp_path / "priors.json").write_text(json.dumps(PRIORS))
    conn = ["--url", live.base, "--token", ADMIN, "--json"]

    def ccert(*args: str) -> dict[str, Any]:
        p = subprocess.run(
            [sys.executable, "-m", "ccert", "campaign", *args, *conn],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout)  # type: ignore[no-any-return]

    out = ccert(
        "upload-record",
        str(cid),
        str(tmp_path / "rec.npz"),
        "--priors",
        str(tmp_path / "priors.json"),
        "--wait",
    )
    assert out["duplicate"] is True and out["test_id"] == first["reply"]["test_id"]
    assert out["test"]["status"] == "done"
    out = ccert(
        "upload-record",
        str(cid),
        str(tmp_path / "arrays.npz"),
        "--meta",
        str(tmp_path / "meta.json"),
        "--priors",
        str(tmp_path / "priors.json"),
    )
    assert out["job_id"] == first["reply"]["job_id"]
    one = ccert("tests", str(cid), first["reply"]["test_id"])
    assert one["b_lower"] == first["test"]["b_lower"]
    (tmp_path / "bad.json").write_text(
        json.dumps({**PRIORS, "rho": 2.0, "M": 1.0, "from_model_safety": None})
    )
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ccert",
            "campaign",
            "upload-record",
            str(cid),
            str(tmp_path / "rec.npz"),
            "--priors",
            str(tmp_path / "bad.json"),
            *conn,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "rho" in p.stderr and "Traceback" not in p.stderr
    # a V̄ from the data (noise_from_data) where the campaign does not allow statistical
    # bounds: refused, one line, nothing stored
    stat = {k: v for k, v in PRIORS.items() if k != "noise_amplitude"}
    (tmp_path / "stat.json").write_text(json.dumps({**stat, "noise_from_data": 0.95}))
    before = row_counts(live.db_url)
    p = subprocess.run(
        [
            *(sys.executable, "-m", "ccert", "campaign", "upload-record", str(cid)),
            *(str(tmp_path / "rec.npz"), "--priors", str(tmp_path / "stat.json")),
            *conn,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode != 0 and "Traceback" not in p.stderr, p.stderr
    assert "noise_from_data" in p.stderr and "allow_statistical" in p.stderr, p.stderr
    assert row_counts(live.db_url) == before


def test_failed_estimate_is_shown_and_requeued_by_a_repeat(
    live: Live, embedded: dict[str, Any]
) -> None:
    """A record whose estimate job fails for good (its worker died three times) shows the
    job's error; uploading the same record again queues the job again."""
    cid = embedded["cid"]
    service = live.app.state.service
    service.executor.stop()  # nobody computes while the "worker" below fails the job
    try:
        with live.client(ADMIN) as c:
            team = RigTeam(c.get(f"/campaigns/{cid}").json())
            team.count = 100  # a new record (another seed) of a tested controller
            body = team.record(embedded["uploads"][0]["test"]["controller"])
            r = c.post(f"/campaigns/{cid}/tests", json=body)
            assert r.status_code == 202, r.text
            tid, job_id = r.json()["test_id"], r.json()["job_id"]
            q = JobQueue(service.session_factory, backoff_base=0.0)
            for _ in range(3):
                job = q.claim("rig-pc-7", ["campaign.estimate"])
                assert job is not None and job.id == job_id
                q.fail(job.id, job.fencing_token, "rig-pc-7: worker process killed")
            t = c.get(f"/campaigns/{cid}/tests/{tid}").json()
            assert t["status"] == "failed" and t["b_lower"] is None
            assert t["job"]["status"] == "failed" and t["job"]["attempts"] == 3
            assert "worker process killed" in t["error"]
            assert c.get(f"/campaigns/{cid}/tests").json()["counts"]["failed"] == 1
    finally:
        service.executor.start()
    with live.client(ADMIN) as c:
        r = c.post(f"/campaigns/{cid}/tests", json=body)
        assert r.status_code == 200 and r.json()["requeued"] is True, r.text
        assert r.json()["status"] == "estimating" and r.json()["job_id"] == job_id
        t = wait_test(c, cid, tid)
        assert t["status"] == "done" and t["job"]["attempts"] == 1 and t["error"] is None
        assert 0 <= t["b_lower"] <= TRUE_B[t["controller"]] <= t["b_upper"]


# --------------------------------------------------------------------------- Zenoh workers


def test_records_estimated_by_zenoh_workers(tmp_path: Path, offline: dict[str, Any]) -> None:
    """The same campaign with 2 real worker processes doing every estimate; the estimate
    job is claimed ahead of bulk jobs queued before it."""
    url = migrated_url("sqlite", tmp_path, None)
    settings = Settings(
        database_url=url,
        admin_token=ADMIN,
        zenoh_listen=(f"tcp/127.0.0.1:{free_port()}",),
        workers=2,
        deployment="records",
        worker_log_dir=tmp_path,
    )
    srv = start_server(settings)
    assert srv.server.started, "server did not start"
    bulk: list[int] = []

    def occupy_workers(live: Live) -> None:
        # both workers busy with a bulk job, two more bulk jobs queued (priorities 0, 20)
        q = JobQueue(live.app.state.service.session_factory)
        bulk.extend(q.enqueue("sleep", {"seconds": 2.0}) for _ in range(2))
        deadline = time.monotonic() + 30
        while sum(q.get(j).status == "running" for j in bulk) < 2:
            assert time.monotonic() < deadline, "the workers did not take the bulk jobs"
            time.sleep(0.02)
        bulk.extend(q.enqueue("sleep", {"seconds": 0.1}, priority=p) for p in (0, 20))

    try:
        workers = srv.app.state.workers
        assert workers is not None and workers.wait_alive(30), "workers did not connect"
        got = play(srv, before_first_upload=occupy_workers)
        procs = list(workers.procs)
    finally:
        srv.stop()
    assert all(p.poll() is not None for p in procs), "worker processes left running"
    check_against_offline(got, offline)
    jobs = estimate_jobs(url, got["cid"])
    assert jobs and all(j.lease_owner in LOCAL and j.status == "done" for j in jobs)
    engine = make_engine(url)
    with make_session_factory(engine)() as s:
        claims = [
            int(a.entity_id)
            for a in s.scalars(
                select(AuditLog).where(AuditLog.action == "job.claim").order_by(AuditLog.id)
            )
        ]
    engine.dispose()
    first_estimate = claims.index(jobs[0].id)
    # queued after them, claimed before the two bulk jobs still waiting (priority 30 > 20 > 0)
    assert first_estimate < claims.index(bulk[2]) and first_estimate < claims.index(bulk[3])
    assert claims.index(bulk[3]) < claims.index(bulk[2])


def test_next_recommends_a_test_length_from_the_campaign_priors(live: Live) -> None:
    """``GET /next`` says how long the proposed test should be (the planner's prediction
    from the campaign's priors), or what the priors lack for that."""
    spec = small_spec()
    with live.client(ADMIN) as c:
        bare = c.post("/campaigns", json=spec).json()["id"]
        spec["priors"] = {"from_model_safety": 3.0, "u_bar": 0.0, "noise_amplitude": 1e-4}
        cid = c.post("/campaigns", json=spec).json()["id"]
        for k in (bare, cid):
            assert wait_ready(c, k, timeout=90)["status"] == "ready"
        missing = c.get(f"/campaigns/{bare}/next").json()["test_design"]
        assert missing["available"] is False and "noise_amplitude" in missing["reason"]
        nxt = c.get(f"/campaigns/{cid}/next").json()
    td = nxt["test_design"]
    assert td["available"] is True and td["kind"] == "prediction" and td["reached"] is True
    assert td["n_period"] >= 64 and td["samples"] == 2 * (
        td["n_pre"] + td["periods"] * td["n_period"]
    )
    b_model = TRUE_B  # the proposal's b(P̂, C) is what the prediction is relative to
    assert 0 < td["predicted_b_lower"] <= 1 and nxt["controller"] in b_model
    assert "ccert excite --plan" in td["command"]


def test_uploads_that_cannot_do_their_job_say_so(live: Live) -> None:
    """Precomputed bounds without band facts under the ccert strategy (asserted, on a campaign
    that accepts them), and a record too short (or too noisy) to certify its own controller
    at the campaign's level, are stored with a warning that says why and what to do."""
    import dataclasses

    with live.client(ADMIN) as c:
        spec = {**small_spec(), "accept_asserted_bounds": True}
        cid = c.post("/campaigns", json=spec).json()["id"]
        st = wait_ready(c, cid, timeout=90)
        name = SUBSET[0]
        r = c.post(
            f"/campaigns/{cid}/tests",
            json={
                "controller_id": name,
                "b_lower": 0.5,
                "b_upper": 0.9,
                "kind": "exact",
                "stable": True,
            },
        )
        assert r.status_code == 201, r.text
        assert any("no band facts" in w for w in r.json()["warnings"])
        team = RigTeam(st)
        short = dataclasses.replace(CFG, n_period=64, n_pre=0, noise=0.02)
        recipe, _ = make_recipe(
            short, team.truth, team.ctrls[SUBSET[1]], team.points, team.model, 5
        )
        assert recipe is not None
        design, out = simulate_recipe(recipe, team.truth, team.ctrls[SUBSET[1]])
        meta = RecordMeta(
            dt=design.dt,
            controller_id=SUBSET[1],
            output_names=["y1"],
            input_names=["u1"],
            injected_names=list(design.channel_names),
            design=design_to_model(design, plant_outputs=1),
        )
        body = make_upload(
            meta,
            out.injected,
            out.measured[:, :, :1],
            out.measured[:, :, 1:],
            {**PRIORS, "noise_amplitude": 0.02},
        )
        r = c.post(f"/campaigns/{cid}/tests", json=body)
        assert r.status_code == 202, r.text
        t = wait_test(c, cid, r.json()["test_id"])
    assert t["status"] == "done" and t["b_lower"] < ALPHA < TRUE_B[SUBSET[1]]
    assert any(
        "record too short to certify" in w and "ccert excite --plan" in w for w in t["warnings"]
    ), t["warnings"]


def test_a_noise_bound_from_the_data_gives_a_statistical_fact_where_the_campaign_allows_it(
    live: Live,
) -> None:
    """``priors.noise_from_data`` (V̄ estimated from the record's noise-only bins): refused,
    storing nothing, by a campaign without ``allow_statistical``; where it is allowed the
    fact is statistical at that confidence and brackets the true margin, the certificate
    says so and ``verify`` re-derives it (an altered confidence fails).  With
    ``noise_from_data_looks`` 4 (a record a sequential stop chose) the fact is the record
    estimated at 1 − 0.05/4, labelled 0.95, and the certificate names the looks."""
    spec = small_spec()
    with live.client(ADMIN) as c:
        cids = []
        for allow in (False, True):
            r = c.post("/campaigns", json={**spec, "allow_statistical": allow})
            assert r.status_code == 201, r.text
            cids.append(r.json()["id"])
        default_cid, stat_cid = cids
        st = wait_ready(c, stat_cid, timeout=90)
        assert st["status"] == "ready" and wait_ready(c, default_cid)["status"] == "ready"
        name = c.get(f"/campaigns/{stat_cid}/next").json()["controller"]
        team = RigTeam(st, dataclasses.replace(CFG, periods=2))
        body = team.record(name)
        assert body["record"]["meta"]["design"]["periods"] == 2  # noise-only bins exist
        priors = {k: v for k, v in PRIORS.items() if k != "noise_amplitude"}
        body = {**body, "priors": {**priors, "noise_from_data": 0.95}}
        before = row_counts(live.db_url)
        r = c.post(f"/campaigns/{default_cid}/tests", json=body)
        assert r.status_code == 422, r.text
        assert "noise_from_data" in r.text and "allow_statistical" in r.text
        assert row_counts(live.db_url) == before
        r = c.post(f"/campaigns/{stat_cid}/tests", json=body)
        assert r.status_code == 202, r.text
        t = wait_test(c, stat_cid, r.json()["test_id"])
        assert t["status"] == "done", t
        assert t["kind"] == "statistical" and t["confidence"] == 0.95, t
        assert 0 < t["b_lower"] <= TRUE_B[name] <= t["b_upper"], (t, TRUE_B[name])
        chosen = {
            **team.record(name),  # another record (seed) of the same controller
            "priors": {**priors, "noise_from_data": 0.95, "noise_from_data_looks": 4},
        }
        r = c.post(f"/campaigns/{stat_cid}/tests", json=chosen)
        assert r.status_code == 202, r.text
        t4 = wait_test(c, stat_cid, r.json()["test_id"])
        assert (t4["status"], t4["kind"], t4["confidence"]) == ("done", "statistical", 0.95), t4
        assert 0 < t4["b_lower"] <= TRUE_B[name] <= t4["b_upper"], (t4, TRUE_B[name])
        cert = c.get(f"/campaigns/{stat_cid}/certificate").json()
    job = next(j for j in estimate_jobs(live.db_url, stat_cid) if j.id == r.json()["job_id"])
    assert (job.payload["priors"]["confidence"], job.payload["priors"]["looks"]) == (0.95, 4)
    at_level = {**job.payload["priors"], "confidence": 1 - 0.05 / 4, "looks": 1}
    direct = run_estimate_job(
        EstimateJob.model_validate({**job.payload, "priors": at_level, "kind": job.kind})
    )
    assert (direct.b_lower, direct.b_upper) == (t4["b_lower"], t4["b_upper"])
    assert direct.confidence == 1 - 0.05 / 4
    four = next(x for x in cert["tests"] if x["test_id"] == t4["test_id"])
    assert "among 4 looks" in four["derived_from"]["assumes"]
    one = next(x for x in cert["tests"] if x["test_id"] == t["test_id"])
    src = one["derived_from"]
    assert src["priors"]["confidence"] == 0.95 and src["priors"]["noise_bound"] is None
    assert "statistical" in src["assumes"] and one["kind"] == "statistical"
    rep = verify_certificate(cert)
    assert rep.ok, rep.failures[:3]
    bad = json.loads(json.dumps(cert))
    next(x for x in bad["tests"] if x["test_id"] == t["test_id"])["derived_from"]["priors"][
        "confidence"
    ] = 0.5
    bad["digest"] = digest(bad)
    assert not verify_certificate(bad).ok
