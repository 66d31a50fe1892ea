"""``ccert excite``, ``simulate`` and ``estimate`` end to end (subprocess).

These pass once cli/cmd_estimate.py is listed in cli.cli._COMMAND_MODULES.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import ccert_here

# mostly processes started and waited for: in the child pytest of a full run (tests/conftest.py)
pytestmark = pytest.mark.in_child

EX = Path(__file__).resolve().parents[2] / "examples"
_ENTRY = os.environ.get("CCERT_CLI_ENTRY", "-m ccert").split()


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *_ENTRY, *args], capture_output=True, text=True, timeout=300
    )


run_here = ccert_here  # the refusals, in this process (tests/helpers.py)


@pytest.fixture()
def controller(tmp_path: Path) -> Path:
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"type": "tf", "num": [0.2, 0.0], "den": [1.0, 0.2], "dt": 1.0}))
    return p


def test_excite_simulate_estimate_roundtrip(tmp_path: Path, controller: Path) -> None:
    plant = EX / "park_siso_plant_true.json"
    r = run(
        "excite",
        "--plant",
        str(plant),
        "--controller",
        str(controller),
        "--samples",
        "1024",
        "--pre",
        "512",
        "--periods",
        "2",
        "--out",
        str(tmp_path / "d.json"),
        "--timeseries",
        str(tmp_path / "d.csv"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["q_kind"] == "hadamard" and out["cond_Q"] == pytest.approx(1.0)
    assert (tmp_path / "d.csv").exists()
    r = run(
        "simulate",
        "--plant",
        str(plant),
        "--controller",
        str(controller),
        "--design",
        str(tmp_path / "d.json"),
        "--noise",
        "0.001",
        "--noise-kind",
        "uniform",
        "--out",
        str(tmp_path / "r.npz"),
    )
    assert r.returncode == 0, r.stderr
    V = 0.001 * np.sqrt(2 * 2) * np.sqrt(2048)
    (tmp_path / "p.json").write_text(
        json.dumps({"M": 3.1, "rho": 0.953, "u_bar": 0.0, "u_max": 1.0, "noise_bound": V})
    )
    r = run(
        "estimate",
        str(tmp_path / "r.npz"),
        "--priors",
        str(tmp_path / "p.json"),
        "--json",
        "--plot",
        str(tmp_path / "p.png"),
    )
    assert r.returncode == 0, r.stderr
    est = json.loads(r.stdout)
    assert est["bound"] == "deterministic"
    # exact b of this loop is 0.7713 (b_margin on the discrete truth)
    assert est["b_lower"] <= 0.7713 <= est["b_upper"]
    assert est["b_nominal"] == pytest.approx(0.7713, abs=0.01)
    assert isinstance(est["warnings"], list)
    assert (tmp_path / "p.png").stat().st_size > 1000
    r = run(
        "estimate",
        str(tmp_path / "r.npz"),
        "--priors-from-model",
        str(EX / "park_siso_plant_model.json"),
        "--controller",
        str(controller),
        "--safety",
        "3",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    est2 = json.loads(r.stdout)
    assert est2["priors"]["source"] == "model" and est2["priors"]["safety"] == 3.0
    assert est2["bound"] == "statistical"  # noise bound estimated from the data
    r = run("estimate", str(tmp_path / "r.npz"))
    assert r.returncode == 0, r.stderr
    assert "b(P,C) ∈" in r.stdout


def test_bad_inputs_are_one_line_errors(tmp_path: Path, controller: Path) -> None:
    plant = EX / "park_siso_plant_true.json"
    r = run_here(
        "excite",
        "--plant",
        str(plant),
        "--controller",
        str(controller),
        "--samples",
        "2",
        "--out",
        str(tmp_path / "d.json"),
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "refused" in r.stderr
    r = run_here(
        "excite",
        "--plant",
        str(EX / "park_mimo_plant.json"),
        "--controller",
        str(EX / "park_mimo_C0.json"),
        "--out",
        str(tmp_path / "d.json"),
    )
    assert r.returncode == 2 and "--dt" in r.stderr
    (tmp_path / "p.json").write_text(json.dumps({"M": 1, "rho": 2, "u_bar": 0, "u_max": 1}))
    (tmp_path / "r.npz").write_bytes(b"not a record")
    r = run_here("estimate", str(tmp_path / "r.npz"), "--priors", str(tmp_path / "p.json"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
