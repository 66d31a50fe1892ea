"""Live tests against ``ccert serve``: the coordinator in its own process, and whole
campaigns run test by test in the live flow or the batch flow.

* :class:`Served`: ``python -m ccert serve`` (SQLite, the embedded router with its
  credentials, one worker process), restartable on the same data directory and ports.
* :func:`run_flow`: a campaign created and run to the end through the API.  Each test is
  the controller ``GET /next`` proposes, run on the simulated rig with the same design,
  noise and seed in both flows:
  - ``live``: ``ccert lab run --speed S`` streams it, and stops where the coordinator says;
  - ``batch``: the whole planned record is simulated and uploaded (``POST …/tests``), as a
    lab without live tests does.
  The next proposal waits for the test's estimate.  What the flows record is compared by
  tests/service/test_live_campaigns.py and benchmarks/bench_live_campaigns.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np

from ccert.schemas.documents import load_system, parse_campaign
from ccert.schemas.excitation_design import design_to_model
from ccert.schemas.lti import from_state_space
from ccert.schemas.record_io import make_record, save_design
from ccert.schemas.record_meta import RecordMeta
from ccert.schemas.record_upload import make_upload
from ccert.service.db import make_engine, make_session_factory
from ccert.workers.excitation import ExcitationDesign
from ccert.workers.margin import b_margin
from ccert.workers.rig import simulate
from tests.helpers import free_port, wait_until

API = "/api/v1"


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1"}


class Served:
    """``ccert serve`` in its own process, restartable on the same data directory and ports."""

    def __init__(self, root: Path, deployment: str = "live") -> None:
        self.root = root
        self.deployment = deployment
        self.data = root / "data"
        self.http_port, self.zenoh_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self) -> None:
        self.starts += 1
        log = open(self.root / f"serve-{self.starts}.log", "wb")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert",
                "serve",
                "--data-dir",
                str(self.data),
                "--host",
                "127.0.0.1",
                "--http-port",
                str(self.http_port),
                "--zenoh-port",
                str(self.zenoh_port),
                "--workers",
                "1",
                "--deployment",
                self.deployment,
            ],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=child_env(),
            cwd=self.root,
        )
        log.close()

        def healthy() -> bool:
            assert self.proc is not None and self.proc.poll() is None, self.log()
            try:
                return httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(healthy, 60, "ccert serve")

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def log(self) -> str:
        return "\n".join(
            p.read_text(errors="replace")[-3000:] for p in sorted(self.root.glob("serve-*.log"))
        )

    @property
    def token(self) -> str:
        return str(json.loads((self.data / "client.json").read_text())["token"])

    def client(self) -> httpx.Client:
        return httpx.Client(
            base_url=self.url + API,
            headers={"Authorization": f"Bearer {self.token}"},
            timeout=60,
        )

    def sessions(self) -> Any:
        return make_session_factory(make_engine(f"sqlite:///{self.data / 'ccert.db'}"))


@dataclass
class FlowTest:
    """One test of a flow: what was proposed, recorded and stopped."""

    controller: str
    test_id: str | None
    planned: int  # the design's recorded samples (every experiment)
    recorded: int  # the samples the lab ran (live: until the stop) = what it streamed
    kept: int  # the samples in the stored record (whole periods, cut at the stop)
    stop: dict[str, Any] | None
    b_lower: float | None
    b_upper: float | None


@dataclass
class FlowResult:
    """A campaign run to the end in one flow."""

    mode: str
    campaign_id: int
    tests: list[FlowTest] = field(default_factory=list)
    decisions: dict[str, str | None] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def recorded(self) -> int:
        return sum(t.recorded for t in self.tests)

    @property
    def planned(self) -> int:
        return sum(t.planned for t in self.tests)


def lab_files(root: Path, design: ExcitationDesign, plant_outputs: int) -> Path:
    """The design file the labs of both flows use."""
    path = root / "flow-design.json"
    save_design(design_to_model(design, plant_outputs=plant_outputs), path)
    return path


def run_flow(
    srv: Served,
    spec: dict[str, Any],
    *,
    truth: Path,
    design: ExcitationDesign,
    priors: dict[str, Any],
    noise: float,
    mode: Literal["live", "batch"],
    speed: float = 50.0,
    seed: int = 1,
    max_tests: int = 80,
    timeout: float = 600.0,
) -> FlowResult:
    """Run campaign ``spec`` to the end in the live or the batch flow (module docstring).

    Test k uses the rig seed ``seed + k``.  Raises AssertionError when a request fails or
    the campaign is not done after ``max_tests`` tests."""
    root = srv.root / f"flow-{mode}-{time.monotonic_ns()}"
    root.mkdir()
    camp = parse_campaign(spec, "campaign")
    ctrls = {e.id: e.system.to_state_space() for e in camp.controller_set().controllers}
    P = load_system(truth)
    p = P.n_outputs
    d_path = lab_files(root, design, p)
    (root / "priors.json").write_text(json.dumps(priors))
    (root / "token.txt").write_text(srv.token)
    t0 = time.perf_counter()
    with srv.client() as c:
        r = c.post("/campaigns", json=spec)
        assert r.status_code == 201, r.text
        cid = int(r.json()["id"])
        out = FlowResult(mode, cid)
        wait_until(
            lambda: c.get(f"/campaigns/{cid}").json()["status"] == "ready", 600, "precompute"
        )
        for k in range(1, max_tests + 1):
            nxt = c.get(f"/campaigns/{cid}/next").json()
            if nxt["done"]:
                break
            name = str(nxt["controller"])
            if mode == "live":
                test = _live_test(
                    srv,
                    root,
                    cid,
                    k,
                    name,
                    ctrls[name],
                    d_path,
                    truth,
                    noise,
                    seed + k,
                    speed,
                    timeout,
                )
            else:
                test = _batch_test(c, cid, name, ctrls[name], P, design, priors, noise, seed + k)
            assert test.test_id is not None, f"test {k} of {name}: no record ({test.stop})"
            est = _estimated(c, cid, test.test_id)
            test.b_lower, test.b_upper = est.get("b_lower"), est.get("b_upper")
            out.tests.append(test)
        else:
            raise AssertionError(f"campaign {cid} ({mode}) not done after {max_tests} tests")
        dec = c.get(f"/campaigns/{cid}/decisions").json()
        out.decisions = {x["controller"]: x["outcome"] for x in dec["controllers"]}
    out.seconds = time.perf_counter() - t0
    return out


def _estimated(c: httpx.Client, cid: int, test_id: str) -> dict[str, Any]:
    def got() -> dict[str, Any] | None:
        t = c.get(f"/campaigns/{cid}/tests/{test_id}").json()
        return t if t["status"] != "estimating" else None

    t: dict[str, Any] = wait_until(got, 300, f"the estimate of {test_id}")
    assert t["status"] == "done", t
    return t


def _live_test(
    srv: Served,
    root: Path,
    cid: int,
    k: int,
    name: str,
    C: Any,
    design: Path,
    truth: Path,
    noise: float,
    seed: int,
    speed: float,
    timeout: float,
) -> FlowTest:
    cfile = root / f"C{k}.json"
    cfile.write_text(json.dumps(from_state_space(C).model_dump(mode="json")))
    argv = [
        sys.executable, "-m", "ccert", "lab", "run", str(cid),
        "--controller", name,
        "--design", str(design),
        "--simulate-plant", str(truth),
        "--controller-system", str(cfile),
        "--priors", str(root / "priors.json"),
        "--config", str(srv.data / "zenoh" / "lab.json5"),
        "--deployment", srv.deployment,
        "--token-file", str(root / "token.txt"),
        "--noise", repr(noise),
        "--seed", str(seed),
        "--speed", repr(speed),
        "--stream-id", f"flow-{cid}-{k}",
        "--json",
    ]  # fmt: skip
    proc = subprocess.run(
        argv, capture_output=True, text=True, cwd=root, timeout=timeout, env=child_env()
    )
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    test = r.get("test") or {}
    return FlowTest(
        name,
        test.get("test_id"),
        int(r["planned_samples"]),
        int(r["stored_samples"]),
        int(test.get("samples", 0)),
        r.get("stop"),
        None,
        None,
    )


def _batch_test(
    c: httpx.Client,
    cid: int,
    name: str,
    C: Any,
    P: Any,
    design: ExcitationDesign,
    priors: dict[str, Any],
    noise: float,
    seed: int,
) -> FlowTest:
    """The whole planned record, simulated as ``ccert lab run`` simulates it, uploaded."""
    out = simulate(
        P,
        C,
        design,
        rng=np.random.default_rng(seed),
        noise=noise,
        noise_kind="uniform",
        u_bar=max(design.u_max),
    )
    p = P.n_outputs
    meta = RecordMeta(
        dt=float(design.dt),
        controller_id=name,
        output_names=[f"y{i + 1}" for i in range(p)],
        input_names=[f"u{i + 1}" for i in range(P.n_inputs)],
        injected_names=list(design.channel_names),
        design=design_to_model(design, plant_outputs=p),
        notes=f"batch test on the simulated rig: noise uniform {noise:g}, seed {seed}",
    )
    rec = make_record(meta, out.injected, out.measured[:, :, :p], out.measured[:, :, p:])
    r = c.post(
        f"/campaigns/{cid}/tests", json=make_upload(rec.meta, rec.injected, rec.y, rec.u, priors)
    )
    assert r.status_code in (201, 202), r.text
    n = design.n_experiments * design.n_record
    return FlowTest(name, str(r.json()["test_id"]), n, n, n, None, None, None)


def unsound(result: FlowResult, spec: dict[str, Any], truth: Path) -> list[str]:
    """The decisions the truth contradicts: certified with b(P, C) < α, or rejected with
    b(P, C) ≥ α (exact margins of the truth loops)."""
    camp = parse_campaign(spec, "campaign")
    assert camp.scaling == "none", "unsound(): scaled campaigns need W_i, W_o"
    P = load_system(truth)
    bad = []
    for e in camp.controller_set().controllers:
        got = result.decisions.get(e.id)
        if got not in ("certified", "rejected"):
            continue
        b = b_margin(P, e.system.to_state_space()).b
        if (got == "certified") != (b >= camp.alpha):
            bad.append(f"{e.id}: {got} with b(P, C) = {b:.4g} (α = {camp.alpha:g})")
    return bad
