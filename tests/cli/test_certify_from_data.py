"""Certification from test data (issue: tight data bounds), as a user runs it:
``ccert certify --lab rig --noise 1e-4`` certifies at least 90 % of what ``--lab truth``
certifies, with at most 1.5× its tests, and no decision contradicts the truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ccert.schemas.documents import load_campaign, load_system
from ccert.workers.margin import b_margin
from tests.conftest import EXAMPLES

CASES = [  # (campaign, truth, α): Park §2.6.1 at α = 0.3, and the sampled Regan 2×2 (own)
    ("park_siso_campaign.json", "park_siso_plant_true.json", 0.3),
    ("regan_2x2_sampled.json", "regan_2x2_sampled.truth.json", None),
]


def certify(campaign: Path, truth: Path, *extra: str) -> dict[str, object]:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ccert",
            "certify",
            str(campaign),
            "--simulate-truth",
            str(truth),
            "--json",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)  # type: ignore[no-any-return]


@pytest.mark.slow
@pytest.mark.parametrize(("campaign", "truth", "alpha"), CASES)
def test_rig_data_certify_nearly_what_the_truth_does(
    tmp_path: Path, campaign: str, truth: str, alpha: float | None
) -> None:
    path = EXAMPLES / campaign
    if alpha is not None:
        doc = json.loads(path.read_text())
        doc["alpha"] = alpha
        path = tmp_path / campaign
        path.write_text(json.dumps(doc))
    exact = certify(path, EXAMPLES / truth, "--lab", "truth")
    rig = certify(
        path,
        EXAMPLES / truth,
        "--lab",
        "rig",
        "--noise",
        "1e-4",
        "--certificate",
        str(tmp_path / "cert.json"),
    )
    n_truth, n_rig = len(exact["certified"]), len(rig["certified"])  # type: ignore[arg-type]
    print(
        f"{campaign}: truth {exact['tests']} tests, {n_truth} certified; rig "
        f"{rig['tests']} tests, {n_rig} certified"
    )
    assert n_truth > 0
    assert n_rig >= 0.9 * n_truth
    assert rig["tests"] <= 1.5 * exact["tests"]  # type: ignore[operator]
    # no unsound decision: against the exact margins of the truth loops
    c = load_campaign(path)
    P = load_system(EXAMPLES / truth)
    ctrls = {e.id: e.system.to_state_space() for e in c.controller_set().controllers}
    for cid in rig["certified"]:  # type: ignore[attr-defined]
        assert b_margin(P, ctrls[cid]).b >= c.alpha, cid
    for cid in rig["rejected"]:  # type: ignore[attr-defined]
        assert b_margin(P, ctrls[cid]).b < c.alpha, cid
    v = subprocess.run(
        [sys.executable, "-m", "ccert", "verify", str(tmp_path / "cert.json")],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert v.returncode == 0 and "certificate verified" in v.stdout, v.stdout + v.stderr
