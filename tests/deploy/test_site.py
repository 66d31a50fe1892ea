"""``ccert site init`` + ``ccert serve --site`` + ``ccert worker --site``: a real site on
loopback (TLS with openssl-made certificates, the generated users file and access-control
list, an explicit SQLite file, free ports), as subprocesses.

- the site worker (``ccert worker --site``) connects over TLS and completes a job; workers
  with no credential or a wrong password never connect (their logs keep retrying, no job is
  claimed, the ``workers`` table never lists them);
- the worker credential cannot publish into its deployment's team keys or another
  deployment's keys, nor serve a key: subscribers with the coordinator credential and with an
  ``auditor`` credential the test adds to the site (allowed to publish and subscribe on all
  of ``ccert/**``) receive nothing from it, while the controls from those credentials arrive;
- ``serve --site`` refuses, with one line and exit 2, a site whose users file is missing, and
  (checked in-process) an implicit database, the ACL off, a worker rule outside the
  deployment, multicast on, a missing certificate.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from sqlalchemy import select

from ccert.cli import build_parser, main
from ccert.cmd_serve import resolve_settings
from ccert.cmd_worker import worker_argv
from ccert.schemas.documents import SchemaError
from ccert.schemas.messages import SleepJob
from ccert.service.db import make_engine, make_session_factory
from ccert.service.db.models import Job
from ccert.service.db.models import Worker as WorkerRow
from ccert.service.queue import JobQueue
from ccert.service.tokens import create_token
from tests.helpers import free_port, wait_until

REPO = Path(__file__).resolve().parents[2]
SHIPPED_ROUTER = REPO / "deploy" / "zenoh" / "router-site.json5"

pytestmark = [
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed"),
    # mostly processes started and waited for: in the child pytest of a full run (conftest.py)
    pytest.mark.in_child,
]


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("CCERT_")}


def _init(site: Path, deployment: str, port: int, *extra: str) -> None:
    assert (
        main(
            [
                "site",
                "init",
                str(site),
                "--deployment",
                deployment,
                "--host",
                "localhost",
                "--port",
                str(port),
                "--bind",
                "127.0.0.1",
                *extra,
            ]
        )
        == 0
    )


def _users(site: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in (site / "zenoh-users.txt").read_text().split())


def _json(cfg: zenoh.Config, key: str) -> Any:
    return json.loads(cfg.get_json(key))


# --------------------------------------------------------------------------- init, refusals


def test_site_init_writes_the_shipped_router_config_and_private_credentials(tmp_path: Path) -> None:
    site = tmp_path / "site"
    _init(site, "site", 7999)  # deployment `site`: the name in the shipped file
    for name, mode in (
        ("zenoh-users.txt", 0o600),
        ("worker.json5", 0o600),
        ("lab.json5", 0o600),
        ("ccert.json", 0o600),
        ("tls/ca.key", 0o600),
        ("tls/router.key", 0o600),
        ("router.json5", 0o644),
        ("tls/ca.pem", 0o644),
    ):
        assert stat.S_IMODE((site / name).stat().st_mode) == mode, name
    users = _users(site)
    assert sorted(users) == ["coordinator", "lab", "worker"]
    assert len(set(users.values())) == 3 and min(map(len, users.values())) >= 32
    ours = zenoh.Config.from_file(str(site / "router.json5"))
    shipped = zenoh.Config.from_file(str(SHIPPED_ROUTER))
    assert _json(ours, "access_control") == _json(shipped, "access_control")
    assert _json(ours, "scouting") == _json(shipped, "scouting")
    assert _json(ours, "listen/endpoints") == ["tls/127.0.0.1:7999"]
    assert _json(ours, "transport/auth/usrpwd/dictionary_file") == str(site / "zenoh-users.txt")
    worker = zenoh.Config.from_file(str(site / "worker.json5"))
    assert (
        _json(worker, "transport/auth/usrpwd/user"),
        _json(worker, "transport/auth/usrpwd/password"),
    ) == ("worker", users["worker"])
    assert _json(worker, "connect/endpoints") == ["tls/localhost:7999"]
    lab = zenoh.Config.from_file(str(site / "lab.json5"))
    assert (
        _json(lab, "transport/auth/usrpwd/user"),
        _json(lab, "transport/auth/usrpwd/password"),
    ) == ("lab", users["lab"])
    settings = json.loads((site / "ccert.json").read_text())
    assert settings["deployment"] == "site" and settings["workers"] == 0
    # a site is made once
    assert main(["site", "init", str(site), "--deployment", "site"]) == 2
    # the worker side: --site is --config worker.json5 and the site's deployment
    # ... and its own worker token from a file (never the command line)
    with pytest.raises(SchemaError, match="no worker credential"):
        worker_argv(build_parser().parse_args(["worker", "--site", str(site)]))
    (tmp_path / "w.token").write_text("a-worker-token\n")
    args = build_parser().parse_args(
        ["worker", "--site", str(site), "--token-file", str(tmp_path / "w.token")]
    )
    argv = worker_argv(args)
    assert argv[argv.index("--config") + 1] == str(site / "worker.json5")
    assert argv[argv.index("--deployment") + 1] == "site"
    assert argv[argv.index("--token-file") + 1] == str(tmp_path / "w.token")
    assert "a-worker-token" not in " ".join(argv)
    with pytest.raises(SchemaError, match=r"the site .* is deployment 'site'"):
        worker_argv(
            build_parser().parse_args(["worker", "--site", str(site), "--deployment", "other"])
        )


def _refusal(site: Path, db: str, *extra: str) -> str:
    with pytest.raises(SchemaError) as info:
        resolve_settings(
            build_parser().parse_args(
                ["serve", "--site", str(site), *extra] + (["--database-url", db] if db else [])
            )
        )
    return str(info.value)


def test_serve_site_refuses_to_run_open(tmp_path: Path) -> None:
    site = tmp_path / "site"
    _init(site, "lab", free_port())
    db = f"sqlite:///{tmp_path / 'ccert.db'}"
    s = resolve_settings(
        build_parser().parse_args(["serve", "--site", str(site), "--database-url", db])
    )
    assert (s.workers, s.deployment, s.zenoh_config) == (0, "lab", site / "router.json5")
    assert s.zenoh_listen[0].startswith("tls/127.0.0.1:")
    assert "explicit database" in _refusal(site, "")
    assert "excludes --zenoh-connect" in _refusal(site, db, "--zenoh-connect", "tcp/r:1")

    router = site / "router.json5"
    text = router.read_text()
    for old, new, word in (
        ("enabled: true,", "enabled: false,", "access_control enabled"),
        ('"ccert/lab/workers/*"', '"ccert/**"', "outside ccert/lab/"),
        ("multicast: { enabled: false }", "multicast: { enabled: true }", "multicast"),
        (str(site / "tls" / "router.key"), str(site / "tls" / "gone.key"), "listen_private_key"),
        (str(site / "zenoh-users.txt"), str(site / "tls"), "Is a directory"),
    ):
        router.write_text(text.replace(old, new))
        assert word in _refusal(site, db), word
    router.write_text(text)
    os.chmod(site / "worker.json5", 0)
    if os.getuid() != 0:  # root reads any file
        assert "worker_zenoh_config" in _refusal(site, db, "--workers", "1")
    os.chmod(site / "worker.json5", 0o600)

    # as a process: the users file gone → one line, exit 2, no database made
    (site / "zenoh-users.txt").unlink()
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ccert",
            "serve",
            "--site",
            str(site),
            "--database-url",
            db,
            "--upgrade",
            "--http-port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=_env(),
        cwd=tmp_path,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "users file" in lines[0] and "No such file" in lines[0], lines
    assert not (tmp_path / "ccert.db").exists()


# --------------------------------------------------------------------------- a running site


@dataclass
class Running:
    site: Path
    deployment: str
    endpoint: str
    db_url: str
    proc: subprocess.Popen[bytes]
    err: Path
    auditor: str


AUDITOR_RULE = """\
      { id: "auditor-all", permission: "allow", flows: ["ingress", "egress"],
        messages: ["put", "declare_subscriber"], key_exprs: ["ccert/**"] },
"""


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Running]:
    tmp = tmp_path_factory.mktemp("site")
    site, dep, port = tmp / "site", f"lab{os.getpid()}", free_port()
    _init(site, dep, port)
    # the test's listener: an `auditor` user allowed to publish and subscribe everywhere
    auditor = "auditor-pw-" + os.urandom(8).hex()
    with open(site / "zenoh-users.txt", "a") as fh:
        fh.write(f"auditor:{auditor}\n")
    router = site / "router.json5"
    router.write_text(
        router.read_text()
        .replace("    rules: [\n", "    rules: [\n" + AUDITOR_RULE, 1)
        .replace(
            "    subjects: [\n",
            '    subjects: [\n      { id: "auditors", usernames: ["auditor"] },\n',
            1,
        )
        .replace(
            "    policies: [\n",
            '    policies: [\n      { rules: ["auditor-all"], subjects: ["auditors"] },\n',
            1,
        )
    )
    db_url = f"sqlite:///{tmp / 'site.db'}"
    err = tmp / "serve.err"
    with open(err, "wb") as fh:
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert",
                "serve",
                "--site",
                str(site),
                "--database-url",
                db_url,
                "--upgrade",
                "--http-port",
                "0",
            ],
            stdout=subprocess.DEVNULL,
            stderr=fh,
            env=_env(),
            cwd=tmp,
        )
    try:
        wait_until(
            lambda: p.poll() is not None or "client config:" in err.read_text(),
            90,
            "serve --site started",
        )
        assert p.poll() is None, err.read_text()
        yield Running(site, dep, f"tls/localhost:{port}", db_url, p, err, auditor)
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_serve_site_reports_what_is_on(running: Running) -> None:
    text = running.err.read_text()
    assert (
        f"zenoh: router on tls/127.0.0.1:{running.endpoint.rsplit(':', 1)[1]} "
        f"(deployment {running.deployment}), 0 local workers" in text
    )
    assert (
        "user/password authentication and access control on, TLS on, multicast scouting off" in text
    )
    assert re.search(r"^warning: SQLite database .*PostgreSQL", text, re.M), text


def _worker(running: Running, wid: str, config: Path | None, log: Path) -> subprocess.Popen[bytes]:
    where = (
        ["--site", str(running.site)]
        if config is None
        else ["--config", str(config), "--deployment", running.deployment]
    )
    # its own worker token, as `ccert token create --role worker --label WID` makes it
    token = running.site.parent / f"{wid}.token"
    engine = make_engine(running.db_url)
    try:
        made = create_token(make_session_factory(engine), "worker", wid, "test")
    finally:
        engine.dispose()
    token.write_text(f"{made['token']}\n")
    os.chmod(token, 0o600)
    with open(log, "wb") as fh:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert",
                "worker",
                *where,
                "--worker-id",
                wid,
                "--token-file",
                str(token),
                "--idle-max",
                "0.2",
                "-v",
            ],
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=_env(),
            cwd=running.site.parent,
        )


def test_only_the_site_credential_connects_and_completes_a_job(running: Running) -> None:
    tmp = running.site.parent
    text = (running.site / "worker.json5").read_text()
    wrong = tmp / "wrong.json5"
    wrong.write_text(re.sub(r'password: "[^"]+"', 'password: "not-the-password"', text))
    nocred = tmp / "nocred.json5"
    nocred.write_text(re.sub(r"\n\s*auth: \{.*\},\n", "\n", text))
    assert "usrpwd" not in nocred.read_text()
    procs = {
        "site-good": _worker(running, "site-good", None, tmp / "good.log"),
        "site-wrong": _worker(running, "site-wrong", wrong, tmp / "wrong.log"),
        "site-nocred": _worker(running, "site-nocred", nocred, tmp / "nocred.log"),
    }
    engine = make_engine(running.db_url)
    try:
        sessions = make_session_factory(engine)
        queue = JobQueue(sessions)
        jid = queue.enqueue("sleep", SleepJob(seconds=1.0).model_dump(mode="json"))
        wait_until(
            lambda: queue.get(jid).status == "done",
            60,
            f"the site worker's job:\n{(tmp / 'good.log').read_text()}",
        )
        job = queue.get(jid)
        assert (job.lease_owner, job.result) == ("site-good", {"kind": "sleep", "seconds": 1.0})
        # the others keep retrying (each attempt fails after connect/timeout_ms)
        for wid in ("site-wrong", "site-nocred"):
            wait_until(
                lambda w=wid: (
                    (tmp / f"{w[5:]}.log").read_text().count("no router reachable yet") >= 3
                ),
                30,
                f"{wid} retrying",
            )
            assert procs[wid].poll() is None
        with sessions() as s:
            assert [w.id for w in s.scalars(select(WorkerRow))] == ["site-good"]
            assert set(s.scalars(select(Job.lease_owner))) == {"site-good"}
    finally:
        engine.dispose()
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
    assert procs["site-good"].returncode == 0


def _session(running: Running, user: str, password: str) -> zenoh.Session:
    cfg = zenoh.Config.from_file(str(running.site / "worker.json5"))
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(cfg)


def _samples(handler: Any) -> list[tuple[str, bytes]]:
    out = []
    while (x := handler.try_recv()) is not None:
        out.append((str(x.key_expr), x.payload.to_bytes()))
    return out


def test_the_worker_credential_cannot_publish_outside_its_worker_keys(running: Running) -> None:
    dep, users = running.deployment, _users(running.site)
    fifo = zenoh.handlers.FifoChannel
    sessions = [
        _session(running, "worker", users["worker"]),
        _session(running, "coordinator", users["coordinator"]),
        _session(running, "coordinator", users["coordinator"]),
        _session(running, "auditor", running.auditor),
        _session(running, "auditor", running.auditor),
    ]
    w, c1, c2, a1, a2 = sessions
    try:
        team = f"ccert/{dep}/team/campaigns"
        coord_sub = c1.declare_subscriber(f"ccert/{dep}/**", fifo(64))
        audit_sub = a1.declare_subscriber("ccert/**", fifo(64))
        coord_got: list[tuple[str, bytes]] = []
        audit_got: list[tuple[str, bytes]] = []

        def received() -> tuple[set[tuple[str, bytes]], set[tuple[str, bytes]]]:
            coord_got.extend(_samples(coord_sub.handler))
            audit_got.extend(_samples(audit_sub.handler))
            return set(coord_got), set(audit_got)

        # controls first, repeated until they arrive (the subscriptions are then in place)
        def control() -> bool:
            c2.put(team, b"control")
            a2.put("ccert/other/claim", b"control")
            time.sleep(0.05)
            coord, audit = received()
            return (team, b"control") in coord and {
                (team, b"control"),
                ("ccert/other/claim", b"control"),
            } <= audit

        wait_until(control, 10, "the controls at both subscribers")

        forged = [
            team,
            f"ccert/{dep}/claim",
            f"ccert/{dep}/result",
            f"ccert/{dep}/workers/x",
            "ccert/other/claim",
            "ccert/other/team/campaigns",
            "ccert/default/claim",
        ]
        for key in forged:
            w.put(key, b"forged")
        evil = w.declare_queryable(f"ccert/{dep}/team/serve", fifo(16), complete=True)
        time.sleep(0.5)  # a put or declaration propagates in ~1 ms
        assert list(c1.get(f"ccert/{dep}/team/serve", payload=b"?", timeout=2.0)) == []
        assert evil.handler.try_recv() is None
        # controls again, sent after the forged puts: these arrive, the worker's did not
        c2.put(team, b"control-2")
        a2.put("ccert/other/team/campaigns", b"control-2")
        wait_until(
            lambda: (
                (team, b"control-2") in received()[0]
                and {(team, b"control-2"), ("ccert/other/team/campaigns", b"control-2")}
                <= received()[1]
            ),
            10,
            "the second controls",
        )
        time.sleep(0.2)
        coord, audit = received()
        assert {p for _k, p in coord} == {b"control", b"control-2"}, coord
        assert {p for _k, p in audit} == {b"control", b"control-2"}, audit
        evil.undeclare()
    finally:
        for s in sessions:
            s.close()
