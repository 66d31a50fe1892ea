"""``ccert campaign …`` and ``ccert token create``, run as subprocesses against real servers.

The headline (issue 6): Park's SISO campaign at α = 0.3 driven only through the CLI against
a real ``python -m ccert serve`` with two Zenoh worker processes, on SQLite and on
PostgreSQL: the token comes from ``ccert token create`` on the same database, the lab is
simulated here (``TruthLab``) and every test result travels as a file through ``ccert
campaign upload``; the decisions must equal the offline ``run_campaign``'s and ``ccert
verify`` must accept the downloaded certificate.  The token, the campaign's creation, the
first test and the verification run as subprocesses, the other commands through
``ccert.cli.main`` in this process.  The error paths run against an in-process server: one line on stderr,
the documented exit code, nothing stored.
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from sqlalchemy import inspect as sa_inspect
from sqlalchemy import select

from ccert import cmd_token
from ccert.client import Client
from ccert.schemas.api import ROLES
from ccert.service.db import ApiToken, AuditLog, hash_token, make_engine, make_session_factory
from ccert.service.db.session import current_revision
from ccert.service.settings import Settings
from tests.conftest import EXAMPLES
from tests.helpers import (
    ADMIN,
    Live,
    ParkLab,
    free_port,
    migrated_url,
    park_spec,
    row_counts,
    start_server,
)

LOCAL = {"local-1", "local-2"}


def clean_env(tmp: Path, **extra: str) -> dict[str, str]:
    """This environment without any ccert setting, and a HOME with no client config."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("CCERT_") and k != "XDG_CONFIG_HOME"
    }
    env["HOME"] = str(tmp)
    env.update(extra)
    return env


def ccert(
    env: dict[str, str], *args: str, code: int = 0, usage: bool = False, timeout: float = 180
) -> subprocess.CompletedProcess[str]:
    """Run ``python -m ccert ARGS``; expect exit ``code`` and, on failure, one line on
    stderr (``usage``: argparse's usage lines and its one error line)."""
    p = subprocess.run(
        [sys.executable, "-m", "ccert", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )
    assert p.returncode == code, (args, p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr
    if code and usage:
        assert p.stderr.startswith("usage: ccert "), p.stderr
    elif code:
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("ccert: error: "), p.stderr
    return p


def as_json(p: subprocess.CompletedProcess[str]) -> Any:
    return json.loads(p.stdout)


# --------------------------------------------------------------------------- a real serve


class Served:
    """``python -m ccert serve`` with Zenoh workers, as a subprocess (killed at the end)."""

    def __init__(self, url: str, tmp: Path, name: str) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tmp / "serve.log"
        with self.log.open("w") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "ccert",
                    "serve",
                    "--db",
                    url,
                    "--upgrade",
                    "--port",
                    str(self.port),
                    "--zenoh-listen",
                    f"tcp/127.0.0.1:{free_port()}",
                    "--workers",
                    "2",
                    "--deployment",
                    f"cli{os.getpid()}{name}",
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=clean_env(tmp),
                cwd=tmp,
                start_new_session=True,
            )

    def wait_up(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(
                    f"ccert serve exited {self.proc.returncode}: {self.log.read_text()[-3000:]}"
                )
            try:
                if httpx.get(self.base + "/healthz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        pytest.fail(f"ccert serve did not answer: {self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)  # its own session: serve + workers
                self.proc.wait(timeout=10)


# the whole campaign through the CLI, on both databases, in the slow suite (half a minute
# each); the default suite drives the same client through tests/service/test_api.py
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_park_siso_campaign_through_the_cli_only(
    backend: str,
    tmp_path: Path,
    request: pytest.FixtureRequest,
    park_offline: dict[str, Any],
    cli: Cli,
) -> None:
    """The console script (``python -m ccert``, a subprocess) for ``token create``,
    ``campaign create``, the first test's ``next`` and ``upload`` and the final ``verify``;
    every other command through ``ccert.cli.main`` in this process (the same code and
    environment), not paying a start-up per command."""
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'coordinator.db'}"
    else:
        url = request.getfixturevalue("pg_server").create()
    env = clean_env(tmp_path)
    ref = park_offline  # run_campaign's summary
    served = Served(url, tmp_path, backend)
    try:
        served.wait_up()
        token = ccert(
            env, "token", "create", "--role", "team", "--label", "cli-test", "--database-url", url
        ).stdout.strip()
        (tmp_path / "client.json").write_text(json.dumps({"url": served.base, "token": token}))
        env["CCERT_CONFIG"] = str(tmp_path / "client.json")
        cli.env.setenv("CCERT_CONFIG", env["CCERT_CONFIG"])

        def here(*args: str) -> str:
            return cli.run(*args)[0]

        (tmp_path / "campaign.yaml").write_text(yaml.safe_dump(park_spec()))
        created = as_json(
            ccert(env, "campaign", "create", str(tmp_path / "campaign.yaml"), "--json")
        )
        cid = created["id"]
        assert created["controllers"] == 73 and created["status"] == "precomputing"
        st = json.loads(here("campaign", "wait", str(cid), "--timeout", "120", "--json"))
        assert st["status"] == "ready", st
        lab = ParkLab()
        lab.ready(st)
        result = tmp_path / "result.json"
        tested: list[str] = []

        def run(k: int, *args: str) -> str:
            return ccert(env, *args).stdout if k == 1 else here(*args)

        for k in range(1, 40):
            nxt = json.loads(run(k, "campaign", "next", str(cid), "--json"))
            if nxt["done"]:
                break
            name = nxt["controller"]
            result.write_text(json.dumps(lab.body(k, name)))
            up = run(
                k, "campaign", "upload", str(cid), str(result), "--idempotency-key", f"cli-{k}"
            )
            assert up.startswith(f"recorded T{k}:{name} "), up
            tested.append(name)
        else:
            pytest.fail("campaign not done after 39 tests")
        # the last upload again, same key: recorded once
        again = here(
            "campaign",
            "upload",
            str(cid),
            str(result),
            "--idempotency-key",
            f"cli-{len(tested)}",
        )
        assert again.startswith(f"already recorded as T{len(tested)}:{tested[-1]} "), again
        assert tested == ref["tested"]
        st = json.loads(here("campaign", "status", str(cid), "--json"))
        assert st["status"] == "done" and st["counts"]["tests"] == len(tested)
        dec = json.loads(here("campaign", "controllers", str(cid), "--json"))
        by = {
            s: sorted(c["controller"] for c in dec["controllers"] if c["outcome"] == s)
            for s in ("certified", "rejected")
        }
        assert by["certified"] == sorted(ref["certified"])
        assert by["rejected"] == sorted(ref["rejected"])
        # the same decisions as CSV, one row per controller
        rows = list(csv.DictReader(io.StringIO(here("campaign", "controllers", str(cid), "--csv"))))
        assert [r["controller"] for r in rows] == [c["controller"] for c in dec["controllers"]]
        assert (
            sorted(r["controller"] for r in rows if r["outcome"] == "certified") == by["certified"]
        )
        with Client(served.base, token) as c:  # the filter, on a decided campaign
            only = c.controllers(cid, "rejected")
        assert sorted(x.controller for x in only.controllers) == by["rejected"]
        # the precomputation ran on a Zenoh worker, as the job list and worker list say
        jobs = json.loads(
            here("campaign", "jobs", str(cid), "--kind", "campaign.precompute", "--json")
        )
        (pre,) = jobs["jobs"]
        assert pre["status"] == "done" and pre["lease_owner"] in LOCAL
        workers = {w["id"]: w for w in json.loads(here("campaign", "workers", "--json"))["workers"]}
        assert workers[pre["lease_owner"]]["jobs_done"] >= 1
        cert = tmp_path / "cert.json"
        out = here("campaign", "certificate", str(cid), "--out", str(cert))
        assert out.startswith(f"certificate of campaign {cid} written to "), out
        v = ccert(env, "verify", str(cert))
        assert v.stdout.startswith("certificate verified"), v.stdout
    finally:
        served.stop()
    assert served.proc.returncode is not None


# --------------------------------------------------------------------------- error paths
# In-process (``ccert.cli.main``, the same code as the console script) where only the exit
# code and the messages matter: a subprocess per case would cost its start-up each time.


class Cli:
    """``ccert ARGS`` in this process, with a clean environment (no ccert settings, an empty
    HOME); ``run`` checks the exit code and that a failure is one line on stderr."""

    def __init__(
        self, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], home: Path
    ) -> None:
        for k in list(os.environ):
            if k.startswith("CCERT_") or k == "XDG_CONFIG_HOME":
                monkeypatch.delenv(k)
        monkeypatch.setenv("HOME", str(home))
        self.env, self.capsys = monkeypatch, capsys

    def run(self, *args: str, code: int = 0) -> tuple[str, str]:
        from ccert.cli import main

        self.capsys.readouterr()
        try:
            got = main(list(args))
        except SystemExit as exc:  # argparse
            got = int(exc.code or 0)
        out, err = self.capsys.readouterr()
        assert got == code, (args, got, out[-2000:], err[-2000:])
        assert "Traceback" not in err, err
        if code and not err.startswith("usage: ccert "):
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("ccert: error: "), err
        return out, err


@pytest.fixture
def cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> Cli:
    return Cli(monkeypatch, capsys, tmp_path)


@pytest.fixture(scope="module")
def light(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Live, Path]]:
    """An in-process server on SQLite without an executor (campaigns stay precomputing)."""
    tmp = tmp_path_factory.mktemp("cli-light")
    url = migrated_url("sqlite", tmp, None)  # tmp/ccert.db, so --data-dir tmp finds it
    live = start_server(Settings(database_url=url, admin_token=ADMIN, embedded=False))
    assert live.server.started, "server did not start"
    yield live, tmp
    live.stop()


def test_token_create_prints_only_the_token(
    light: tuple[Live, Path], tmp_path: Path, cli: Cli
) -> None:
    live, data_dir = light
    p = ccert(
        clean_env(tmp_path),
        "token",
        "create",
        "--role",
        "worker",
        "--label",
        "rig 7",
        "--data-dir",
        str(data_dir),
    )
    token = p.stdout.removesuffix("\n")
    assert p.stdout == token + "\n" and p.stderr == ""
    assert len(token) >= 40 and token.isascii() and " " not in token
    engine = make_engine(live.db_url)
    with make_session_factory(engine)() as s:
        row = s.scalars(select(ApiToken).where(ApiToken.token_hash == hash_token(token))).one()
        assert (row.role, row.label) == ("worker", "rig 7")
        actor = s.scalars(
            select(AuditLog.actor).where(
                AuditLog.action == "token.create", AuditLog.entity_id == str(row.id)
            )
        ).one()
    engine.dispose()
    assert actor.startswith("cli:")
    assert cmd_token.ROLES == ROLES
    # the token works against the server on that database, with its role
    with live.client(token) as c:
        assert c.get("/workers").status_code == 200
        assert c.post("/campaigns", json=park_spec()).status_code == 403
    out, _ = cli.run("token", "create", "--role", "admin", "--json", "--database-url", live.db_url)
    j = json.loads(out)
    assert j["role"] == "admin" and j["label"] is None and len(j["token"]) >= 40


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_token_create_refuses_an_unmigrated_database(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest, cli: Cli
) -> None:
    if backend == "sqlite":
        empty = tmp_path / "data"
        empty.mkdir()
        _, err = cli.run("token", "create", "--role", "team", "--data-dir", str(empty), code=2)
        assert "no database at" in err and "ccert db upgrade" in err
        assert list(empty.iterdir()) == []  # no empty database file left behind
        url = f"sqlite:///{tmp_path / 'empty.db'}"
        make_engine(url).connect().close()  # an existing file with no schema
    else:
        url = request.getfixturevalue("pg_server").create()
    _, err = cli.run("token", "create", "--role", "team", "--database-url", url, code=2)
    assert "is empty (no migrations applied)" in err and "ccert db upgrade" in err
    engine = make_engine(url)
    assert current_revision(engine) is None and sa_inspect(engine).get_table_names() == []
    engine.dispose()
    _, err = cli.run("token", "create", "--role", "root", "--database-url", url, code=2)
    assert "invalid choice: 'root'" in err
    _, err = cli.run(
        "token", "create", "--role", "team", "--label", "x" * 201, "--database-url", url, code=2
    )
    assert "--label" in err


def test_client_configuration_and_unreachable_server(tmp_path: Path, cli: Cli) -> None:
    _, err = cli.run("campaign", "list", code=2)
    assert "no coordinator URL" in err and "client.json" in err
    cfg = tmp_path / ".config" / "ccert" / "client.json"  # the default place, under HOME
    cfg.parent.mkdir(parents=True)
    cfg.write_text('{"url": "http://127.0.0.1:1"')
    _, err = cli.run("campaign", "list", code=2)
    assert str(cfg) in err and "invalid JSON" in err
    cfg.write_text(json.dumps({"url": f"http://127.0.0.1:{free_port()}"}))
    _, err = cli.run("campaign", "list", code=2)
    assert "no API token" in err and "ccert token create" in err
    cfg.write_text(json.dumps({"url": f"http://127.0.0.1:{free_port()}", "token": "t"}))
    # nobody listens there: exit 5, also from the console script
    p = ccert(clean_env(tmp_path), "campaign", "list", code=5)
    assert "cannot reach the coordinator at http://127.0.0.1:" in p.stderr
    cli.env.setenv("CCERT_CONFIG", str(tmp_path / "missing.json"))
    _, err = cli.run("campaign", "list", code=2)
    assert "missing.json: cannot read the client config" in err
    _, err = cli.run("campaign", "status", "1", "--url", "127.0.0.1:8000", "--token", "t", code=2)
    assert "must start with http://" in err


def test_refused_requests_exit_2_and_store_nothing(
    light: tuple[Live, Path], tmp_path: Path, cli: Cli
) -> None:
    live, _ = light
    with live.client(ADMIN) as c:
        team = c.post("/tokens", json={"role": "team"}).json()["token"]
        cid = c.post("/campaigns", json=park_spec()).json()["id"]
    # the environment names the server; flags override it
    cli.env.setenv("CCERT_URL", live.base)
    cli.env.setenv("CCERT_TOKEN", team)
    before = row_counts(live.db_url)
    _, err = cli.run("campaign", "list", "--token", "not-a-token", code=2)
    assert "HTTP 401: unknown token" in err
    _, err = cli.run("campaign", "status", "999999", code=2)
    assert "HTTP 404: campaign 999999 does not exist" in err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**park_spec(), "alpha": 1.5}))
    _, err = cli.run("campaign", "create", str(bad), code=2)
    assert f"{bad}: alpha: alpha must be in [0, 1), got 1.5" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant: [1, 2")
    _, err = cli.run("campaign", "create", str(bad), code=2)
    assert "invalid YAML" in err
    nan = tmp_path / "result.yaml"
    nan.write_text("controller_id: x\nb_lower: .nan\nb_upper: 0.2\nkind: exact\nstable: true\n")
    _, err = cli.run("campaign", "upload", str(cid), str(nan), code=2)
    assert "result.yaml: b_lower: non-finite number nan" in err
    result = tmp_path / "result.json"
    result.write_text('{"controller_id": "x", ')
    _, err = cli.run("campaign", "upload", str(cid), str(result), code=2)
    assert "result.json: invalid JSON" in err
    result.write_text(
        json.dumps(
            {"controller_id": "x", "b_lower": 0.5, "b_upper": 0.1, "kind": "exact", "stable": True}
        )
    )
    _, err = cli.run("campaign", "upload", str(cid), str(result), code=2)
    assert "HTTP 422" in err and "exceeds b_upper" in err
    _, err = cli.run("campaign", "next", str(cid), code=2)
    assert "HTTP 409" in err and "still precomputing" in err
    _, err = cli.run("campaign", "jobs", "--limit", "0", code=2)
    assert "--limit" in err
    _, err = cli.run("campaign", "controllers", str(cid), "--status", "maybe", code=2)
    assert "invalid choice: 'maybe'" in err
    _, err = cli.run("campaign", "wait", str(cid), "--timeout", "0.5", code=6)
    assert f"campaign {cid} still precomputing after 0.5 s" in err
    assert row_counts(live.db_url) == before
    # and the reads that work, in human form and as JSON
    out, _ = cli.run("campaign", "status", str(cid))
    assert out.startswith(f"campaign {cid} ") and "precomputing" in out
    out, _ = cli.run("campaign", "jobs", str(cid), "--url", live.base)
    assert out.splitlines()[0] == "1 queued, 0 running, 0 done, 0 failed"
    assert "campaign.precompute" in out
    out, _ = cli.run("campaign", "controllers", str(cid), "--status", "undecided", "--json")
    assert len(json.loads(out)["controllers"]) == 73
    out, _ = cli.run("campaign", "list", "--json")
    assert cid in [c["id"] for c in json.loads(out)["campaigns"]]
    out, _ = cli.run("campaign", "list")
    assert any(line.split()[:2] == [str(cid), "precomputing"] for line in out.splitlines())


# --------------------------------------------------------------------------- k-cells


@pytest.mark.in_child  # waits on processes: overlaps the main run
def test_a_kcell_campaign_through_ccert_serve_gives_the_cells_of_ccert_certify(
    tmp_path: Path, cli: Cli
) -> None:
    """A kcell-campaign/1 file through a real ``ccert serve``: created with its simulated
    truth, run by a Zenoh worker process, its cells equal ``ccert certify``'s on the same
    file, and its certificate verifies under the site key."""
    url = f"sqlite:///{tmp_path / 'coordinator.db'}"
    doc = yaml.safe_load((EXAMPLES / "park_infinite.yaml").read_text())
    doc["kcell"].update(box=[[-0.5, 0.5], [-0.25, 0.75]], max_tests=6)  # partly certified
    box = tmp_path / "box.yaml"
    box.write_text(yaml.safe_dump(doc, allow_unicode=True))
    truth = str(EXAMPLES / "park_siso_plant_true.json")
    env = clean_env(tmp_path)
    served = Served(url, tmp_path, "kcell")
    try:
        served.wait_up()
        token = ccert(
            env, "token", "create", "--role", "team", "--label", "kcell", "--database-url", url
        ).stdout.strip()
        (tmp_path / "client.json").write_text(json.dumps({"url": served.base, "token": token}))
        cli.env.setenv("CCERT_CONFIG", str(tmp_path / "client.json"))
        # without a truth the file is refused before any call
        err = cli.run("campaign", "create", str(box), code=2)[1]
        assert "give --simulate-truth P.json" in err, err
        created = json.loads(
            cli.run("campaign", "create", str(box), "--simulate-truth", truth, "--json")[0]
        )
        cid = str(created["id"])
        st = json.loads(
            cli.run("campaign", "wait", cid, "--until", "done", "--timeout", "180", "--json")[0]
        )
        assert st["status"] == "done", st
        # the run was a Zenoh worker's, not the coordinator's
        assert any("campaign.kcell" in kinds for kinds in st["completed_by"].values())
        assert set(st["completed_by"]) <= LOCAL, st["completed_by"]
        plain = cli.run("campaign", "status", cid)[0]
        assert "k-cells (chained cover)" in plain and "of the box certified" in plain
        served_csv = cli.run("campaign", "cells", cid, "--csv")[0].splitlines()
        assert served_csv[0] == "rho1,rho2,half_side,status,by_test,via"
        cells = cli.run("campaign", "cells", cid)[0]
        assert "% of the box certified" in cells
        # the same file through ccert certify: the same cells, in the same order
        direct = tmp_path / "direct.csv"
        out = json.loads(
            cli.run("certify", str(box), "--simulate-truth", truth, "--csv", str(direct), "--json")[
                0
            ]
        )
        assert [r.rsplit(",", 1)[0] for r in served_csv] == direct.read_text().splitlines()
        assert 0 < out["certified_fraction"] < 1
        assert f"{100 * out['certified_fraction']:.1f}% of the box certified" in cells
        # the certificate, signed with the site key, verifies by recomputation
        cert = tmp_path / "kcell-cert.json"
        cli.run("campaign", "certificate", cid, "--out", str(cert))
        pub = cli.run("site", "key", "--data-dir", str(tmp_path / "ccert-data"))[0].strip()
        verified = cli.run("verify", str(cert), "--key", pub)[0]
        assert "verified" in verified and "signed" in verified, verified
        # the finite endpoints say what a k-cell campaign is
        err = cli.run("campaign", "next", cid, code=2)[1]
        assert f"campaign {cid} is a k-cell campaign" in err, err
    finally:
        served.stop()


def test_campaign_create_in_a_named_project_is_for_admin_tokens(
    light: tuple[Live, Path], tmp_path: Path, cli: Cli
) -> None:
    live, _ = light
    with live.client(ADMIN) as c:
        assert c.post("/projects", json={"name": "lab-b"}).status_code == 201
        team = c.post("/tokens", json={"role": "team"}).json()["token"]
    cli.env.setenv("CCERT_URL", live.base)
    spec = tmp_path / "spec.json"
    # without the ρ2 = 0 controllers: the in-process server's realization notes (pole-zero
    # cancellations) would reach this process's stderr
    doc = park_spec()
    doc["controllers"] = [c for c in doc["controllers"] if c["system"]["den"][1] != 0]
    spec.write_text(json.dumps(doc))
    out, _ = cli.run("campaign", "create", str(spec), "--project", "lab-b", "--token", ADMIN)
    assert " created in project 'lab-b': " in out
    cid = int(out.split()[1])
    with live.client(ADMIN) as c:
        listed = {x["id"]: x["project"] for x in c.get("/campaigns").json()}
    assert listed[cid] == "lab-b"
    before = row_counts(live.db_url)
    _, err = cli.run("campaign", "create", str(spec), "--project", "lab-b", "--token", team, code=2)
    assert "HTTP 422" in err and "only an admin token may name one" in err
    _, err = cli.run("campaign", "create", str(spec), "--project", "nope", "--token", ADMIN, code=2)
    assert "nope" in err
    assert row_counts(live.db_url) == before
