"""deploy/: the shipped Zenoh configs, systemd units, compose file and local launcher.

The site router config (router-site.json5: TLS, user/password, access control) is run for
real on loopback, with certificates made by openssl and a users file, the paths substituted
into the shipped text: a worker with the worker credentials connects over TLS and completes a
job (claim, heartbeats, result, liveliness), a client with no or wrong credentials cannot
open a session, and the worker credential cannot publish into a team key or another
deployment's keys, serve the coordinator's keys, or declare another deployment's token —
checked by subscribers / queries that receive nothing, next to controls that do.
"""

from __future__ import annotations

import configparser
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
import zenoh
from sqlalchemy import select

from ccert.cli import build_parser
from ccert.schemas.messages import Keys, SleepJob
from ccert.service.db import make_engine, make_session_factory, upgrade
from ccert.service.db.models import Worker as WorkerRow
from ccert.service.queue import JobQueue
from ccert.service.zenoh_transport import Dispatcher, coordinator_config
from ccert.workers.runtime.worker import Worker, client_config
from tests.helpers import free_port, wait_until

# mostly processes started and waited for: in the child pytest of a full run (tests/conftest.py)
pytestmark = pytest.mark.in_child

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
ZENOH = DEPLOY / "zenoh"
SITE = Keys("site")  # the deployment name written in router-site.json5
PASSWORDS = {"worker": "w-secret-1", "coordinator": "c-secret-2"}


# --------------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    "name", ["router.json5", "router-site.json5", "worker.json5", "coordinator.json5", "lab.json5"]
)
def test_every_shipped_zenoh_config_loads_with_explicit_endpoints(name: str) -> None:
    cfg = zenoh.Config.from_file(str(ZENOH / name))

    def get(key: str) -> Any:
        return json.loads(cfg.get_json(key))

    assert get("scouting/multicast/enabled") is False
    assert get("transport/shared_memory/enabled") is False  # see the test below
    mode = get("mode")
    endpoints = get("listen/endpoints" if mode == "router" else "connect/endpoints")
    assert endpoints and all("/" in e and ":" in e for e in endpoints), endpoints
    assert mode == ("router" if name.startswith("router") else "client")
    if name.startswith("router"):  # never open
        acl = get("access_control")
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert get("transport/auth/usrpwd/dictionary_file")
    if name == "router-site.json5":
        assert all(e.startswith("tls/") for e in endpoints)
    if name == "router.json5":  # exactly what plain `ccert serve` writes for itself
        from ccert.service.zenoh_access import router_config_text

        ours = router_config_text(
            deployment="default",
            listen=endpoints,
            users_file=get("transport/auth/usrpwd/dictionary_file"),
        )
        made = zenoh.Config.from_json5(ours)
        for key in ("listen", "scouting", "transport", "access_control"):
            assert json.loads(made.get_json(key)) == get(key), key
    if name in ("worker.json5", "coordinator.json5", "lab.json5"):
        assert get("transport/auth/usrpwd/user") == name.split(".")[0]
        assert get("connect/exit_on_failure") is False  # waits for a restarting router


def test_no_shared_memory_mapping_reaches_the_coordinator(tmp_path: Path) -> None:
    """Zenoh 1.x sends local messages over 3 KB through a 16 MB shared-memory pool per peer,
    and the receiver keeps the pool of a peer that was killed mapped: a one-hour soak with a
    worker SIGKILLed every minute grew the coordinator by 1 GB of /dev/shm mappings.  Every
    config ccert builds turns it off (the shipped files: the test above): a 200 kB reply
    from the coordinator's router session to a worker's client session and a 200 kB query
    payload back leave no /dev/shm mapping in this process (with Zenoh's default config the
    same exchange maps eight)."""
    from ccert.service.zenoh_access import ensure_local_credentials
    from ccert.service.zenoh_transport import coordinator_config, router_config
    from ccert.workers.runtime.worker import client_config

    port = free_port()
    listen = [f"tcp/127.0.0.1:{port}"]
    made = ensure_local_credentials(tmp_path, "shm", listen)
    for cfg in (
        router_config(listen, deployment="shm", users_file=made.users_file),
        coordinator_config(listen=listen, config_file=made.router_file),
        client_config(listen, config_file=made.worker_file),
        client_config(listen, config_file=made.lab_file),
        client_config(listen),
    ):
        assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    router = zenoh.open(coordinator_config(listen=listen, config_file=made.router_file))
    got: list[int] = []
    queryable = router.declare_queryable(
        "ccert/shm/claim",
        lambda q: (got.append(len(q.payload.to_bytes()) if q.payload else 0),
                   q.reply("ccert/shm/claim", b"z" * 200_000), q.drop()),
    )  # fmt: skip
    worker = zenoh.open(client_config(listen, config_file=made.worker_file))
    try:
        replies = [
            len(r.ok.payload.to_bytes())
            for r in worker.get("ccert/shm/claim", payload=b"y" * 200_000, timeout=10)
            if r.ok is not None
        ]
        assert replies == [200_000] and got == [200_000]
        mapped = [line for line in Path("/proc/self/maps").read_text().splitlines()
                  if "/dev/shm/" in line]  # fmt: skip
        assert mapped == []
    finally:
        queryable.undeclare()
        worker.close()  # type: ignore[no-untyped-call]
        router.close()  # type: ignore[no-untyped-call]


def test_the_shipped_json5_text_also_loads_through_insert_json5() -> None:
    # from_json5 is the other entry point (a config assembled in a program)
    text = (ZENOH / "router.json5").read_text()
    cfg = zenoh.Config.from_json5(text)
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


# --------------------------------------------------------------------------- the site router


@dataclass
class Tls:
    ca: Path
    cert: Path
    key: Path


@pytest.fixture(scope="module")
def tls(tmp_path_factory: pytest.TempPathFactory) -> Tls:
    """A CA and a router certificate for localhost / 127.0.0.1 (the commands of README.md)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("tls")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-days",
        "30",
        "-subj",
        "/CN=ccert test CA",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
    )
    run(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-subj",
        "/CN=localhost",
        "-keyout",
        "router.key",
        "-out",
        "router.csr",
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
        "basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n"
    )
    run(
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "30",
        "-extfile",
        "ext.cnf",
        "-out",
        "router.pem",
    )
    return Tls(d / "ca.pem", d / "router.pem", d / "router.key")


def _site_text(name: str, tmp: Path, tls: Tls, port: int) -> Path:
    """The shipped file with this machine's paths, port and passwords substituted."""
    text = (ZENOH / name).read_text()
    for old, new in (
        ("/etc/ccert/tls/ca.pem", str(tls.ca)),
        ("/etc/ccert/tls/router.pem", str(tls.cert)),
        ("/etc/ccert/tls/router.key", str(tls.key)),
        ("/etc/ccert/zenoh-users.txt", str(tmp / "zenoh-users.txt")),
        ("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}"),
        ("tls/coordinator.example.org:7447", f"tls/localhost:{port}"),
        ("tls/router.example.org:7447", f"tls/localhost:{port}"),
    ):
        text = text.replace(old, new)
    user = name.split(".")[0]
    text = text.replace('"CHANGE-ME"', json.dumps(PASSWORDS.get(user, "")))
    out = tmp / name
    out.write_text(text)
    os.chmod(out, 0o600)
    return out


class Site:
    """The site router (router-site.json5) and a coordinator: either the router itself
    (in-process, as ``ccert serve --zenoh-config``) or a client with the coordinator
    credentials (coordinator.json5, as with a standalone zenohd)."""

    def __init__(self, tmp: Path, tls: Tls, mode: str) -> None:
        self.tmp, self.tls = tmp, tls
        self.port = free_port()
        (tmp / "zenoh-users.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
        os.chmod(tmp / "zenoh-users.txt", 0o600)
        self.router_file = _site_text("router-site.json5", tmp, tls, self.port)
        self.worker_file = _site_text("worker.json5", tmp, tls, self.port)
        self.endpoint = f"tls/localhost:{self.port}"
        rcfg = coordinator_config(config_file=self.router_file)
        rcfg.insert_json5("scouting/delay", "0")
        self.router = zenoh.open(rcfg)
        self.coord_session = self.router
        if mode == "external":
            cfile = _site_text("coordinator.json5", tmp, tls, self.port)
            self.coord_session = zenoh.open(
                coordinator_config(connect=[self.endpoint], config_file=cfile)
            )
        self.engine = make_engine(f"sqlite:///{tmp / 'ccert.db'}")
        upgrade(self.engine)
        self.sessions = make_session_factory(self.engine)
        self.queue = JobQueue(self.sessions)
        self.dispatcher = Dispatcher(
            self.coord_session, self.queue, SITE, lease_seconds=1.5, reap_interval=0.5
        ).start()
        self.opened: list[zenoh.Session] = []

    def worker_token(self, wid: str) -> str:
        """A worker API token labelled ``wid`` (ccert token create --role worker)."""
        from ccert.service.tokens import create_token

        return str(create_token(self.sessions, "worker", wid, "test")["token"])

    def client(self, user: str | None, password: str | None = None) -> zenoh.Session:
        cfg = zenoh.Config.from_file(str(self.worker_file))
        cfg.insert_json5(
            "transport/auth/usrpwd",
            json.dumps({"user": user, "password": password if user else None}),
        )
        s = zenoh.open(cfg)
        self.opened.append(s)
        return s

    def close(self) -> None:
        for s in self.opened:
            s.close()
        self.dispatcher.stop()
        if self.coord_session is not self.router:
            self.coord_session.close()
        self.router.close()
        self.engine.dispose()


# "in-process": the coordinator is the site router (ccert serve --zenoh-config); "external":
# a client of it with the coordinator credentials (coordinator.json5, as with a standalone
# zenohd): the same checks, in the slow suite
@pytest.fixture(params=["in-process", pytest.param("external", marks=pytest.mark.slow)])
def site(request: pytest.FixtureRequest, tmp_path: Path, tls: Tls) -> Iterator[Site]:
    s = Site(tmp_path, tls, request.param)
    try:
        yield s
    finally:
        s.close()


def test_site_router_refuses_sessions_without_the_right_credentials(site: Site) -> None:
    site.client("worker", PASSWORDS["worker"])  # the same config with the right password
    for user, password in (
        (None, None),
        ("worker", "wrong"),
        ("intruder", "x"),
        ("coordinator", PASSWORDS["worker"]),
    ):
        with pytest.raises(zenoh.ZError):
            site.client(user, password)
    # and TLS is required: the plain tcp port of the same address is not a Zenoh router
    cfg = client_config([f"tcp/127.0.0.1:{site.port}"])
    cfg.insert_json5(
        "transport/auth/usrpwd", json.dumps({"user": "worker", "password": PASSWORDS["worker"]})
    )
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg)


def test_a_worker_process_with_the_site_credentials_completes_a_job(site: Site) -> None:
    """``ccert worker --config worker.json5`` over TLS through the access control: claim,
    heartbeats (the 2.5 s job outlives the 1.5 s lease: attempt 1 stays), result, token."""
    jid = site.queue.enqueue("sleep", SleepJob(seconds=2.5).model_dump(mode="json"))
    log = site.tmp / "site-w1.log"
    with open(log, "wb") as fh:
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert",
                "worker",
                "--config",
                str(site.worker_file),
                "--deployment",
                SITE.deployment,
                "--worker-id",
                "site-w1",
                "--idle-max",
                "0.1",
                "-v",
            ],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env={**os.environ, "CCERT_WORKER_TOKEN": site.worker_token("site-w1")},
        )
    try:
        wait_until(
            lambda: site.queue.get(jid).status == "done",
            60,
            f"the job done by the site worker:\n{log.read_text()}",
        )
        job = site.queue.get(jid)
        assert (job.attempts, job.completed_token, job.lease_owner) == (1, 1, "site-w1")
        assert job.result == {"kind": "sleep", "seconds": 2.5}
        with site.sessions() as s:
            w = s.get(WorkerRow, "site-w1")
            assert w is not None and w.status == "alive" and w.info is not None
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
        wait_until(lambda: "site-w1" not in site.dispatcher.alive_workers(), 10, "token withdrawn")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def _drain(handler: Any) -> list[str]:
    out = []
    while (x := handler.try_recv()) is not None:
        out.append(str(x.key_expr))
    return out


def test_the_worker_credential_is_confined_to_its_deployment_s_worker_keys(site: Site) -> None:
    fifo = zenoh.handlers.FifoChannel
    # listeners on the router's own session: every put under ccert/, every token of any
    # deployment, and a query key of another deployment
    seen = site.router.declare_subscriber("ccert/**", fifo(256))
    tokens = site.router.liveliness().declare_subscriber(
        "ccert/*/workers/*", fifo(64), history=True
    )
    other_claim = site.router.declare_queryable("ccert/other/claim", fifo(16), complete=True)
    served: list[str] = []

    def serve() -> None:
        while True:
            try:
                q = other_claim.handler.recv()
            except zenoh.ZError:
                return
            with q:
                served.append(str(q.key_expr))
                q.reply("ccert/other/claim", b"{}")

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    w = site.client("worker", PASSWORDS["worker"])
    c = site.client("coordinator", PASSWORDS["coordinator"])
    try:
        # what a worker may do works: its token is seen, its claim answered
        token = w.liveliness().declare_token(SITE.worker("good"))
        wait_until(lambda: "good" in site.dispatcher.alive_workers(), 10, "the worker's token")
        good = site.worker_token("good")
        reply = Worker(w, SITE, "good", credential=good, query_timeout=3.0).claim()
        assert reply is not None and reply.status == "no-job"

        # what it may not do: publish anywhere (even on its own keys), subscribe (to read
        # others' results), declare another deployment's token, query another deployment,
        # serve a key of its deployment
        for key in (
            "ccert/site/team/campaigns",
            "ccert/site/claim",
            "ccert/site/result",
            "ccert/other/claim",
            "ccert/other/workers/x",
            "ccert/site/workers/good",
        ):
            w.put(key, b"forged")
        eavesdrop = w.declare_subscriber("ccert/**", fifo(64))
        intruder = w.liveliness().declare_token("ccert/other/workers/intruder")
        replies = list(w.get("ccert/other/claim", payload=b"{}", timeout=2.0))
        evil = w.declare_queryable("ccert/site/extra", fifo(16), complete=True)
        time.sleep(0.5)  # declarations and puts take ~1 ms to propagate: ample time
        stolen = list(c.get("ccert/site/extra", payload=b"?", timeout=2.0))
        assert replies == [] and served == [] and stolen == []
        assert evil.handler.try_recv() is None
        assert _drain(seen.handler) == []
        assert sorted(str(x.key_expr) for x in iter(tokens.handler.try_recv, None)) == [
            "ccert/site/workers/good"
        ]

        # controls: a put of the coordinator user reaches the router's subscriber but not
        # the worker's; the other deployment's queryable answers a (local) query
        c.put("ccert/site/team/campaigns", b"ok")
        wait_until(
            lambda: _drain(seen.handler) == ["ccert/site/team/campaigns"],
            5,
            "the coordinator's put",
        )
        assert eavesdrop.handler.try_recv() is None
        got = list(site.router.get("ccert/other/claim", payload=b"{}", timeout=3.0))
        assert [r.ok is not None for r in got] == [True] and served == ["ccert/other/claim"]
        for ent in (token, intruder, evil, eavesdrop):
            ent.undeclare()
    finally:
        seen.undeclare()
        tokens.undeclare()
        other_claim.undeclare()
        t.join(5)


# --------------------------------------------------------------------------- units, compose


def _ccert_args(command: list[str]) -> list[str]:
    """The arguments after the ccert executable (or `python -m ccert`)."""
    for k, word in enumerate(command):
        if word.endswith("/ccert") or word == "ccert":
            return command[k + 1 :]
    raise AssertionError(f"no ccert command in {command}")


def _parses(args: list[str]) -> Any:
    return build_parser().parse_args(args)


@pytest.mark.parametrize("unit", ["ccert-coordinator.service", "ccert-worker@.service"])
def test_systemd_units_run_ccert_with_options_it_knows(unit: str) -> None:
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(DEPLOY / "systemd" / unit)
    service = cp["Service"]
    args = _parses(_ccert_args(shlex.split(service["ExecStart"].replace("%H-%i", "h-1"))))
    assert service["KillSignal"] == "SIGTERM" and int(service["TimeoutStopSec"]) >= 30
    if unit.startswith("ccert-worker"):
        assert args.command == "worker" and args.config == "/etc/ccert/worker.json5"
        assert service["KillMode"] == "mixed"  # SIGTERM to the worker, not its pool
        assert service["Restart"] == "always"
    else:
        assert args.command == "serve" and args.config == "/etc/ccert/coordinator.json"
    assert cp["Install"]["WantedBy"] == "multi-user.target"


def test_compose_runs_postgres_a_coordinator_and_two_workers() -> None:
    doc = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = doc["services"]
    assert set(services) == {"postgres", "coordinator", "worker"}
    assert services["worker"]["deploy"]["replicas"] == 2
    coord = _parses(_ccert_args(services["coordinator"]["command"]))
    # the worker's shell: wait for the router's worker config, make its token, exec the worker
    shell = services["worker"]["command"]
    assert shell[:2] == ["sh", "-c"]
    steps = [shlex.split(x.replace("$$", "$")) for x in shell[2].split("&&")]
    made = steps[0][steps[0].index("ccert") : steps[0].index(">")]
    token = _parses(_ccert_args(made))
    worker = _parses(_ccert_args(steps[1][1:]))
    assert coord.command == "serve" and coord.db.startswith("postgresql+psycopg://")
    assert coord.upgrade and coord.workers == 0 and coord.zenoh_listen == ["tcp/0.0.0.0:7447"]
    assert coord.insecure  # a private network: authentication and ACL on, no TLS
    assert (token.token_command, token.role, token.db) == ("create", "worker", coord.db)
    assert worker.command == "worker" and worker.connect == ["tcp/coordinator:7447"]
    assert worker.config == "/var/lib/ccert/zenoh/worker.json5" and worker.token_file
    assert coord.deployment == worker.deployment
    assert services["coordinator"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert (DEPLOY / "Dockerfile").is_file()


@pytest.mark.slow  # long: the slow suite (CI runs it after the default one)
def test_run_local_starts_a_coordinator_and_n_workers_and_stops_them(tmp_path: Path) -> None:
    http, zport = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CCERT_")}
    env.update(
        CCERT_DATA_DIR=str(tmp_path / "data"),
        CCERT_PORT=str(http),
        CCERT_ZENOH_PORT=str(zport),
        CCERT_DEPLOYMENT=f"runlocal{os.getpid()}",
        CCERT=f"{sys.executable} -m ccert",
    )
    with open(tmp_path / "run.log", "wb") as fh:
        p = subprocess.Popen(
            ["bash", str(DEPLOY / "run-local.sh"), "2"],
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
            start_new_session=True,
        )
    try:

        def healthy() -> bool:
            assert p.poll() is None, (tmp_path / "run.log").read_text()
            try:
                return httpx.get(f"http://127.0.0.1:{http}/healthz", timeout=1).is_success
            except httpx.HTTPError:
                return False

        wait_until(healthy, 60, "the coordinator")
        engine = make_engine(f"sqlite:///{tmp_path / 'data' / 'ccert.db'}")
        try:

            def alive() -> set[str]:
                with make_session_factory(engine)() as s:
                    return {
                        w.id
                        for w in s.scalars(select(WorkerRow).where(WorkerRow.status == "alive"))
                    }

            got = wait_until(lambda: len(a := alive()) == 2 and a, 60, "2 workers")
            assert all(w.endswith(("-w1", "-w2")) for w in got), got
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=60) == 0
            wait_until(lambda: not alive(), 10, "the workers revoked")
        finally:
            engine.dispose()
        cfg = json.loads((tmp_path / "data" / "client.json").read_text())
        assert cfg["url"] == f"http://127.0.0.1:{http}" and cfg["token"]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
