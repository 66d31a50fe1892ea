"""Hosts as Linux network namespaces: a coordinator namespace and one namespace per worker.

Layout (everything inside namespaces created here; the host's interfaces and routes are
never touched — even the veth pairs are created from inside the coordinator namespace):

    coordinator ns  <name>-c : lo, bridge br0 10.231.0.1/24, ports v1 … vN
    worker ns k     <name>-wk: lo, eth0 10.231.0.(10+k)/24, the peer of vk

A partition of worker k is ``ip link set vk down`` in the coordinator namespace (its
packets are dropped both ways, the TCP connections stay open), heal is ``up``.  ``tc netem``
is not required (it is missing on some kernels).

Processes are started with ``ip netns exec NS …`` (``ip`` execs the command: the Popen pid is
the process itself, so signals reach it directly).  The test process stays in the host
namespace; :class:`NetnsThread` runs calls on a thread that has joined a namespace (Linux
namespaces are per thread), so its HTTP client reaches a coordinator listening on that
namespace's loopback.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any, TypeVar

T = TypeVar("T")

SUBNET = "10.231.0"
COORD_IP = f"{SUBNET}.1"
CLONE_NEWNET = 0x40000000
_counter = itertools.count(1)


class NetnsUnavailable(RuntimeError):
    pass


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise NetnsUnavailable(f"ip {' '.join(args)}: {p.stderr.strip() or p.returncode}")
    return p


def probe() -> str | None:
    """None if namespaces, veth pairs and bridges work here, else why not."""
    if os.geteuid() != 0:
        return "network-namespace fault tests need root"
    if shutil.which("ip") is None:
        return "network-namespace fault tests need iproute2 (`ip`)"
    name = f"ccf-{os.getpid()}-probe"
    try:
        _ip("netns", "add", name)
    except (NetnsUnavailable, OSError) as exc:
        return f"`ip netns add` fails here: {exc}"
    try:
        _ip("-n", name, "link", "add", "br0", "type", "bridge")
        _ip("-n", name, "link", "add", "p0", "type", "veth", "peer", "name", "p1")
        _ip("-n", name, "link", "set", "p0", "master", "br0")
    except NetnsUnavailable as exc:
        return f"veth / bridge in a namespace fail here: {exc}"
    finally:
        _ip("netns", "del", name, check=False)
    if not hasattr(ctypes.CDLL(None), "setns"):
        return "libc has no setns()"
    return None


class NetnsThread:
    """A single thread living in network namespace ``ns``: ``call(fn, …)`` runs ``fn`` there.

    Sockets opened by ``fn`` belong to ``ns`` (and stay usable from anywhere)."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self._pool = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"netns-{ns}", initializer=self._enter
        )
        self._entered = False
        self.call(lambda: None)
        if not self._entered:
            raise NetnsUnavailable(f"could not enter network namespace {ns}")

    def _enter(self) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(f"/run/netns/{self.ns}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                err = ctypes.get_errno()
                raise OSError(err, f"setns({self.ns}): {os.strerror(err)}")
        finally:
            os.close(fd)
        self._entered = True

    def call(self, fn: Callable[..., T], *args: Any, timeout: float = 300.0, **kw: Any) -> T:
        return self._pool.submit(fn, *args, **kw).result(timeout=timeout)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class Net:
    """A coordinator namespace and ``n_workers`` worker namespaces on one bridge.

    Every process started through :meth:`popen` is killed (SIGKILL, by pid) in
    :meth:`close`, and the namespaces are deleted, whatever state a failed test left."""

    def __init__(self, n_workers: int, log_dir: Path) -> None:
        self.name = f"ccf-{os.getpid()}-{next(_counter)}"
        self.coord = f"{self.name}-c"
        self.workers = [f"{self.name}-w{k}" for k in range(1, n_workers + 1)]
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen[bytes]] = []
        self._created: list[str] = []
        self._threads: dict[str, NetnsThread] = {}
        self._down: set[int] = set()
        self._lock = threading.Lock()
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ topology

    def _build(self) -> None:
        c = self.coord
        _ip("netns", "add", c)
        self._created.append(c)
        _ip("-n", c, "link", "set", "lo", "up")
        _ip("-n", c, "link", "add", "br0", "type", "bridge", "forward_delay", "0")
        _ip("-n", c, "addr", "add", f"{COORD_IP}/24", "dev", "br0")
        _ip("-n", c, "link", "set", "br0", "up")
        for k, ns in enumerate(self.workers, start=1):
            _ip("netns", "add", ns)
            self._created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # created from inside the coordinator namespace, the peer placed straight in ns
            _ip(
                "-n", c, "link", "add", f"v{k}", "type", "veth", "peer", "name", "eth0", "netns", ns
            )
            _ip("-n", c, "link", "set", f"v{k}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.worker_ip(k)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    @staticmethod
    def worker_ip(k: int) -> str:
        return f"{SUBNET}.{10 + k}"

    def partition(self, k: int) -> None:
        """Cut worker k off (its coordinator-side port down)."""
        with self._lock:
            _ip("-n", self.coord, "link", "set", f"v{k}", "down")
            self._down.add(k)

    def heal(self, k: int) -> None:
        with self._lock:
            _ip("-n", self.coord, "link", "set", f"v{k}", "up")
            self._down.discard(k)

    def heal_all(self) -> None:
        for k in sorted(self._down):
            self.heal(k)

    def thread(self, ns: str | None = None) -> NetnsThread:
        ns = ns or self.coord
        if ns not in self._threads:
            self._threads[ns] = NetnsThread(ns)
        return self._threads[ns]

    # ------------------------------------------------------------------ processes

    def popen(
        self,
        ns: str,
        argv: Sequence[str],
        log: str,
        *,
        env: dict[str, str] | None = None,
        stdin: int | None = subprocess.DEVNULL,
        stdout: int | IO[bytes] | None = None,
        cwd: Path | None = None,
    ) -> subprocess.Popen[bytes]:
        """``argv`` in namespace ``ns``; stderr (and stdout unless given) to ``log``."""
        path = self.log_dir / log
        with open(path, "ab") as fh:  # the child keeps its own descriptor
            p = subprocess.Popen(
                ["ip", "netns", "exec", ns, *argv],
                stdin=stdin,
                stdout=fh if stdout is None else stdout,
                stderr=fh,
                env=env,
                cwd=cwd,
            )
        self.procs.append(p)
        return p

    def close(self) -> None:
        for t in self._threads.values():
            t.close()
        self._threads = {}
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)  # a stopped process dies of SIGKILL too
                    os.kill(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        # anything still running in our namespaces was started by one of our processes
        for ns in self._created:
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        deadline = time.monotonic() + 10
        for ns in reversed(self._created):
            while _ip("netns", "del", ns, check=False).returncode != 0:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.1)
        self._created = []
