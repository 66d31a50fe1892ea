"""Park's SISO campaign (α = 0.3) played through the coordinator's HTTP API with the simulated
truth (``TruthLab``), as the ``finished`` fixture of tests/service/test_api.py does — from the
coordinator namespace, through :class:`tests.fault.cluster.Serve`."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import numpy as np

from ccert.client import upload_body
from ccert.schemas.documents import load_campaign, load_system
from ccert.service.offline import TruthLab
from ccert.workers.margin import scale_controller, scale_plant
from tests.conftest import EXAMPLES

from .cluster import Serve

ALPHA = 0.3


def park_spec() -> dict[str, Any]:
    spec: dict[str, Any] = json.loads((EXAMPLES / "park_siso_campaign.json").read_text())
    spec["alpha"] = ALPHA
    return spec


class Lab:
    """Creates the campaign; ``ready`` waits for the precompute; ``step`` runs one test."""

    def __init__(self, srv: Serve) -> None:
        self.srv = srv
        self.truth_doc = json.loads((EXAMPLES / "park_siso_plant_true.json").read_text())
        self.truth = load_system(EXAMPLES / "park_siso_plant_true.json")
        campaign = load_campaign(EXAMPLES / "park_siso_campaign.json")
        self.ctrls = {
            e.id: e.system.to_state_space() for e in campaign.controller_set().controllers
        }
        r = srv.post("/campaigns", json=park_spec())
        assert r.status_code == 201, r.text
        self.cid = int(r.json()["id"])
        self.lab: TruthLab | None = None
        # (body, reply) of every upload acknowledged with a 2xx
        self.posted: list[tuple[dict[str, Any], dict[str, Any]]] = []
        self.pending: dict[str, Any] | None = None  # an upload whose reply never came

    def status(self) -> dict[str, Any]:
        r = self.srv.get(f"/campaigns/{self.cid}")
        assert r.status_code == 200, r.text
        return r.json()  # type: ignore[no-any-return]

    def ready(self, timeout: float = 180) -> None:
        deadline = time.monotonic() + timeout
        while (st := self.status())["status"] == "precomputing":
            assert time.monotonic() < deadline, f"precompute did not finish: {st}"
            time.sleep(0.2)
        assert st["status"] in ("ready", "done"), st
        sc = st["scaling"]
        self.W_i = None if sc["W_i"] is None else np.diag(sc["W_i"])
        self.W_o = None if sc["W_o"] is None else np.diag(sc["W_o"])
        self.lab = TruthLab(
            scale_plant(self.truth, self.W_i, self.W_o),
            np.array([float(x) for x in st["band_edges"]]),
            np.array(st["points"]),
        )
        self.index = {name: k for k, name in enumerate(st["controller_ids"])}

    def next_body(self) -> dict[str, Any] | None:
        """The next proposed test, run on the simulated rig; None once all is decided."""
        assert self.lab is not None
        r = self.srv.get(f"/campaigns/{self.cid}/next")
        assert r.status_code == 200, r.text
        nxt = r.json()
        if nxt["done"]:
            return None
        name = nxt["controller"]
        test_id = f"T{len(self.posted) + 1}:{name}"
        t = self.lab.run_test(
            test_id, scale_controller(self.ctrls[name], self.W_i, self.W_o), self.index[name]
        )
        body: dict[str, Any] = upload_body(t, self.lab.frf[test_id], {"truth": self.truth_doc})
        body["controller_id"] = name
        return body

    def upload(self, body: dict[str, Any]) -> httpx.Response:
        r = self.srv.post(f"/campaigns/{self.cid}/tests", json=body)
        if r.status_code in (200, 201):
            self.posted.append((body, r.json()))
        return r

    def step(self) -> bool:
        """One proposed test run and uploaded; False once the campaign is decided."""
        body = self.next_body()
        if body is None:
            return False
        r = self.upload(body)
        assert r.status_code == 201, r.text
        return True

    def run_to_end(self, max_tests: int = 40) -> None:
        while self.step():
            assert len(self.posted) < max_tests

    def outcome(self) -> dict[str, Any]:
        dec = self.srv.get(f"/campaigns/{self.cid}/decisions")
        assert dec.status_code == 200, dec.text
        st = self.status()
        return {
            "status": st["status"],
            "counts": st["counts"],
            "tested": [b["controller_id"] for b, _ in self.posted],
            "decisions": [
                (d["controller"], d["outcome"], d["tests"], d["inequality"])
                for d in dec.json()["controllers"]
            ],
        }

    def acknowledged(self) -> list[tuple[int, str]]:
        """(test_record_id, sha256) of every acknowledged upload (for the integrity check)."""
        return [(int(reply["test_record_id"]), str(reply["sha256"])) for _b, reply in self.posted]
