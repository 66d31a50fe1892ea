"""``GET /campaigns/{id}`` under load generated from separate processes (issue 14, "API speed").

Run:  python benchmarks/bench_api_status.py [--clients 32] [--processes 2] [--seconds 10]
                                            [--quick]

The server is uvicorn with ``ccert.service.api.app:create_app`` in its own process (SQLite,
embedded executor, a ready Park campaign; benchmarks/bench_service.py's ``api_server``),
with uvloop and httptools where installed.  The load comes from ``--processes`` other
processes, each holding its share of ``--clients`` keep-alive HTTP/1.1 connections that
send requests back to back for ``--seconds``.  The load generator writes raw requests on
asyncio streams (a few µs each) rather than through an HTTP client library, so that on this
2-core machine it takes as little as possible of the CPU the server needs.

Measured in the same run: ``GET /healthz`` (the app's floor: routing, no auth, no database)
as the baseline, then ``GET /api/v1/campaigns/{id}`` with a bearer token.  Printed: requests
per second, p50 and p99 latency, errors, and the ratios to the baseline.  Target (issue 14):
≥ 1,000 requests/s and p99 < 100 ms with 32 clients.  Nothing is asserted; ``--quick``
(1 s per endpoint) is the smoke test's version.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from urllib.parse import urlsplit

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_service import api_server, loadavg, pct


async def _connection(
    host: str, port: int, request: bytes, stop_at: float, lat: list[float], bad: list[int]
) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    try:
        while time.perf_counter() < stop_at:
            t = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head[9:12])
            length = 0
            for line in head.split(b"\r\n")[1:]:
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            lat.append(time.perf_counter() - t)
            if status != 200:
                bad.append(status)
    finally:
        writer.close()


def _generator(
    url: str, token: str | None, clients: int, start_at: float, seconds: float, out: Connection
) -> None:
    """One load process: ``clients`` connections from ``start_at`` (wall clock) on."""
    u = urlsplit(url)
    host, port = u.hostname or "127.0.0.1", int(u.port or 80)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    request = f"GET {u.path} HTTP/1.1\r\nHost: {host}:{port}\r\n{auth}\r\n".encode()
    lat: list[float] = []
    bad: list[int] = []

    async def main() -> float:
        await asyncio.sleep(max(0.0, start_at - time.time()))
        t0 = time.perf_counter()
        stop_at = t0 + seconds
        await asyncio.gather(
            *(_connection(host, port, request, stop_at, lat, bad) for _ in range(clients))
        )
        return time.perf_counter() - t0

    span = asyncio.run(main())
    out.send((lat, len(bad), span))
    out.close()


def load(
    url: str, token: str | None, clients: int, processes: int, seconds: float
) -> tuple[float, float, float, int, int]:
    """(requests/s, p50 ms, p99 ms, errors, requests) over all load processes."""
    ctx = mp.get_context("spawn")
    start_at = time.time() + 1.5  # after every process has started
    shares = [clients // processes + (k < clients % processes) for k in range(processes)]
    pipes, procs = [], []
    for share in shares:
        rx, tx = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_generator, args=(url, token, share, start_at, seconds, tx))
        p.start()
        pipes.append(rx)
        procs.append(p)
    lat: list[float] = []
    errors, span = 0, 0.0
    for rx in pipes:
        got_lat, got_bad, got_span = rx.recv()
        lat.extend(got_lat)
        errors += got_bad
        span = max(span, got_span)
    for p in procs:
        p.join()
    return len(lat) / span, 1e3 * pct(lat, 50), 1e3 * pct(lat, 99), errors, len(lat)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=32, help="connections in all (32)")
    ap.add_argument("--processes", type=int, default=2, help="load processes (2)")
    ap.add_argument("--seconds", type=float, default=10.0, help="load per endpoint (10 s)")
    ap.add_argument("--quick", action="store_true", help="1 s per endpoint")
    args = ap.parse_args(argv)
    seconds = 1.0 if args.quick else args.seconds
    print(
        f"GET /campaigns/{{id}}: {args.clients} clients from {args.processes} processes, "
        f"{seconds:g} s each; load average {loadavg()}"
    )
    with (
        tempfile.TemporaryDirectory(prefix="ccert-bench-api-") as tmpd,
        api_server(Path(tmpd)) as srv,
    ):
        token = srv.headers["Authorization"].removeprefix("Bearer ")
        rows = [
            ("GET /healthz (baseline)", load(f"{srv.base}/healthz", None, args.clients,
                                             args.processes, seconds)),
            ("GET /api/v1/campaigns/{id}", load(f"{srv.base}/api/v1/campaigns/{srv.cid}",
                                                token, args.clients, args.processes, seconds)),
        ]  # fmt: skip
    base_rps, base_p50 = rows[0][1][0], rows[0][1][1]
    print(f"  {'endpoint':<28} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'errors':>7} "
          f"{'requests':>9} {'req/s / base':>13} {'p50 / base':>11}")  # fmt: skip
    for name, (rps, p50, p99, err, n) in rows:
        print(
            f"  {name:<28} {rps:8.0f} {p50:8.2f} {p99:8.2f} {err:7d} {n:9d} "
            f"{rps / base_rps:12.2f}× {p50 / base_p50:10.2f}×"
        )
    rps, _p50, p99, err, _n = rows[1][1]
    print(
        f"SUMMARY api status: {rps:.0f} req/s, p99 {p99:.1f} ms, {err} errors, "
        f"{args.clients} clients from {args.processes} processes (target ≥ 1000 req/s, "
        "p99 < 100 ms)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
