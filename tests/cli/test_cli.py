"""The ccert command line, run as a real subprocess (the refusals of bad systems through
``ccert.cli.main`` in this process: only their exit code and message matter)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import EXAMPLES
from tests.helpers import ccert_here

# mostly processes started and waited for: in the child pytest of a full run (tests/conftest.py)
pytestmark = pytest.mark.in_child


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ccert", *args], capture_output=True, text=True, timeout=120, cwd=cwd
    )


def ex(name: str) -> str:
    return str(EXAMPLES / name)


def test_margin_json_f100():
    p = run(
        "margin",
        "--plant",
        ex("f100_plant.json"),
        "--controller",
        ex("f100_controller_nominal.json"),
        "--json",
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert set(out) >= {"b", "stable", "omega_peak"}
    assert out["stable"] is True and out["b"] == pytest.approx(0.0014, abs=1e-4)
    assert isinstance(out["omega_peak"], float)


def test_margin_human_output():
    p = run(
        "margin", "--plant", ex("park_mimo_plant.json"), "--controller", ex("park_mimo_C0.json")
    )
    assert p.returncode == 0 and "b(P,C) =" in p.stdout and "stable" in p.stdout


def test_nugap_json_park_siso_and_wnc_failure():
    p = run("nugap", ex("park_siso_plant_true.json"), ex("park_siso_plant_model.json"), "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["nugap"] == pytest.approx(0.1917, abs=5e-5) and out["wnc"] is True
    assert set(out) >= {"nugap", "wnc", "kappa_max", "omega_peak"}
    p = run("nugap", ex("wnc_fail_C0.json"), ex("wnc_fail_C1.json"), "--json")
    out = json.loads(p.stdout)
    assert out["nugap"] == 1.0 and out["wnc"] is False and out["kappa_max"] < 0.25


def test_gaps_json_with_plant():
    p = run(
        "gaps",
        ex("park_siso_controllers.json"),
        "--plant",
        ex("park_siso_plant_model.json"),
        "--json",
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    n = len(out["nugap"])
    assert n == 73 and len(out["exact"]) == n and len(out["b_model"]) == n
    assert all(out["nugap"][i][i] == 0.0 and out["exact"][i][i] for i in range(n))
    # no progress bar when --json / not a TTY; Park's ρ1·z/(z − ρ2) at ρ2 = 0 is the gain ρ1
    assert p.stderr.startswith(
        "ccert: note: common pole-zero factors cancelled in 10 transfer functions (rho=("
    ), p.stderr
    assert p.stderr.count("\n") == 1


def test_gaps_human_small_set_no_plant(tmp_path: Path):
    data = {
        "controllers": [
            json.loads(Path(ex("park_mimo_C0.json")).read_text()),
            {"id": "C1", "system": json.loads(Path(ex("park_mimo_C1.json")).read_text())},
        ]
    }
    (tmp_path / "set.json").write_text(json.dumps(data))
    p = run("gaps", str(tmp_path / "set.json"))
    assert p.returncode == 0, p.stderr
    assert "2 controllers" in p.stdout and "C1" in p.stdout


def _bad(tmp_path: Path, name: str, content: str) -> str:
    f = tmp_path / name
    f.write_text(content)
    return str(f)


BAD_SYSTEMS = {
    "nonnumeric.json": ('{"type":"ss","A":[["a"]],"B":[[1]],"C":[[1]],"D":[[0]]}', "not a number"),
    "nan.json": ('{"type":"ss","A":[[NaN]],"B":[[1]],"C":[[1]],"D":[[0]]}', "non-finite"),
    "inf.yaml": ("type: ss\nA: [[.inf]]\nB: [[1]]\nC: [[1]]\nD: [[0]]\n", "not finite"),
    "shape.json": ('{"type":"ss","A":[[1]],"B":[[1,2]],"C":[[1]],"D":[[0]]}', "B is 1x2"),
    "negdt.json": ('{"type":"tf","num":[1],"den":[1,1],"dt":-0.1}', "dt must be positive"),
    "improper.json": ('{"type":"tf","num":[1,0,0],"den":[1,1]}', "improper"),
    "empty.json": ('{"type":"ss","A":[],"D":[]}', "D is empty"),
    "notjson.json": ("{nope", "invalid JSON"),
}


@pytest.mark.parametrize("name", sorted(BAD_SYSTEMS))
def test_bad_input_gives_one_line_error_and_exit_2(tmp_path: Path, name: str):
    content, message = BAD_SYSTEMS[name]
    bad = _bad(tmp_path, name, content)
    for args in (
        ["margin", "--plant", bad, "--controller", ex("park_mimo_C0.json")],
        ["nugap", bad, ex("park_mimo_C0.json"), "--json"],
    ):
        p = ccert_here(*args)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert "Traceback" not in p.stderr and p.stdout == ""
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and name in lines[0]


def test_mixed_dt_and_size_mismatch_are_input_errors():
    p = ccert_here(
        "margin",
        "--plant",
        ex("park_siso_plant_model.json"),
        "--controller",
        ex("park_mimo_C0.json"),
    )
    assert p.returncode == 2 and "mixed time bases" in p.stderr and "Traceback" not in p.stderr
    p = ccert_here(
        "margin", "--plant", ex("f100_plant.json"), "--controller", ex("park_mimo_C0.json")
    )
    assert p.returncode == 2 and "controller is 2x2" in p.stderr
    p = ccert_here("nugap", ex("f100_plant.json"), ex("park_mimo_C0.json"))
    assert p.returncode == 2 and "equal size" in p.stderr


def test_missing_file_and_bad_set(tmp_path: Path):
    p = run("nugap", str(tmp_path / "nope.json"), ex("park_mimo_C0.json"))
    assert p.returncode == 2 and "cannot read file" in p.stderr and "Traceback" not in p.stderr
    bad = _bad(tmp_path, "set.json", '{"controllers": [{"id": "a"}]}')
    p = run("gaps", bad, "--json")
    assert p.returncode == 2 and "controllers.0.system" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_the_command_table_names_every_subcommand_s_module() -> None:
    """``ccert X`` imports only X's module (cli.COMMAND_MODULES): the table must list every
    subcommand the modules register, with the module that registers it."""
    import argparse

    from ccert.cli import COMMAND_MODULES, _command_modules, build_parser

    registered = {}
    for module in _command_modules():
        sub = argparse.ArgumentParser().add_subparsers()
        module.register(sub)
        registered.update(dict.fromkeys(sub.choices, module.__name__.rsplit(".", 1)[-1]))
    assert registered == COMMAND_MODULES
    alone = build_parser("gaps").parse_args(["gaps", "set.json", "--json"])
    full = build_parser().parse_args(["gaps", "set.json", "--json"])
    assert vars(alone) == vars(full)
