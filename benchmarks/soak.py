"""Soak of the coordinator service (docs/reliability.md): continuous activity, a worker SIGKILLed
periodically, memory sampled, and a zero-loss check at the end.

Run:  python benchmarks/soak.py [--minutes 10] [--workers 3] [--kill-every 60]
                                [--job-rate 5] [--sample-every 10] [--keep DIR]
                                [--serve-prefix "python -m memray run --native -o F"]

Real components only, on loopback: ``python -m ccert serve`` in its own process (uvicorn, the
in-process Zenoh router on a free port, the Dispatcher, SQLite under a temp directory,
``--workers 0``) and ``--workers`` ``python -m ccert.workers.runtime.worker`` processes.  For
``--minutes`` minutes:

- **campaigns**: Park's SISO campaign (73 controllers), α alternating 0.3 / 0.35, created
  through the HTTP API, precomputed by the workers and run to the end with the simulated lab
  (``TruthLab`` + ``ccert.client.upload_body``, as tests/service/test_api.py's ``finished``
  fixture); every third upload is sent twice (the second must be a ``duplicate``);
- **small jobs**: a steady stream of ``sleep`` jobs (0–50 ms) enqueued into the database at
  ``--job-rate`` per second;
- **kills**: the last worker slot is SIGKILLed every ``--kill-every`` seconds and restarted
  under a new worker id (the other slots are never killed, so their memory is comparable);
- **memory**: the RSS of the coordinator (and its anonymous and file-backed parts) and of
  every worker every ``--sample-every`` s.

Then the load stops, the last campaign is finished, the queue drains, and the same integrity
check as the fault scenarios runs (tests/fault/integrity.py: every job done exactly once with
one accepted result, or failed with a reason; audit trails replay; every test record stored
once, every acknowledged upload present), plus: every enqueued small job is accounted for, and
every campaign is ``done`` with the decisions (outcome, deciding tests, inequality per
controller) and the test sequence of an offline ``run_campaign`` of the same campaign.

It prints the memory table (first vs last minute, slope MB/min), jobs done, kills survived,
and ``SOAK PASS`` / ``SOAK FAIL``; the exit status is 1 on any loss or integrity failure
(a correctness check: no timing is asserted).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

from bench_service import (  # noqa: E402
    EXAMPLES,
    ApiLab,
    free_port,
    loadavg,
    migrated_sqlite,
    table,
)

from tests.fault.cluster import clean_env as child_env  # noqa: E402  (one BLAS thread)

DEPLOYMENT = "soak"
ALPHAS = (0.3, 0.35)


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    """Resident set size of ``pid`` in MB (Linux /proc; NaN if gone); ``field`` RssAnon
    (heap and other private memory) or RssFile (mapped files: libraries, SQLite's WAL and
    shared-memory index) splits it."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return float("nan")


# --------------------------------------------------------------------------- processes


class Coordinator:
    """``python -m ccert serve --workers 0`` on loopback, on the given database."""

    def __init__(self, tmp: Path, db_url: str, lease: float, prefix: list[str]) -> None:
        self.tmp = tmp
        self.data = tmp / "serve-data"
        self.http_port = free_port()
        self.zenoh_port = free_port()
        self.log_path = tmp / "serve.log"
        self.log = open(self.log_path, "wb")  # closed in stop()
        argv = [
            *(prefix or [sys.executable]),
            "-m",
            "ccert",
            "serve",
            "--data-dir",
            str(self.data),
            "--database-url",
            db_url,
            "--host",
            "127.0.0.1",
            "--http-port",
            str(self.http_port),
            "--zenoh-port",
            str(self.zenoh_port),
            "--workers",
            "0",
            "--deployment",
            DEPLOYMENT,
            "--worker-lease",
            str(lease),
        ]
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=child_env(),
            cwd=tmp,
        )
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.token = ""

    def wait_ready(self, timeout: float = 90.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while True:
            try:
                if httpx.get(f"{self.base}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ccert serve did not start:\n{self.log_path.read_text()}")
            time.sleep(0.1)
        self.token = json.loads((self.data / "client.json").read_text())["token"]

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()
        return self.proc.returncode


@dataclass
class Slot:
    """A worker slot: its current process and how many generations it has had."""

    k: int
    proc: subprocess.Popen[bytes] | None = None
    gen: int = 0
    ids: list[str] = field(default_factory=list)
    died: list[str] = field(default_factory=list)  # unexpected exits


class Workers:
    def __init__(self, tmp: Path, endpoint: str, n: int, coord: Coordinator, db_url: str) -> None:
        self.tmp, self.endpoint = tmp, endpoint
        # the router's worker config (its Zenoh credential) and the database for the tokens
        self.config = coord.data / "zenoh" / "worker.json5"
        self.db_url = db_url
        self.slots = [Slot(k) for k in range(1, n + 1)]
        self.logs: list[Any] = []
        self.lock = threading.Lock()

    def spawn(self, slot: Slot) -> None:
        slot.gen += 1
        wid = f"soak-{slot.k}-g{slot.gen}"
        slot.ids.append(wid)
        log = open(self.tmp / f"{wid}.log", "wb")  # closed in stop()
        self.logs.append(log)
        from ccert.service.db import make_engine, make_session_factory
        from ccert.service.tokens import create_token

        engine = make_engine(self.db_url)
        try:  # each worker its own token (label = its id), in its environment
            token = str(create_token(make_session_factory(engine), "worker", wid, "soak")["token"])
        finally:
            engine.dispose()
        slot.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert.workers.runtime.worker",
                "--connect",
                self.endpoint,
                "--config",
                str(self.config),
                "--deployment",
                DEPLOYMENT,
                "--worker-id",
                wid,
                "--idle-max",
                "0.2",
            ],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**child_env(), "CCERT_WORKER_TOKEN": token},
            cwd=ROOT,
        )

    def start(self) -> None:
        for s in self.slots:
            self.spawn(s)

    def kill_and_restart(self, slot: Slot) -> None:
        with self.lock:
            assert slot.proc is not None
            slot.proc.send_signal(signal.SIGKILL)
            slot.proc.wait(15)
            self.spawn(slot)

    def check(self) -> None:
        """Restart (and remember) any worker that exited without being killed by us."""
        with self.lock:
            for s in self.slots:
                if s.proc is not None and s.proc.poll() is not None:
                    s.died.append(f"{s.ids[-1]} exited {s.proc.returncode}")
                    self.spawn(s)

    def stop(self) -> None:
        with self.lock:
            self.slots, slots = [], self.slots
        for s in slots:
            if s.proc is not None and s.proc.poll() is None:
                s.proc.terminate()
        for s in slots:
            if s.proc is not None:
                try:
                    s.proc.wait(30)
                except subprocess.TimeoutExpired:
                    s.proc.kill()
                    s.proc.wait(10)
        for log in self.logs:
            log.close()


# --------------------------------------------------------------------------- activity


@dataclass
class CampaignRun:
    cid: int
    alpha: float
    bodies: list[dict[str, Any]] = field(default_factory=list)
    acknowledged: list[tuple[int, str]] = field(default_factory=list)
    duplicates_ok: int = 0
    problems: list[str] = field(default_factory=list)
    decisions: list[tuple[str, str, list[str], str | None]] | None = None
    status: str = ""
    seconds: float = 0.0


def park_spec(alpha: float) -> dict[str, Any]:
    spec: dict[str, Any] = json.loads((EXAMPLES / "park_siso_campaign.json").read_text())
    spec["alpha"] = alpha
    spec["name"] = f"soak: Park SISO at alpha {alpha}"
    return spec


def run_one_campaign(
    http: Any, alpha: float, rng: random.Random, timeout: float = 600.0
) -> CampaignRun:
    t0 = time.monotonic()
    r = http.post("/campaigns", json=park_spec(alpha))
    if r.status_code != 201:
        raise RuntimeError(f"create: {r.status_code} {r.text}")
    run = CampaignRun(int(r.json()["id"]), alpha)
    deadline = time.monotonic() + timeout
    while (st := http.get(f"/campaigns/{run.cid}").json())["status"] == "precomputing":
        if time.monotonic() > deadline:
            run.problems.append(f"campaign {run.cid} still precomputing after {timeout:.0f} s")
            return run
        time.sleep(0.25)
    if st["status"] not in ("ready", "done"):
        run.problems.append(f"campaign {run.cid} is {st['status']}: {st.get('precompute')}")
        run.status = st["status"]
        return run
    lab = ApiLab(http, run.cid)
    while (body := lab.next_body()) is not None:
        if len(run.bodies) >= 40:
            run.problems.append(f"campaign {run.cid}: more than 40 tests")
            break
        r = http.post(f"/campaigns/{run.cid}/tests", json=body)
        if r.status_code != 201 or r.json().get("duplicate"):
            run.problems.append(
                f"campaign {run.cid} upload {len(run.bodies) + 1}: {r.status_code} {r.text[:300]}"
            )
            break
        run.bodies.append(body)
        rep = r.json()
        run.acknowledged.append((int(rep["test_record_id"]), str(rep["sha256"])))
        if len(run.bodies) % 3 == 0:  # the same result again: must be recognized
            again = http.post(f"/campaigns/{run.cid}/tests", json=body)
            if (
                again.status_code == 200
                and again.json()["duplicate"]
                and again.json()["test_record_id"] == rep["test_record_id"]
            ):
                run.duplicates_ok += 1
            else:
                run.problems.append(
                    f"campaign {run.cid}: re-upload {again.status_code} {again.text[:300]}"
                )
        if rng.random() < 0.5:
            http.get(f"/campaigns/{run.cid}/controllers").raise_for_status()
    dec = http.get(f"/campaigns/{run.cid}/decisions").json()
    run.decisions = [
        (d["controller"], d["outcome"] or "undecided", list(d["tests"] or []), d["inequality"])
        for d in dec["controllers"]
    ]
    run.status = http.get(f"/campaigns/{run.cid}").json()["status"]
    run.seconds = time.monotonic() - t0
    return run


_OFFLINE: dict[float, dict[str, Any]] = {}


def offline(alpha: float) -> dict[str, Any]:
    """The offline ``run_campaign`` of the same campaign (cached per α)."""
    if alpha not in _OFFLINE:
        from ccert.schemas.documents import load_campaign, load_system
        from ccert.service.offline import run_campaign

        c = load_campaign(EXAMPLES / "park_siso_campaign.json").model_copy(update={"alpha": alpha})
        _OFFLINE[alpha] = run_campaign(
            c, load_system(EXAMPLES / "park_siso_plant_true.json")
        ).summary()
    return _OFFLINE[alpha]


def compare_offline(run: CampaignRun) -> tuple[list[str], int]:
    """(failures, controllers whose evidence differs) against the offline run.

    Compared: the status (``done``), the sequence of tests, and each controller's outcome
    (certified / rejected / undecided) — what tests/service/test_api.py compares.  The
    deciding tests and inequality are counted, not failed: the coordinator stores a decision
    when it is first made, the offline summary reports the evidence of the final plan (which
    may cite more tests, e.g. T1+T3+T6 for a controller the coordinator certified on T1)."""
    ref = offline(run.alpha)
    out = []
    if run.status != "done":
        out.append(f"campaign {run.cid}: status {run.status}")
    tested = [b["controller_id"] for b in run.bodies]
    if tested != ref["tested"]:
        out.append(f"campaign {run.cid}: tested {tested} ≠ offline {ref['tested']}")
    want = {name: c["status"] for name, c in ref["controllers"].items()}
    got = {d[0]: d[1] for d in run.decisions or []}
    if got != want:
        diff = sorted(
            (k, got.get(k), want.get(k)) for k in set(got) | set(want) if got.get(k) != want.get(k)
        )
        out.append(
            f"campaign {run.cid}: {len(diff)} outcomes differ from the offline run "
            f"(controller, here, offline), e.g. {diff[:3]}"
        )
    evidence = {
        name: (list(c["decided_by"] or []), c["inequality"])
        for name, c in ref["controllers"].items()
    }
    n_ev = sum(
        1 for d in run.decisions or [] if d[1] != "undecided" and evidence.get(d[0]) != (d[2], d[3])
    )
    return out, n_ev


class Loop(threading.Thread):
    """Calls ``step`` until ``stop`` is set; an exception ends the loop and is kept."""

    def __init__(self, name: str, step: Callable[[], None], stop: threading.Event) -> None:
        super().__init__(name=name, daemon=True)
        self.step, self.stop = step, stop
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.step()
        except BaseException as exc:  # reported at the end
            self.error = exc


# --------------------------------------------------------------------------- memory


def growth(samples: list[tuple[float, float]], window: float) -> tuple[float, float, float]:
    """(mean MB in the first window, mean MB in the last window, slope MB/min) of
    (t seconds, MB) samples; the slope is a least-squares fit over all samples."""
    pts = [(t, m) for t, m in samples if np.isfinite(m)]
    if len(pts) < 2:
        return float("nan"), float("nan"), float("nan")
    t = np.array([p[0] for p in pts])
    m = np.array([p[1] for p in pts])
    first = float(m[t <= t[0] + window].mean())
    last = float(m[t >= t[-1] - window].mean())
    slope = float(np.polyfit(t / 60.0, m, 1)[0])
    return first, last, slope


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="duration of the load (10)")
    ap.add_argument("--workers", type=int, default=3, help="worker processes (3)")
    ap.add_argument(
        "--kill-every",
        type=float,
        default=None,
        help="seconds between SIGKILLs of the last worker (60; a third of the "
        "duration if that is shorter)",
    )
    ap.add_argument("--job-rate", type=float, default=5.0, help="small jobs per second (5)")
    ap.add_argument(
        "--sample-every",
        type=float,
        default=None,
        help="RSS sampling period in s (10; 2 for runs under 2 minutes)",
    )
    ap.add_argument("--lease", type=float, default=10.0, help="job lease of the workers (10 s)")
    ap.add_argument("--seed", type=int, default=8)
    ap.add_argument(
        "--json-out",
        type=Path,
        default=None,
        help="also write the result as JSON (for tests/fault/report.py --load)",
    )
    ap.add_argument(
        "--keep", type=Path, default=None, help="keep the database and logs in this directory"
    )
    ap.add_argument(
        "--serve-prefix",
        default="",
        metavar="CMD",
        help="run the coordinator as CMD -m ccert serve …, e.g. a profiler: "
        '"python -m memray run --native --aggregate -o serve.bin" (default: this python)',
    )
    args = ap.parse_args(argv)
    duration = 60.0 * args.minutes
    kill_every = args.kill_every or min(60.0, max(5.0, duration / 3))
    sample_every = args.sample_every or (10.0 if duration >= 120 else 2.0)
    window = min(60.0, duration / 3)
    if args.workers < 2:
        ap.error("--workers: at least 2 (one of them is killed)")

    import httpx
    from sqlalchemy import func, select

    from ccert.service.db import Job, TestRecord, make_engine, make_session_factory
    from ccert.service.queue import JobQueue
    from tests.fault.integrity import check_integrity

    print(
        f"# soak: {args.minutes:g} min, {args.workers} workers, SIGKILL every "
        f"{kill_every:g} s, {args.job_rate:g} small jobs/s"
    )
    print(
        f"\nmachine: {os.cpu_count()} CPUs, Python {sys.version.split()[0]}; load average "
        f"at start {loadavg()}"
    )
    for a in ALPHAS:
        offline(a)  # before the clock starts
    tmpdir = None if args.keep else tempfile.TemporaryDirectory(prefix="ccert-soak-")
    tmp = args.keep or Path(tmpdir.name)  # type: ignore[union-attr]
    tmp.mkdir(parents=True, exist_ok=True)
    db_url = migrated_sqlite(tmp / "ccert.db")
    engine = make_engine(db_url)
    sf = make_session_factory(engine)
    queue = JobQueue(sf)
    coord = Coordinator(tmp, db_url, args.lease, shlex.split(args.serve_prefix))
    workers = Workers(tmp, f"tcp/127.0.0.1:{coord.zenoh_port}", args.workers, coord, db_url)
    rng = random.Random(args.seed)
    stop_load = threading.Event()
    stop_all = threading.Event()
    small: list[int] = []
    runs: list[CampaignRun] = []
    kills: list[float] = []
    mid_job: list[bool] = []  # the killed worker held a job
    mem: dict[str, list[tuple[float, float]]] = {}
    failures: list[str] = []
    t_start = 0.0
    try:
        coord.wait_ready()
        workers.start()
        http = httpx.Client(
            base_url=f"{coord.base}/api/v1",
            timeout=120,
            headers={"Authorization": f"Bearer {coord.token}"},
        )
        t_start = time.monotonic()

        def enqueue() -> None:
            small.append(
                queue.enqueue("sleep", {"seconds": round(rng.uniform(0, 0.05), 3)}, max_attempts=5)
            )
            stop_load.wait(rng.expovariate(args.job_rate))

        def campaign() -> None:
            run = run_one_campaign(http, ALPHAS[len(runs) % len(ALPHAS)], random.Random(len(runs)))
            runs.append(run)
            if stop_load.is_set():
                stop_all.set()  # the last campaign is finished: the driver ends

        def holding(wid: str) -> bool:
            with sf() as s:
                return bool(
                    s.scalar(
                        select(func.count())
                        .select_from(Job)
                        .where(Job.status == "running", Job.lease_owner == wid)
                    )
                )

        def killer() -> None:
            if stop_load.wait(kill_every):
                return
            slot = workers.slots[-1]
            # preferably while it holds a job (up to 5 s of waiting for one)
            until = time.monotonic() + 5
            while not holding(slot.ids[-1]) and time.monotonic() < until:
                time.sleep(0.01)
            mid_job.append(holding(slot.ids[-1]))
            workers.kill_and_restart(slot)
            kills.append(time.monotonic() - t_start)

        def sampler() -> None:
            t = time.monotonic() - t_start
            mem.setdefault("coordinator", []).append((t, rss_mb(coord.proc.pid)))
            for part in ("RssAnon", "RssFile"):
                mem.setdefault(f"coordinator {part}", []).append((t, rss_mb(coord.proc.pid, part)))
            for s in workers.slots:
                if s.proc is not None:
                    key = f"worker {s.k}" + (" (killed slot)" if s is workers.slots[-1] else "")
                    mem.setdefault(key, []).append((t, rss_mb(s.proc.pid)))
            workers.check()
            stop_all.wait(sample_every)

        loops = [
            Loop("enqueue", enqueue, stop_load),
            Loop("killer", killer, stop_load),
            Loop("campaigns", campaign, stop_all),
            Loop("sampler", sampler, stop_all),
        ]
        for lp in loops:
            lp.start()
        while time.monotonic() - t_start < duration:
            time.sleep(0.5)
            if any(lp.error is not None for lp in loops):
                break
        stop_load.set()
        t_load = time.monotonic() - t_start
        loops[2].join(900)  # the campaign in progress runs to its end
        stop_all.set()
        for lp in loops:
            lp.join(60)
            if lp.error is not None:
                failures.append(f"{lp.name} loop: {type(lp.error).__name__}: {lp.error}")

        # drain: nothing queued or running
        deadline = time.monotonic() + 300
        while True:
            with sf() as s:
                busy = (
                    s.scalar(
                        select(func.count())
                        .select_from(Job)
                        .where(Job.status.in_(("queued", "running")))
                    )
                    or 0
                )
            if not busy or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        if busy:
            failures.append(f"{busy} jobs still queued or running 300 s after the load")
        t_end = time.monotonic() - t_start

        # integrity
        acknowledged = [a for r in runs for a in r.acknowledged]

        class _Db:
            pass

        dbv = _Db()
        dbv.sf = sf  # type: ignore[attr-defined]
        integ = None
        try:
            integ = check_integrity(
                dbv,
                acknowledged=acknowledged,  # type: ignore[arg-type]
                expect_done=False,
            )
        except AssertionError as exc:
            failures.append(f"integrity: {exc}")
        with sf() as s:
            rows = {
                j.id: (j.status, j.last_error)
                for j in s.scalars(select(Job).where(Job.id.in_(small)))
            }
            per_campaign = dict(
                s.execute(
                    select(Job.campaign_id, func.count())
                    .where(Job.campaign_id.is_not(None))
                    .group_by(Job.campaign_id)
                ).all()
            )
            records = dict(
                s.execute(
                    select(TestRecord.campaign_id, func.count()).group_by(TestRecord.campaign_id)
                ).all()
            )
        missing = [i for i in small if i not in rows]
        if missing:
            failures.append(f"{len(missing)} enqueued small jobs missing, e.g. {missing[:5]}")
        small_done = sum(st == "done" for st, _ in rows.values())
        small_failed = [(i, e) for i, (st, e) in rows.items() if st != "done"]
        if any(not e for _i, e in small_failed):
            failures.append(f"small jobs not done without a reason: {small_failed[:5]}")
        evidence_differs = 0
        for r in runs:
            failures += r.problems
            if not r.problems:
                bad, n_ev = compare_offline(r)
                failures += bad
                evidence_differs += n_ev
            if records.get(r.cid, 0) != len(r.bodies):
                failures.append(
                    f"campaign {r.cid}: {records.get(r.cid, 0)} test records "
                    f"stored, {len(r.bodies)} uploaded"
                )
        if not runs:
            failures.append("no campaign finished")
        died = [d for s in workers.slots for d in s.died]

        # report
        table(
            "memory (RSS, MB)",
            [
                "process",
                "samples",
                f"first {window:.0f} s",
                f"last {window:.0f} s",
                "growth",
                "slope MB/min",
            ],
            [
                [k, len(v), f"{a:.1f}", f"{b:.1f}", f"{b - a:+.1f}", f"{sl:+.2f}"]
                for k, v in mem.items()
                for a, b, sl in [growth(v, window)]
            ],
        )
        jobs_total = integ.jobs if integ else len(rows)
        table(
            "activity",
            ["quantity", "value"],
            [
                ["load duration", f"{t_load:.0f} s (drained at {t_end:.0f} s)"],
                [
                    "campaigns run to the end",
                    f"{len(runs)} ({', '.join(str(r.cid) for r in runs)})",
                ],
                [
                    "tests uploaded / duplicate re-uploads recognized",
                    f"{sum(len(r.bodies) for r in runs)} / {sum(r.duplicates_ok for r in runs)}",
                ],
                ["campaign jobs", str(sum(per_campaign.values()))],
                [
                    "small jobs enqueued / done / failed with a reason",
                    f"{len(small)} / {small_done} / {len(small_failed)}",
                ],
                [
                    "all jobs: done once / failed / re-claimed",
                    "n/a"
                    if integ is None
                    else f"{integ.done} / {integ.failed} / {integ.reclaimed} "
                    f"({integ.claims} claims for {jobs_total} jobs)",
                ],
                [
                    "worker SIGKILLs survived",
                    f"{len(kills)} (at "
                    f"{', '.join(f'{t:.0f}' for t in kills)} s), {sum(mid_job)} of them while it "
                    "held a job",
                ],
                ["unexpected worker exits", ", ".join(died) or "none"],
                ["campaign wall time (s)", ", ".join(f"{r.seconds:.0f}" for r in runs)],
                [
                    "decided controllers whose stored evidence (tests, inequality) differs from "
                    "the offline summary's (outcome equal)",
                    str(evidence_differs),
                ],
            ],
        )
        print(f"\nload average at end {loadavg()}\n")
        co = growth(mem.get("coordinator", []), window)
        print(
            f"SUMMARY soak: {t_load / 60:.1f} min, {len(kills)} kills, {len(runs)} "
            f"campaigns, {sum(len(r.bodies) for r in runs)} tests, {small_done}/{len(small)} "
            f"small jobs done, {jobs_total} jobs in all; coordinator RSS {co[0]:.0f} → "
            f"{co[1]:.0f} MB ({co[2]:+.2f} MB/min); loss: "
            f"{'none' if not failures else 'SEE FAILURES'}"
        )
        if args.json_out is not None:
            args.json_out.write_text(
                json.dumps(
                    {
                        "bench": "soak",
                        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                        "cpus": os.cpu_count(),
                        "minutes": t_load / 60,
                        "workers": args.workers,
                        "kill_every_s": kill_every,
                        "kills": len(kills),
                        "kills_mid_job": sum(mid_job),
                        "campaigns": len(runs),
                        "tests": sum(len(r.bodies) for r in runs),
                        "duplicates_recognized": sum(r.duplicates_ok for r in runs),
                        "jobs": jobs_total,
                        "small_jobs": len(small),
                        "small_done": small_done,
                        "reclaimed": None if integ is None else integ.reclaimed,
                        "failed_with_reason": None if integ is None else integ.failed,
                        "evidence_differs": evidence_differs,
                        "unexpected_exits": died,
                        "memory": {
                            k: dict(
                                zip(
                                    ("first_mb", "last_mb", "slope_mb_per_min"),
                                    growth(v, window),
                                    strict=True,
                                )
                            )
                            for k, v in mem.items()
                        },
                        "window_s": window,
                        "failures": failures,
                        "passed": not failures,
                        "load_at_end": loadavg(),
                    },
                    indent=1,
                )
            )
        if failures:
            print("\nSOAK FAIL")
            for f in failures:
                print(f"- {f}")
            return 1
        print(
            "\nSOAK PASS: no job lost or done twice, every test stored once, every "
            "campaign decided as offline"
        )
        return 0
    finally:
        stop_load.set()
        stop_all.set()
        workers.stop()
        rc = coord.stop()
        if rc not in (0, None):
            print(f"(ccert serve exited {rc}; log {coord.log_path})", file=sys.stderr)
        engine.dispose()
        if tmpdir is not None:
            tmpdir.cleanup()


if __name__ == "__main__":
    sys.exit(main())
