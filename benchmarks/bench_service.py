"""Speed of the coordinator service: job transport, HTTP API, distributed precompute.

(docs/design.md §4.)

Run:  python benchmarks/bench_service.py [--quick] [--jobs N] [--api-seconds S]
                                         [--api-clients C] [--controllers N]

Everything is measured in this one run, on this machine, against baselines measured in the
same run:

1. **Job round trip over Zenoh**: small jobs (the ``sleep`` kind with 0 s) served by the real
   Dispatcher (in-process router, SQLite queue) to 1 and 2 real worker processes
   (``python -m ccert.workers.runtime.worker``).  Round trip = from the coordinator's claim of the
   row to the acceptance of its result (claim reply → worker → result query → fenced
   completion), p50 / p99 over all jobs.  Baselines: the same claim + complete on the same
   database without Zenoh (the queue's own cost), and a bare Zenoh get → reply on the same
   router (the transport's floor).
2. **Jobs per second** for the same small jobs, 1 and 2 workers, against the in-process
   claim → run → complete loop.
3. **API latency** of ``GET /api/v1/campaigns/{id}`` (a ready Park campaign; about ten SQL
   queries per request) under a bounded loopback load: C concurrent clients (asyncio +
   httpx, keep-alive) for S seconds against a uvicorn server in its own process; p50 / p99,
   requests/s and the error rate, against ``GET /healthz`` under the same load.
4. **Precompute wall time** of an N-controller SISO campaign (Park's family
   C(z) = ρ1 z/(z + ρ2), dt = 1, on a ρ1 × ρ2 grid, with Park's model P̂): from
   ``create_campaign`` to ``ready`` with 1 and 2 Zenoh workers (margins and gap-table chunks
   spread over them), against the one-shot ``gap_table`` precompute in this process and the
   same chunked precompute run by the embedded executor.  The CPU seconds each worker
   process and the coordinator used are printed next to the wall times (on a shared machine
   a worker that waited for a core shows wall ≫ CPU).  The workers' tables are checked
   equal to the one-shot table.

No timing is asserted anywhere; ``--quick`` (about a second of each, a 150-controller
campaign) is the smoke test's version (tests/benchmarks/test_bench_smoke.py).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
ADMIN = "bench-admin-token"
DEPLOYMENT = "bench"


# --------------------------------------------------------------------------- helpers


def pct(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    print(f"\n## {title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for r in rows:
        print("| " + " | ".join(str(x) for x in r) + " |")
    sys.stdout.flush()


def ms(x: float) -> str:
    return f"{1e3 * x:.2f}"


def ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}×" if b > 0 and np.isfinite(a) and np.isfinite(b) else "n/a"


def migrated_sqlite(path: Path) -> str:
    from ccert.service.db import make_engine
    from ccert.service.db.session import upgrade

    url = f"sqlite:///{path}"
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    return url


def park_grid_spec(n: int) -> dict[str, Any]:
    """A Park-SISO-like grid of about n controllers ρ1 z/(z + ρ2) (ρ1 ≠ 0)."""
    n1 = max(2, round(float(np.sqrt(1.25 * n))))
    r1s = np.linspace(-0.6, 2.1, n1)
    r1s = r1s[np.abs(r1s) > 0.05]  # ρ1 ≈ 0 is C ≈ 0 for every ρ2
    n2 = max(2, -(-n // r1s.size))
    r2s = np.linspace(-0.7, 0.7, n2)
    ctrls = []
    for a in r1s:
        for b in r2s:
            if len(ctrls) < n:
                ctrls.append(
                    {
                        "id": f"rho=({a:.4f},{b:.4f})",
                        "system": {
                            "type": "tf",
                            "num": [float(a), 0.0],
                            "den": [1.0, float(b)],
                            "dt": 1.0,
                        },
                    }
                )
    plant = json.loads((EXAMPLES / "park_siso_plant_model.json").read_text())
    return {
        "name": f"bench: {len(ctrls)} SISO controllers",
        "plant": plant,
        "controllers": ctrls,
        "alpha": 0.3,
        "strategy": "ccert",
    }


def f100_grid_spec(n: int) -> dict[str, Any]:
    """n F100-style 5×5 PI controllers (Park §2.6.2's family on an s×s grid, the first n)."""
    sys.path.insert(0, str(EXAMPLES))
    from generate import f100_family  # type: ignore[import-not-found]

    side = int(np.ceil(np.sqrt(n)))
    plant = json.loads((EXAMPLES / "f100_plant.json").read_text())
    return {
        "name": f"bench: {n} F100-style 5x5 controllers",
        "plant": plant,
        "controllers": f100_family(points=side)[:n],
        "alpha": 0.001,  # the unscaled F100 margins are about 0.0014
        "strategy": "ccert",
    }


# --------------------------------------------------------------------------- coordinator


def timed_queue_class() -> type:
    from ccert.service.executor import CampaignJobQueue

    class TimedQueue(CampaignJobQueue):
        """The Dispatcher's queue, recording when each job was claimed and completed."""

        def __init__(self, service: Any) -> None:
            super().__init__(service)
            self.claimed: dict[int, float] = {}
            self.completed: dict[int, float] = {}

        def claim(
            self, worker_id: str, kinds: Sequence[str] | None = None, lease_seconds: float = 30.0
        ) -> Any:
            c = super().claim(worker_id, kinds, lease_seconds)
            if c is not None:
                self.claimed[c.id] = time.perf_counter()
            return c

        def complete(
            self, job_id: int, fencing_token: int, result_writer: Any = None, **proof: Any
        ) -> None:
            super().complete(job_id, fencing_token, result_writer, **proof)
            self.completed[job_id] = time.perf_counter()

    return TimedQueue


@dataclass
class Coordinator:
    url: str
    service: Any
    queue: Any
    workers: Any
    endpoint: str


@contextmanager
def coordinator(tmp: Path, n_workers: int, **service_kw: Any) -> Iterator[Coordinator]:
    """A fresh SQLite database, a CampaignService (no embedded thread), the Dispatcher on a
    free loopback port and ``n_workers`` local worker processes (cold caches)."""
    from ccert.schemas.messages import Keys
    from ccert.service.campaigns import CampaignService
    from ccert.service.db import make_engine, make_session_factory
    from ccert.service.zenoh_transport import LocalWorkers

    tmp.mkdir(parents=True, exist_ok=True)
    url = migrated_sqlite(tmp / "ccert.db")
    engine = make_engine(url)
    svc = CampaignService(make_session_factory(engine), background=False, **service_kw)
    queue = timed_queue_class()(svc)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    workers = LocalWorkers(
        [endpoint],
        queue,
        Keys(DEPLOYMENT),
        n_workers=n_workers,
        store_result=svc.store_worker_result,
        lease_seconds=60.0,
        log_dir=str(tmp),
    )
    workers.start()
    try:
        if not workers.wait_alive(60):
            raise RuntimeError(f"{n_workers} workers did not connect (logs in {tmp})")
        yield Coordinator(url, svc, queue, workers, endpoint)
    finally:
        workers.stop()
        engine.dispose()


# --------------------------------------------------------------------------- 1, 2: small jobs


@dataclass
class JobStats:
    p50: float
    p99: float
    per_s: float
    n: int


MEDIUM_S = 0.05  # the medium job: sleep 50 ms on the worker


def enqueue_sleep_jobs(queue: Any, n: int, seconds: float = 0.0) -> list[int]:
    return [queue.enqueue("sleep", {"seconds": seconds}, max_attempts=3) for _ in range(n)]


def wait_done(queue: Any, ids: list[int], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    want = set(ids)
    while not want <= set(queue.completed):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{len(want - set(queue.completed))} jobs not done in time")
        time.sleep(0.01)


def zenoh_small_jobs(co: Coordinator, n: int, seconds: float = 0.0) -> JobStats:
    # warm-up: every worker has claimed once and is in its claim loop
    wait_done(co.queue, enqueue_sleep_jobs(co.queue, 4), 60)
    ids = enqueue_sleep_jobs(co.queue, n, seconds)
    wait_done(co.queue, ids, 120 + 2 * n * seconds)
    rt = [co.queue.completed[i] - co.queue.claimed[i] for i in ids]
    span = max(co.queue.completed[i] for i in ids) - min(co.queue.claimed[i] for i in ids)
    return JobStats(pct(rt, 50), pct(rt, 99), n / span, n)


def inprocess_small_jobs(tmp: Path, n: int) -> JobStats:
    """The same jobs claimed, run (``run_job``) and completed in this process: no Zenoh."""
    from pydantic import TypeAdapter

    from ccert.schemas.messages import JobPayload
    from ccert.service.db import make_engine, make_session_factory
    from ccert.service.queue import JobQueue
    from ccert.service.zenoh_transport import default_store_result
    from ccert.workers.runtime.jobs import run_job

    tmp.mkdir(parents=True, exist_ok=True)
    engine = make_engine(migrated_sqlite(tmp / "ccert.db"))
    adapter: TypeAdapter[Any] = TypeAdapter(JobPayload)
    try:
        q = JobQueue(make_session_factory(engine))
        for _ in range(n + 4):
            q.enqueue("sleep", {"seconds": 0.0}, max_attempts=3)
        rt: list[float] = []
        t0 = time.perf_counter()
        while True:
            t = time.perf_counter()
            c = q.claim("bench", ["sleep"], 60.0)
            if c is None:
                break
            res = run_job(adapter.validate_python({**c.payload, "kind": c.kind}))

            def writer(s: Any, job: Any, res: Any = res) -> Any:
                return default_store_result(s, job, res)

            q.complete(c.id, c.fencing_token, writer)
            rt.append(time.perf_counter() - t)
        span = time.perf_counter() - t0
        rt = rt[4:]
        return JobStats(pct(rt, 50), pct(rt, 99), (n + 4) / span, n)
    finally:
        engine.dispose()


def zenoh_floor(n: int) -> tuple[float, float]:
    """Bare get → reply round trip on an in-process router (p50, p99): the embedded default's
    router (credentials, access control) and a client with the worker credential."""
    import tempfile

    import zenoh

    from ccert.service.zenoh_access import ensure_local_credentials
    from ccert.service.zenoh_transport import router_config
    from ccert.workers.runtime.worker import client_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    tmp = tempfile.TemporaryDirectory(prefix="ccert-bench-")
    creds = ensure_local_credentials(Path(tmp.name), DEPLOYMENT, [ep])
    router = zenoh.open(
        router_config([ep], deployment=DEPLOYMENT, users_file=creds.users_file, scouting_delay_ms=0)
    )
    echo = f"ccert/{DEPLOYMENT}/claim"  # a key the worker user may query
    stop = threading.Event()
    try:
        qbl = router.declare_queryable(echo, zenoh.handlers.FifoChannel(256), complete=True)

        def serve() -> None:
            while not stop.is_set():
                try:
                    query = qbl.handler.recv()
                except zenoh.ZError:
                    return
                with query:
                    query.reply(echo, b"x" * 200)

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        client = zenoh.open(client_config([ep], config_file=creds.worker_file))
        try:
            payload = b"y" * 300
            rt = []
            deadline = time.monotonic() + 10
            while not list(client.get(echo, payload=payload, timeout=1.0)):
                if time.monotonic() > deadline:
                    raise RuntimeError("echo queryable not reachable")
            for _ in range(n):
                t = time.perf_counter()
                replies = list(client.get(echo, payload=payload, timeout=5.0))
                rt.append(time.perf_counter() - t)
                assert replies
            return pct(rt, 50), pct(rt, 99)
        finally:
            client.close()  # type: ignore[no-untyped-call]
            stop.set()
            qbl.undeclare()
            th.join(5)
    finally:
        router.close()  # type: ignore[no-untyped-call]
        tmp.cleanup()


# --------------------------------------------------------------------------- 3: API load


@dataclass
class ApiStats:
    p50: float
    p99: float
    rps: float
    errors: int
    requests: int


async def _load(
    url: str,
    headers: dict[str, str],
    clients: int,
    seconds: float,
    *,
    method: str = "GET",
    content: bytes | None = None,
    ok_status: tuple[int, ...] = (200,),
) -> ApiStats:
    """``clients`` keep-alive connections, each sending ``method url`` back to back for
    ``seconds`` (a request in flight at the end is waited for and counted)."""
    import httpx

    lat: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(headers=headers, limits=limits, timeout=60.0) as client:
        stop_at = time.perf_counter() + seconds

        async def one() -> None:
            nonlocal errors
            while time.perf_counter() < stop_at:
                t = time.perf_counter()
                try:
                    r = await client.request(method, url, content=content)
                    ok = r.status_code in ok_status
                except httpx.HTTPError:
                    ok = False
                lat.append(time.perf_counter() - t)
                errors += 0 if ok else 1

        t0 = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(clients)))
        span = time.perf_counter() - t0
    return ApiStats(pct(lat, 50), pct(lat, 99), len(lat) / span, errors, len(lat))


@dataclass
class ApiServer:
    base: str
    headers: dict[str, str]
    cid: int
    pid: int


@contextmanager
def api_server(tmp: Path) -> Iterator[ApiServer]:
    """uvicorn (``ccert.service.api.app:create_app``, embedded executor) in its own process on
    a fresh SQLite database and a free loopback port, with a ready Park campaign."""
    import httpx

    tmp.mkdir(parents=True, exist_ok=True)
    url = migrated_sqlite(tmp / "ccert.db")
    port = free_port()
    env = {
        **os.environ,
        "CCERT_DATABASE_URL": url,
        "CCERT_ADMIN_TOKEN": ADMIN,
        "PYTHONUNBUFFERED": "1",
    }
    log = open(tmp / "server.log", "wb")  # closed in finally
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "ccert.service.api.app:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"API server did not start (see {tmp / 'server.log'})")
            time.sleep(0.1)
        headers = {"Authorization": f"Bearer {ADMIN}"}
        spec = json.loads((EXAMPLES / "park_siso_campaign.json").read_text())
        r = httpx.post(f"{base}/api/v1/campaigns", json=spec, headers=headers, timeout=60)
        r.raise_for_status()
        cid = int(r.json()["id"])
        while (
            httpx.get(f"{base}/api/v1/campaigns/{cid}", headers=headers, timeout=10).json()[
                "status"
            ]
            == "precomputing"
        ):
            if time.monotonic() > deadline + 60:
                raise RuntimeError("the Park campaign did not become ready")
            time.sleep(0.1)
        yield ApiServer(base, headers, cid, proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()


def api_load(tmp: Path, clients: int, seconds: float) -> tuple[ApiStats, ApiStats, int]:
    """(healthz, campaign status, campaign id) under the same load, server in a subprocess."""
    with api_server(tmp) as srv:
        health = asyncio.run(_load(f"{srv.base}/healthz", {}, clients, seconds))
        status = asyncio.run(
            _load(f"{srv.base}/api/v1/campaigns/{srv.cid}", srv.headers, clients, seconds)
        )
        return health, status, srv.cid


# --------------------------------------------------------------------------- 3b: the ladder


class ApiLab:
    """A campaign run through the HTTP API with the simulated truth (``TruthLab``), as the
    ``finished`` fixture of tests/service/test_api.py and tests/fault/lab.py do."""

    def __init__(self, http: Any, cid: int) -> None:
        from ccert.schemas.documents import load_campaign, load_system
        from ccert.service.offline import TruthLab
        from ccert.workers.margin import scale_plant

        self.http, self.cid = http, cid
        self.truth_doc = json.loads((EXAMPLES / "park_siso_plant_true.json").read_text())
        truth = load_system(EXAMPLES / "park_siso_plant_true.json")
        campaign = load_campaign(EXAMPLES / "park_siso_campaign.json")
        self.ctrls = {
            e.id: e.system.to_state_space() for e in campaign.controller_set().controllers
        }
        st = self.status()
        if st["status"] not in ("ready", "done"):
            raise RuntimeError(f"campaign {cid} is {st['status']}")
        sc = st["scaling"]
        self.W_i = None if sc["W_i"] is None else np.diag(sc["W_i"])
        self.W_o = None if sc["W_o"] is None else np.diag(sc["W_o"])
        self.lab = TruthLab(
            scale_plant(truth, self.W_i, self.W_o),
            np.array([float(x) for x in st["band_edges"]]),
            np.array(st["points"]),
        )
        self.index = {name: k for k, name in enumerate(st["controller_ids"])}
        self.n_tests = 0

    def status(self) -> dict[str, Any]:
        r = self.http.get(f"/campaigns/{self.cid}")
        r.raise_for_status()
        return r.json()  # type: ignore[no-any-return]

    def next_body(self) -> dict[str, Any] | None:
        """The proposed test run on the simulated truth (upload body); None once decided."""
        from ccert.client import upload_body
        from ccert.workers.margin import scale_controller

        r = self.http.get(f"/campaigns/{self.cid}/next")
        r.raise_for_status()
        nxt = r.json()
        if nxt["done"]:
            return None
        name = nxt["controller"]
        self.n_tests += 1
        test_id = f"T{self.n_tests}:{name}"
        t = self.lab.run_test(
            test_id, scale_controller(self.ctrls[name], self.W_i, self.W_o), self.index[name]
        )
        body: dict[str, Any] = upload_body(t, self.lab.frf[test_id], {"truth": self.truth_doc})
        body["controller_id"] = name
        return body


@dataclass
class Rung:
    clients: int
    stats: ApiStats
    server_cpu: float  # cores the server process used during the rung
    client_cpu: float  # cores this (load-generating) process used


def knee(rungs: Sequence[Rung], grow: float = 1.10) -> int:
    """Index of the first rung after which throughput never again grows by ``grow``×: more
    clients from there on only queue (p99 climbs with the clients, by Little's law)."""
    for k, r in enumerate(rungs):
        if all(o.stats.rps < grow * r.stats.rps for o in rungs[k + 1 :]):
            return k
    return len(rungs) - 1


def ladder(tmp: Path, levels: Sequence[int], seconds: float) -> tuple[list[Rung], list[Rung]]:
    """The status read and an idempotent re-upload (200, ``duplicate``: the write lock,
    BEGIN IMMEDIATE and the re-plan) at each concurrency, on one server."""
    import httpx

    with api_server(tmp) as srv:
        with httpx.Client(base_url=f"{srv.base}/api/v1", headers=srv.headers, timeout=60) as http:
            lab = ApiLab(http, srv.cid)
            body = lab.next_body()
            assert body is not None
            r = http.post(f"/campaigns/{srv.cid}/tests", json=body)
            if r.status_code != 201:
                raise RuntimeError(f"first upload: {r.status_code} {r.text}")
            content = json.dumps(body).encode()
            again = http.post(
                f"/campaigns/{srv.cid}/tests",
                content=content,
                headers={"Content-Type": "application/json"},
            )
            if again.status_code != 200 or not again.json()["duplicate"]:
                raise RuntimeError(f"re-upload not idempotent: {again.status_code} {again.text}")
        out: tuple[list[Rung], list[Rung]] = ([], [])
        jobs = (
            (f"{srv.base}/api/v1/campaigns/{srv.cid}", "GET", None, srv.headers),
            (
                f"{srv.base}/api/v1/campaigns/{srv.cid}/tests",
                "POST",
                content,
                {**srv.headers, "Content-Type": "application/json"},
            ),
        )
        for (url, method, data, headers), rungs in zip(jobs, out, strict=True):
            for c in levels:
                s0, c0, t0 = process_cpu(srv.pid), own_cpu(), time.perf_counter()
                st = asyncio.run(_load(url, headers, c, seconds, method=method, content=data))
                dt = time.perf_counter() - t0
                rungs.append(Rung(c, st, (process_cpu(srv.pid) - s0) / dt, (own_cpu() - c0) / dt))
        # the write rungs stored nothing new: still one test record
        with httpx.Client(base_url=f"{srv.base}/api/v1", headers=srv.headers, timeout=60) as http:
            tests = http.get(f"/campaigns/{srv.cid}/tests").json()
        n = len(tests["tests"])
        if n != 1:
            raise RuntimeError(f"{n} test records after the idempotent re-uploads")
        return out


def ladder_table(name: str, rungs: Sequence[Rung], seconds: float) -> int:
    base = rungs[0].stats
    k = knee(rungs)
    rows = []
    for i, r in enumerate(rungs):
        a = r.stats
        rows.append(
            [
                r.clients,
                ms(a.p50),
                ms(a.p99),
                f"{a.rps:.1f}",
                ratio(a.rps, base.rps),
                ratio(a.p99, base.p99),
                a.requests,
                f"{a.errors} ({100 * a.errors / max(1, a.requests):.2f} %)",
                f"{r.server_cpu:.2f}",
                f"{r.client_cpu:.2f}",
                "**knee**" if i == k else "",
            ]
        )
    table(
        f"API ladder: {name}, {seconds:g} s per rung (baseline = 1 client)",
        [
            "clients",
            "p50 ms",
            "p99 ms",
            "requests/s",
            "req/s / 1 client",
            "p99 / 1 client",
            "requests",
            "errors",
            "server cores",
            "client cores",
            "",
        ],
        rows,
    )
    return k


# --------------------------------------------------------------------------- 4: precompute


def wait_campaign(svc: Any, cid: int, timeout: float) -> dict[str, Any]:
    """Poll the campaign's state (one cheap query every 0.2 s: this process is the
    coordinator, and a faster poll takes CPU from the workers it measures), then return
    its status."""
    from sqlalchemy import select

    from ccert.service.db import Campaign

    deadline = time.monotonic() + timeout
    while True:
        with svc.session_factory() as s:
            state = s.scalar(select(Campaign.state).where(Campaign.id == cid))
        if state != "precomputing":
            st: dict[str, Any] = svc.status(cid).model_dump(mode="json")
            if st["status"] != "ready":
                raise RuntimeError(f"campaign {cid}: {st['status']}: {st['precompute']}")
            return st
        if time.monotonic() > deadline:
            raise RuntimeError(f"campaign {cid} still precomputing after {timeout:.0f} s")
        time.sleep(0.2)


def one_shot(spec: dict[str, Any]) -> tuple[float, Any]:
    from ccert.schemas.documents import parse_campaign
    from ccert.schemas.messages import PrecomputeJob
    from ccert.workers.runtime.jobs import run_job

    stored = parse_campaign(spec, "campaign").model_dump(mode="json")
    t = time.perf_counter()
    out = run_job(PrecomputeJob(campaign_id=0, spec=stored, n_bands=24, chunk_entries=2**26))
    return time.perf_counter() - t, out


def embedded_chunked(tmp: Path, spec: dict[str, Any], **kw: Any) -> tuple[float, dict[str, Any]]:
    from ccert.service.campaigns import CampaignService
    from ccert.service.db import make_engine, make_session_factory
    from ccert.workers.runtime.jobs import CONTROLLER_CACHE

    tmp.mkdir(parents=True, exist_ok=True)
    engine = make_engine(migrated_sqlite(tmp / "ccert.db"))
    CONTROLLER_CACHE.clear()  # cold, as a fresh worker
    svc = CampaignService(make_session_factory(engine), **kw)
    svc.executor.start()
    try:
        t = time.perf_counter()
        cid = svc.create_campaign(spec, "bench").id
        st = wait_campaign(svc, cid, 3600)
        return time.perf_counter() - t, st
    finally:
        svc.executor.stop()
        engine.dispose()


def process_cpu(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def own_cpu() -> float:
    t = os.times()
    return t.user + t.system


def workers_precompute(
    co: Coordinator, spec: dict[str, Any]
) -> tuple[float, dict[str, Any], Any, list[float], float, dict[str, float]]:
    """(wall s, status, assembled table, CPU s of each worker, CPU s of this process,
    phases: ``job_phases``)."""
    cpu0 = [process_cpu(p.pid) for p in co.workers.procs]
    own0 = own_cpu()
    t = time.perf_counter()
    cid = co.service.create_campaign(spec, "bench").id
    st = wait_campaign(co.service, cid, 3600)
    wall = time.perf_counter() - t
    cpu = [process_cpu(p.pid) - c for p, c in zip(co.workers.procs, cpu0, strict=True)]
    own = own_cpu() - own0
    return (
        wall,
        st,
        stored(co.service, cid, len(spec["controllers"])),
        cpu,
        own,
        job_phases(co, cid, t),
    )


def job_phases(co: Coordinator, cid: int, t0: float) -> dict[str, float]:
    """When each kind of the campaign's jobs ran, from the queue's claim and completion
    times (s after the POST): the precompute job's end, the margin jobs' first claim and
    last completion, the tiles' likewise, and each worker's busy time on tiles."""
    from sqlalchemy import select

    from ccert.service.db import Job

    q = co.queue
    with co.service.session_factory() as s:
        rows = s.execute(
            select(Job.id, Job.kind, Job.lease_owner).where(Job.campaign_id == cid)
        ).all()
    out: dict[str, float] = {}
    for kind in ("precompute", "margins", "gap_chunk"):
        ids = [i for i, k, _w in rows if k == f"campaign.{kind}" and i in q.completed]
        if ids:
            out[f"{kind} from"] = min(q.claimed[i] for i in ids) - t0
            out[f"{kind} to"] = max(q.completed[i] for i in ids) - t0
    for w in sorted({w for _i, _k, w in rows if w}):
        ids = [i for i, k, o in rows if o == w and k == "campaign.gap_chunk" and i in q.completed]
        out[f"tiles busy {w}"] = sum(q.completed[i] - q.claimed[i] for i in ids)
    return out


def stored(service: Any, cid: int, n: int) -> Any:
    """The campaign's gap table as stored (float64; the engine holds 16-bit lower bounds)."""
    from sqlalchemy import select

    from ccert.service.campaigns.prepared import stored_table
    from ccert.service.db import GapTableChunk

    with service.session_factory() as s:
        chunks = s.scalars(select(GapTableChunk).where(GapTableChunk.campaign_id == cid))
        return stored_table(n, chunks)


def by_worker(st: dict[str, Any]) -> str:
    parts = []
    for w, kinds in sorted(st["completed_by"].items()):
        k = {k.removeprefix("campaign."): v for k, v in kinds.items()}
        parts.append(f"{w}: " + ", ".join(f"{v} {k}" for k, v in sorted(k.items())))
    return "; ".join(parts)


# --------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="about a second of each part and a 150-controller campaign",
    )
    ap.add_argument("--jobs", type=int, default=None, help="small jobs per setup (400)")
    ap.add_argument("--api-seconds", type=float, default=None, help="load duration (20 s)")
    ap.add_argument("--api-clients", type=int, default=32, help="concurrent clients (32)")
    ap.add_argument(
        "--controllers",
        type=int,
        default=None,
        help="controllers of the precompute campaign (2000)",
    )
    ap.add_argument(
        "--family",
        choices=("park", "f100"),
        default="park",
        help="the precompute campaign: Park's SISO grid (default) or F100-style 5×5 PI",
    )
    ap.add_argument(
        "--chunk-entries",
        type=int,
        default=None,
        help="entries per gap-table chunk (default: the service's)",
    )
    ap.add_argument(
        "--ladder", default=None, help="client counts of the API ladder (1,2,4,8,16,32,64,128)"
    )
    ap.add_argument(
        "--ladder-seconds", type=float, default=None, help="seconds per ladder rung (4 s)"
    )
    ap.add_argument(
        "--medium-jobs",
        type=int,
        default=None,
        help="medium (sleep 0.05 s) jobs per worker setup (200)",
    )
    ap.add_argument(
        "--workers",
        default="1,2,4",
        help="worker counts of the throughput part (1,2,4; the round-trip and "
        "precompute parts use 1 and 2)",
    )
    ap.add_argument(
        "--skip",
        default="",
        help="comma-separated parts to skip: jobs, api, ladder, precompute, baselines (the "
        "precompute's one-shot and embedded runs; the 2-worker table is then compared with "
        "the 1-worker one)",
    )
    ap.add_argument(
        "--json-out",
        type=Path,
        default=None,
        help="also write the ladder and worker-count numbers as JSON (for "
        "tests/fault/report.py --load)",
    )
    args = ap.parse_args(argv)
    n_jobs = args.jobs or (30 if args.quick else 400)
    api_s = args.api_seconds or (1.0 if args.quick else 20.0)
    clients = args.api_clients if not args.quick or args.api_clients != 32 else 8
    n_ctrl = args.controllers or (150 if args.quick else 2000)
    chunk_entries = args.chunk_entries or (1500 if args.quick else None)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    levels = [
        int(x)
        for x in (args.ladder or ("1,2,4,8" if args.quick else "1,2,4,8,16,32,64,128")).split(",")
    ]
    rung_s = args.ladder_seconds or (0.5 if args.quick else 4.0)
    n_medium = args.medium_jobs or (12 if args.quick else 200)
    worker_counts = sorted({1, 2} | {int(x) for x in args.workers.split(",")})

    from ccert.workers import gaptable as gt

    print(f"# bench_service{' --quick' if args.quick else ''}")
    from importlib.metadata import version

    print(
        f"\nmachine: {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, numpy {np.__version__}, eclipse-zenoh "
        f"{version('eclipse-zenoh')}; load average at start {loadavg()}"
    )
    summary: list[str] = []
    phases: list[tuple[str, float]] = []
    facts: dict[str, Any] = {
        "bench": "bench_service",
        "quick": args.quick,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(),
        "load_at_start": loadavg(),
    }
    with tempfile.TemporaryDirectory(prefix="ccert-bench-") as tmpdir:
        tmp = Path(tmpdir)
        spec = park_grid_spec(n_ctrl) if args.family == "park" else f100_grid_spec(n_ctrl)
        results: dict[int, dict[str, Any]] = {}
        medium: dict[int, JobStats] = {}
        for w in worker_counts:
            if {"jobs", "precompute"} <= skip or ("jobs" in skip and w > 2):
                break
            t0 = time.perf_counter()
            with coordinator(tmp / f"workers{w}", w, chunk_entries=chunk_entries) as co:
                phases.append((f"start {w} worker(s)", time.perf_counter() - t0))
                if "jobs" not in skip:
                    t0 = time.perf_counter()
                    results.setdefault(w, {})["jobs"] = zenoh_small_jobs(co, n_jobs)
                    medium[w] = zenoh_small_jobs(co, n_medium, seconds=MEDIUM_S)
                    phases.append((f"small + medium jobs, {w} worker(s)", time.perf_counter() - t0))
                if "precompute" not in skip and w <= 2:
                    results.setdefault(w, {})["pre"] = workers_precompute(co, spec)
                t0 = time.perf_counter()
            phases.append((f"stop {w} worker(s)", time.perf_counter() - t0))

        if "jobs" not in skip:
            base = inprocess_small_jobs(tmp / "inprocess", n_jobs)
            f50, f99 = zenoh_floor(max(100, n_jobs))
            rows = [
                [
                    "in-process claim → run → complete (no Zenoh), baseline",
                    ms(base.p50),
                    ms(base.p99),
                    "1.00×",
                    f"{base.per_s:.0f}",
                    "1.00×",
                ],
                [
                    "bare Zenoh get → reply (transport floor)",
                    ms(f50),
                    ms(f99),
                    ratio(f50, base.p50),
                    "",
                    "",
                ],
            ]
            for w in (1, 2):
                j = results[w]["jobs"]
                rows.append(
                    [
                        f"{w} Zenoh worker{'s' if w > 1 else ''}: claim → result accepted",
                        ms(j.p50),
                        ms(j.p99),
                        ratio(j.p50, base.p50),
                        f"{j.per_s:.0f}",
                        ratio(j.per_s, base.per_s),
                    ]
                )
            table(
                f"small jobs (sleep 0 s), {n_jobs} per setup",
                ["setup", "p50 ms", "p99 ms", "p50 / baseline", "jobs/s", "jobs/s / baseline"],
                rows,
            )
            j1, j2 = results[1]["jobs"], results[2]["jobs"]
            summary.append(
                f"SUMMARY jobs: round trip p50 {ms(j1.p50)} / {ms(j2.p50)} ms, "
                f"p99 {ms(j1.p99)} / {ms(j2.p99)} ms, {j1.per_s:.0f} / "
                f"{j2.per_s:.0f} jobs/s with 1 / 2 workers; in-process "
                f"{base.per_s:.0f} jobs/s"
            )
            rows = []
            for w in worker_counts:
                sm, md = results[w]["jobs"], medium[w]
                rows.append(
                    [
                        str(w),
                        f"{sm.per_s:.0f}",
                        ratio(sm.per_s, j1.per_s),
                        ms(sm.p50),
                        ms(sm.p99),
                        f"{md.per_s:.1f}",
                        ratio(md.per_s, medium[1].per_s),
                        f"{w / MEDIUM_S:.0f}",
                        ms(md.p50),
                        ms(md.p99),
                    ]
                )
            table(
                f"job throughput by worker count: {n_jobs} small (sleep 0 s) and {n_medium} "
                f"medium (sleep {MEDIUM_S:g} s) jobs per setup (baseline = 1 worker)",
                [
                    "workers",
                    "small jobs/s",
                    "/ 1 worker",
                    "small p50 ms",
                    "small p99 ms",
                    "medium jobs/s",
                    "/ 1 worker",
                    "medium ideal jobs/s",
                    "medium p50 ms",
                    "medium p99 ms",
                ],
                rows,
            )
            facts["workers"] = {
                str(w): {
                    "small_per_s": results[w]["jobs"].per_s,
                    "small_p99_s": results[w]["jobs"].p99,
                    "medium_per_s": medium[w].per_s,
                    "medium_ideal_per_s": w / MEDIUM_S,
                }
                for w in worker_counts
            }
            facts["jobs"] = {"small": n_jobs, "medium": n_medium, "medium_seconds": MEDIUM_S}
            summary.append(
                "SUMMARY workers: "
                + "; ".join(
                    f"{w} worker{'s' if w > 1 else ''} {results[w]['jobs'].per_s:.0f} small "
                    f"({ratio(results[w]['jobs'].per_s, j1.per_s)}), {medium[w].per_s:.1f} medium "
                    f"({ratio(medium[w].per_s, medium[1].per_s)}) jobs/s"
                    for w in worker_counts
                )
            )

        if "api" not in skip:
            t0 = time.perf_counter()
            health, status, _cid = api_load(tmp / "api", clients, api_s)
            phases.append(("API (server start, Park campaign, 2 loads)", time.perf_counter() - t0))
            rows = []
            for name, a in (
                ("GET /healthz (baseline)", health),
                ("GET /api/v1/campaigns/{id}", status),
            ):
                rows.append(
                    [
                        name,
                        ms(a.p50),
                        ms(a.p99),
                        f"{a.rps:.0f}",
                        a.requests,
                        f"{a.errors} ({100 * a.errors / max(1, a.requests):.2f} %)",
                        ratio(a.p50, health.p50),
                    ]
                )
            table(
                f"API under load: {clients} concurrent clients for {api_s:g} s each",
                [
                    "endpoint",
                    "p50 ms",
                    "p99 ms",
                    "requests/s",
                    "requests",
                    "errors",
                    "p50 / baseline",
                ],
                rows,
            )
            summary.append(
                f"SUMMARY api: status p50 {ms(status.p50)} ms, p99 "
                f"{ms(status.p99)} ms, {status.rps:.0f} req/s, error rate "
                f"{status.errors / max(1, status.requests):.4f} ({clients} clients)"
            )

        if "ladder" not in skip:
            t0 = time.perf_counter()
            reads, writes = ladder(tmp / "ladder", levels, rung_s)
            phases.append(("API ladder", time.perf_counter() - t0))
            for name, rungs, short in (
                ("GET /api/v1/campaigns/{id}", reads, "read"),
                (
                    "POST /api/v1/campaigns/{id}/tests, idempotent re-upload (200, duplicate)",
                    writes,
                    "write",
                ),
            ):
                k = ladder_table(name, rungs, rung_s)
                top = max(rungs, key=lambda r: r.stats.rps)
                at32 = next((r for r in rungs if r.clients == 32), rungs[-1])
                errs = sum(r.stats.errors for r in rungs)
                facts.setdefault("ladder", {})[short] = {
                    "endpoint": name,
                    "seconds_per_rung": rung_s,
                    "knee_clients": rungs[k].clients,
                    "rungs": [
                        {
                            "clients": r.clients,
                            "p50_s": r.stats.p50,
                            "p99_s": r.stats.p99,
                            "rps": r.stats.rps,
                            "requests": r.stats.requests,
                            "errors": r.stats.errors,
                            "server_cores": r.server_cpu,
                            "client_cores": r.client_cpu,
                        }
                        for r in rungs
                    ],
                }
                summary.append(
                    f"SUMMARY ladder {short}: knee at {rungs[k].clients} clients "
                    f"({rungs[k].stats.rps:.1f} req/s, p99 {ms(rungs[k].stats.p99)} ms); "
                    f"peak {top.stats.rps:.1f} req/s at {top.clients} clients "
                    f"({ratio(top.stats.rps, rungs[0].stats.rps)} 1 client); p99 at "
                    f"{at32.clients} clients {ms(at32.stats.p99)} ms "
                    f"({ratio(at32.stats.p99, rungs[0].stats.p99)} 1 client); "
                    f"{errs} errors in {sum(r.stats.requests for r in rungs)} requests"
                )

        if "precompute" not in skip:
            from ccert.service.db.models import floor_float32

            n = len(spec["controllers"])
            rows = []
            if "baselines" in skip:  # the 1-worker table is the reference
                t_one = float("nan")
                reference = results[1]["pre"][2]
            else:
                c0 = own_cpu()
                t_one, ref = one_shot(spec)
                cpu_one = own_cpu() - c0
                c0 = own_cpu()
                t_emb, st_emb = embedded_chunked(
                    tmp / "embedded", spec, chunk_entries=chunk_entries
                )
                cpu_emb = own_cpu() - c0
                pre = st_emb["precompute"]
                # the stored table: the computed one rounded down to float32
                reference = floor_float32(np.array(ref.nugap))
                rows = [
                    [
                        "one-shot gap_table precompute in this process (baseline)",
                        f"{t_one:.2f}",
                        "1.00×",
                        "",
                        f"{cpu_one:.1f}",
                        "",
                        "1 job",
                    ],
                    [
                        "chunked, embedded executor (this process, 1 thread)",
                        f"{t_emb:.2f}",
                        ratio(t_emb, t_one),
                        "",
                        f"{cpu_emb:.1f}",
                        "",
                        f"{pre['jobs_total']} jobs ({pre['chunks_total']} chunks)",
                    ],
                ]
            same = True
            for w in (1, 2):
                wall, st, nug, wcpu, ccpu, _ph = results[w]["pre"]
                same = same and bool(np.array_equal(nug, reference))
                rows.append(
                    [
                        f"chunked, {w} Zenoh worker{'s' if w > 1 else ''}",
                        f"{wall:.2f}",
                        ratio(wall, t_one),
                        ratio(results[1]["pre"][0], wall),
                        " + ".join(f"{x:.1f}" for x in wcpu),
                        f"{ccpu:.1f}",
                        by_worker(st),
                    ]
                )
            q, c = (2, 1) if args.family == "park" else (10, 5)
            edges = gt.tile_edges(n, q, c, chunk_entries or gt.DEFAULT_TILE_ENTRIES)
            kind = "SISO" if args.family == "park" else "F100-style 5×5"
            table(
                f"precompute of a {n}-controller {kind} campaign (create → ready); "
                f"{len(edges) * (len(edges) + 1) // 2} square tiles of side ≤ "
                f"{edges[0][1] - edges[0][0]}",
                [
                    "setup",
                    "wall s",
                    "time / one-shot",
                    "speedup vs 1 worker",
                    "compute CPU s",
                    "coordinator CPU s",
                    "jobs done by",
                ],
                rows,
            )
            ph_rows = []
            for w in (1, 2):
                ph = results[w]["pre"][5]
                ph_rows.append(
                    [
                        str(w),
                        f"{ph.get('precompute to', float('nan')):.1f}",
                        f"{ph.get('margins from', float('nan')):.1f} → "
                        f"{ph.get('margins to', float('nan')):.1f}",
                        f"{ph.get('gap_chunk from', float('nan')):.1f} → "
                        f"{ph.get('gap_chunk to', float('nan')):.1f}",
                        ", ".join(
                            f"{k.removeprefix('tiles busy ')} {v:.1f}"
                            for k, v in ph.items()
                            if k.startswith("tiles busy")
                        ),
                    ]
                )
            table(
                "phases (s after the POST): the precompute job (layout), the margin jobs "
                "(model margins and the pivot's bounds), the tiles (enqueued by the last "
                "margin job)",
                ["workers", "precompute job ends", "margin jobs", "tiles", "tile busy s"],
                ph_rows,
            )
            what = "the 1-worker table" if "baselines" in skip else "the one-shot table"
            print(f"\nworker tables equal to {what} bit for bit: {same}")
            print(
                "(compute CPU: this process for the first two rows, each worker process for "
                "the others; wall ≫ CPU means the process waited for a core)"
            )
            w1, w2 = results[1]["pre"][0], results[2]["pre"][0]
            summary.append(
                f"SUMMARY precompute: n={n} "
                + ("" if "baselines" in skip else f"one-shot {t_one:.2f} s, embedded ")
                + ("" if "baselines" in skip else f"chunked {t_emb:.2f} s, ")
                + f"1 worker {w1:.2f} s, 2 workers {w2:.2f} s, "
                f"speedup {w1 / w2:.2f}x, equal={same}"
            )
    print("\nphases: " + ", ".join(f"{k} {v:.1f} s" for k, v in phases))
    print(f"\nload average at end {loadavg()}\n")
    for line in summary:
        print(line)
    if args.json_out is not None:
        facts["load_at_end"] = loadavg()
        args.json_out.write_text(json.dumps(facts, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
