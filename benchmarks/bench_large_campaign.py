"""A large SISO campaign through a real ``ccert serve`` (issue 14: "a coordinator that stays
small and fast").

Run:  python benchmarks/bench_large_campaign.py [--n 20000] [--quick] [--sqlite]

Starts ``python -m ccert serve`` on a fresh PostgreSQL database (127.0.0.1:5432, trust auth;
``--sqlite`` for the embedded default) with its 2 local Zenoh worker processes, then, over
HTTP with an admin token from ``ccert token create``:

1. ``POST /campaigns`` with n Park-family controllers ρ1 z/(z + ρ2) (benchmarks/
   bench_service.py's grid): the request's wall time (validation and storage; the
   precomputation starts after the reply);
2. the precomputation on the 2 workers, polled to ``ready``;
3. ``GET /next`` five times: the first loads the stored table into the prepared cache, the
   others plan over it; then one bounds upload (``POST /tests``, a claimed deterministic bound,
   stored as asserted; the campaign lets asserted bounds decide) and one more ``GET /next``;
4. the coordinator's peak RSS (VmHWM of the serve process, not its workers) and its RSS at the
   end, against the baseline of the same run: the n×n float64 table the engine held before
   (8n² bytes), and the 16-bit table it holds now (2n² bytes).

Targets (issue 14, n = 20,000): POST < 10 s, GET /next < 1 s, peak RSS < 1.5 GB.  Nothing is
asserted; ``--quick`` (n = 600) is the smoke test's version.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_service import loadavg, park_grid_spec  # noqa: E402

PG = "postgresql+psycopg://postgres@127.0.0.1:5432/"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def status_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def fresh_database(sqlite_dir: Path | None) -> tuple[str, str | None]:
    if sqlite_dir is not None:
        return f"sqlite:///{sqlite_dir / 'bench.db'}", None
    import sqlalchemy as sa

    name = f"ccert_bench_large_{os.getpid()}"
    eng = sa.create_engine(PG + "postgres", isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    eng.dispose()
    return PG + name, name


def drop_database(name: str | None) -> None:
    if name is None:
        return
    import sqlalchemy as sa

    eng = sa.create_engine(PG + "postgres", isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    eng.dispose()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20_000, help="controllers (20000)")
    ap.add_argument("--quick", action="store_true", help="n = 600, the smoke test's run")
    ap.add_argument("--sqlite", action="store_true", help="the embedded SQLite database")
    ap.add_argument("--timeout", type=float, default=3600.0, help="precompute limit (s)")
    args = ap.parse_args(argv)
    n = 600 if args.quick else args.n
    print(f"large campaign through ccert serve: n = {n}, load average {loadavg()}")
    with tempfile.TemporaryDirectory(prefix="ccert-bench-large-") as tmpd:
        tmp = Path(tmpd)
        url, dbname = fresh_database(tmp if args.sqlite else None)
        port = free_port()
        base = f"http://127.0.0.1:{port}/api/v1"
        env = {**os.environ, "CCERT_DATA_DIR": str(tmp / "data")}
        log = (tmp / "serve.log").open("w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "ccert", "serve", "--db", url, "--upgrade", "--port",
             str(port), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--workers", "2",
             "--deployment", f"benchlarge{os.getpid()}"],
            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp, start_new_session=True,
        )  # fmt: skip
        try:
            return run(proc, base, url, n, env, args.timeout, tmp)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
            log.close()
            drop_database(dbname)


def run(
    proc: subprocess.Popen[bytes], base: str, url: str, n: int, env: dict[str, str],
    timeout: float, tmp: Path,
) -> int:  # fmt: skip
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None or time.monotonic() > deadline:
            print((tmp / "serve.log").read_text()[-3000:])
            return 1
        try:
            if httpx.get(base.removesuffix("/api/v1") + "/healthz", timeout=2).is_success:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    token = subprocess.run(
        [sys.executable, "-m", "ccert", "token", "create", "--role", "admin", "--database-url",
         url], capture_output=True, text=True, check=True, env=env,
    ).stdout.strip()  # fmt: skip
    rss0 = status_kb(proc.pid, "VmRSS")
    spec = {**park_grid_spec(n), "accept_asserted_bounds": True}
    body = json.dumps(spec).encode()
    h = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    rows: list[tuple[str, str, str]] = []
    with httpx.Client(base_url=base, headers=h, timeout=600) as c:
        t0 = time.perf_counter()
        r = c.post("/campaigns", content=body)
        t_post = time.perf_counter() - t0
        r.raise_for_status()
        cid = r.json()["id"]
        rows.append(
            (f"POST /campaigns ({len(body) / 1e6:.1f} MB body)", f"{t_post:.2f} s", "< 10 s")
        )
        t0 = time.perf_counter()
        while True:
            st = c.get(f"/campaigns/{cid}").json()
            if st["status"] in ("ready", "done", "failed"):
                break
            if time.perf_counter() - t0 > timeout:
                print(f"precompute not done after {timeout:.0f} s: {st.get('precompute')}")
                return 1
            time.sleep(2.0)
        t_pre = time.perf_counter() - t0
        if st["status"] == "failed":
            print(f"precompute failed: {st.get('precompute')}")
            return 1
        rows.append(("precompute, 2 Zenoh workers", f"{t_pre:.1f} s", ""))
        rss_ready = status_kb(proc.pid, "VmRSS")
        nexts = []
        for _ in range(5):
            t0 = time.perf_counter()
            r = c.get(f"/campaigns/{cid}/next")
            nexts.append(time.perf_counter() - t0)
            r.raise_for_status()
        top = r.json()
        rows.append(("GET /next, first (loads the table)", f"{nexts[0]:.2f} s", "< 1 s"))
        rest = f"{min(nexts[1:]):.2f} / {max(nexts[1:]):.2f} s"
        rows.append(("GET /next, next 4 (best / worst)", rest, "< 1 s"))
        bound = {"controller_id": top["controller"], "b_lower": 0.31, "b_upper": 0.32,
                 "kind": "deterministic", "stable": True}  # fmt: skip
        t0 = time.perf_counter()
        r = c.post(f"/campaigns/{cid}/tests", json=bound)
        t_up = time.perf_counter() - t0
        if not r.is_success:
            print(f"POST /tests: {r.status_code} {r.text[:500]}")
            return 1
        t0 = time.perf_counter()
        c.get(f"/campaigns/{cid}/next").raise_for_status()
        t_after = time.perf_counter() - t0
        rows.append(("POST /tests (an asserted bound)", f"{t_up:.2f} s", ""))
        rows.append(("GET /next after it", f"{t_after:.2f} s", "< 1 s"))
    peak, end = status_kb(proc.pid, "VmHWM"), status_kb(proc.pid, "VmRSS")
    dense, compact = 8 * n * n, 2 * n * n
    mb = f"{rss0 / 1e3:.0f} / {rss_ready / 1e3:.0f} / {end / 1e3:.0f} MB"
    rows.append(("coordinator RSS idle / ready / end", mb, ""))
    rows.append(("coordinator peak RSS (VmHWM)", f"{peak / 1e3:.0f} MB", "< 1500 MB"))
    rows.append(("baseline: n×n float64 table", f"{dense / 1e6:.0f} MB", ""))
    rows.append(("the engine's 16-bit table", f"{compact / 1e6:.0f} MB", ""))
    w = max(len(a) for a, _, _ in rows)
    for a, b, t in rows:
        print(f"  {a:<{w}}  {b:>18}  {t}")
    print(f"  peak RSS / float64 table: {peak * 1e3 / dense:.2f}")
    print(f"  proposal: {top['controller']} (score {top['score']})")
    print(
        f"SUMMARY large: n={n} post {t_post:.2f} s, precompute {t_pre:.1f} s, next first "
        f"{nexts[0]:.2f} s / later {max([*nexts[1:], t_after]):.2f} s, peak RSS "
        f"{peak / 1e3:.0f} MB ({peak * 1e3 / dense:.2f}x the float64 table)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
