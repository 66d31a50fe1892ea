"""``ccert margin`` / ``nugap`` / ``gaps`` curves, CSV, plots, table files, progress lines,
and summarized plain output (through ``ccert.cli.main`` in this process)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import control
import numpy as np
import pytest

from ccert.schemas.documents import load_system
from ccert.workers.margin import b_margin
from tests.conftest import EXAMPLES
from tests.helpers import ccert_here

PLANT = str(EXAMPLES / "park_siso_plant_model.json")
CTRL = str(EXAMPLES / "park_siso_record_controller.json")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """Four P gains on 1/(s − 1) at α = 0.2, and a truth 1/(s − 1.05): a campaign that
    runs in a second."""
    d = tmp_path_factory.mktemp("small")
    spec = {
        "plant": {"type": "tf", "num": [1.0], "den": [1.0, -1.0]},
        "controllers": [
            {"id": f"k={k}", "system": {"type": "tf", "num": [k], "den": [1.0]}}
            for k in (1.5, 2.0, 3.0, 4.0)
        ],
        "alpha": 0.2,
        "strategy": "ccert",
    }
    campaign, truth = d / "campaign.json", d / "truth.json"
    campaign.write_text(json.dumps(spec))
    truth.write_text(json.dumps({"type": "tf", "num": [1.0], "den": [1.0, -1.05]}))
    return str(campaign), str(truth)


def _write(tmp: Path, name: str, doc: dict[str, object]) -> str:
    p = tmp / name
    p.write_text(json.dumps(doc))
    return str(p)


def test_a_static_gain_tf_controller_gives_matlabs_ncfmargin(tmp_path: Path) -> None:
    P = _write(tmp_path, "P.json", {"type": "tf", "num": [4], "den": [1, -0.001]})
    for k, want in [(1, 0.7069), (10, 0.0995)]:
        C = _write(tmp_path, f"C{k}.json", {"type": "tf", "num": [k], "den": [1]})
        r = ccert_here("margin", "--plant", P, "--controller", C, "--json")
        assert r.returncode == 0, r.stderr
        assert round(json.loads(r.stdout)["b"], 4) == want


def test_margin_curve_as_csv_on_stdout_and_never_below_the_exact_b() -> None:
    r = ccert_here("margin", "--plant", PLANT, "--controller", CTRL, "--grid", "60", "--csv")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert len(rows) == 60 and list(rows[0]) == ["omega_rad_s", "b", "sigma_max_T"]
    b_exact = b_margin(load_system(PLANT), load_system(CTRL)).b
    for row in rows:
        b, s = float(row["b"]), float(row["sigma_max_T"])
        assert b >= b_exact * (1 - 1e-9) and b * s == pytest.approx(1.0)


def test_margin_at_given_frequencies_with_classical_margins() -> None:
    r = ccert_here(
        "margin", "--plant", PLANT, "--controller", CTRL, "--omega", "0.1", "1", "3", "--json"
    )
    out = json.loads(r.stdout)
    assert out["curve"]["omega"] == [0.1, 1.0, 3.0] and out["curve"]["bound"] == "pointwise"
    P, C = load_system(PLANT), load_system(CTRL)
    L = control.ss(P.A, P.B, P.C, P.D, P.dt) * control.ss(C.A, C.B, C.C, C.D, C.dt)
    gm, pm, *_ = control.stability_margins(L)
    c = out["classical"]
    assert c["gain_margin"] == pytest.approx(gm) and "orientation" in c["note"]
    assert (c["phase_margin_deg"] is None) == (not np.isfinite(pm))
    human = ccert_here("margin", "--plant", PLANT, "--controller", CTRL, "--omega", "0.1", "1")
    assert "classical (orientation only): gain margin" in human.stdout
    assert "ω = 0.1" in human.stdout


def test_mimo_margin_has_no_classical_margins_and_a_plot(tmp_path: Path) -> None:
    png = tmp_path / "b.png"
    r = ccert_here(
        "margin",
        "--plant",
        str(EXAMPLES / "f100_plant.json"),
        "--controller",
        str(EXAMPLES / "f100_controller_nominal.json"),
        "--plot",
        str(png),
        "--json",
    )
    out = json.loads(r.stdout)
    assert out["classical"] is None and out["plot"] == str(png)
    assert png.read_bytes().startswith(PNG)
    assert len(out["curve"]["b"]) == 400  # --plot alone uses the default grid


def test_nugap_curve_with_sup_and_wnc(tmp_path: Path) -> None:
    a, b = str(EXAMPLES / "park_mimo_C0.json"), str(EXAMPLES / "park_mimo_C1.json")
    out_csv, png = tmp_path / "k.csv", tmp_path / "k.png"
    r = ccert_here("nugap", a, b, "--curve", "--csv", str(out_csv), "--plot", str(png), "--json")
    out = json.loads(r.stdout)
    k = np.array(out["curve"]["kappa"])
    assert k.max() <= out["kappa_max"] * (1 + 1e-9)  # sup κ bounds every grid value
    assert out["wnc_status"] in ("holds", "fails", "unknown")
    rows = list(csv.reader(out_csv.open()))
    assert rows[0] == ["omega_rad_s", "kappa"] and len(rows) == k.size + 1
    assert png.read_bytes().startswith(PNG)
    plain = ccert_here("nugap", a, b, "--curve")
    assert "κ(ω) on 400 frequencies (pointwise): 400 values: min" in plain.stdout


def test_gaps_tables_to_npz_and_csv_with_ids(tmp_path: Path) -> None:
    ctrls = str(EXAMPLES / "park_siso_controllers.json")
    npz, table = tmp_path / "t.npz", tmp_path / "t.csv"
    r = ccert_here("gaps", ctrls, "--plant", PLANT, "--out", str(npz))
    assert r.returncode == 0, r.stderr
    d = np.load(npz)
    assert d["nugap"].shape == (73, 73) and d["ids"][0] == "rho=(-0.625,-0.5)"
    assert d["b_model"].shape == (73,) and d["exact"].dtype == bool
    # the plain output summarizes 73 controllers: no line carries the table
    assert max(len(line) for line in r.stdout.splitlines()) < 160
    assert "δν over the pairs: 2628 values: min" in r.stdout
    assert ccert_here("gaps", ctrls, "--out", str(table)).returncode == 0
    rows = list(csv.reader(table.open()))
    assert rows[0][0] == "id" and rows[0][1:] == list(d["ids"]) and rows[1][0] == rows[0][1]
    assert np.allclose(np.array([r[1:] for r in rows[1:]], float), d["nugap"])
    # --json (orjson from the arrays) reads back to the .npz table, bit for bit
    j = ccert_here("gaps", ctrls, "--plant", PLANT, "--json")
    assert j.returncode == 0, j.stderr
    out = json.loads(j.stdout)
    assert np.array_equal(np.array(out["nugap"]), d["nugap"])
    assert np.array_equal(np.array(out["exact"]), d["exact"])
    assert np.array_equal(np.array(out["b_model"]), d["b_model"]) and out["ids"] == list(d["ids"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["margin", "--plant", PLANT, "--controller", CTRL, "--omega", "-1"], "--omega"),
        (["margin", "--plant", PLANT, "--controller", CTRL, "--grid", "1"], "--grid"),
        (["gaps", str(EXAMPLES / "park_siso_controllers.json"), "--out", "t.txt"], ".npz or .csv"),
    ],
)
def test_bad_curve_and_table_options_are_one_line_refusals(argv: list[str], message: str) -> None:
    r = ccert_here(*argv)
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1


def test_progress_json_lines_for_long_commands(small_campaign: tuple[str, str]) -> None:
    campaign, truth = small_campaign
    runs = {
        "gap table": ["gaps", str(EXAMPLES / "park_siso_controllers.json"), "--progress", "json"],
        "campaign": ["certify", campaign, "--simulate-truth", truth, "--progress", "json"],
        "scale": ["scale", "--plant", PLANT, "--controller", CTRL, "--progress", "json"],
    }
    for task, argv in runs.items():
        r = ccert_here(*argv)
        assert r.returncode == 0, r.stderr
        lines = [json.loads(x) for x in r.stderr.splitlines() if x.startswith("{")]
        assert lines and all(x["progress"] == task for x in lines), task
    quiet = ccert_here(*runs["gap table"][:2], "--progress", "none")
    assert not [x for x in quiet.stderr.splitlines() if x.startswith("{")]


def test_certify_decisions_as_csv(tmp_path: Path, small_campaign: tuple[str, str]) -> None:
    campaign, truth = small_campaign
    out = tmp_path / "d.csv"
    r = ccert_here("certify", campaign, "--simulate-truth", truth, "--csv", str(out), "--json")
    summary = json.loads(r.stdout)
    rows = list(csv.DictReader(out.open()))
    assert (
        [x["id"] for x in rows]
        == list(summary["controllers"])
        == [
            "k=1.5",
            "k=2.0",
            "k=3.0",
            "k=4.0",
        ]
    )
    assert {x["id"] for x in rows if x["status"] == "certified"} == set(summary["certified"])
    assert summary["certified"]  # static gains are stabilizing now, and tested
    stdout = ccert_here("certify", campaign, "--simulate-truth", truth, "--csv", "-")
    assert stdout.stdout.startswith("id,status,decided_by,inequality,bound,b_lower,b_model")
    assert len(stdout.stdout.splitlines()) == 5
