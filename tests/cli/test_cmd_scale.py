"""``ccert scale`` (issue 3).  The handler is tested through its own parser;
the end-to-end ``python -m ccert scale`` tests run once the command is wired
into cli.py (skipped until then)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ccert import cli as cli_main
from ccert import cmd_scale
from ccert.schemas.documents import SchemaError

EX = Path(__file__).resolve().parents[2] / "examples"
PLANT, C0, C1 = (
    str(EX / f) for f in ("park_mimo_plant.json", "park_mimo_C0.json", "park_mimo_C1.json")
)


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    cmd_scale.register(ap.add_subparsers(dest="command"))
    return ap.parse_args(["scale", *argv])


def _check_schema(out: dict) -> None:
    json.dumps(out, allow_nan=False)
    for key in (
        "mode",
        "omega",
        "b_unscaled",
        "b_scaled",
        "nugap_unscaled",
        "nugap_scaled",
        "W_i",
        "W_o",
        "solver",
    ):
        assert key in out
    for key in ("W_i", "W_o"):
        assert all(len(z) == 2 for row in out[key] for z in row)


def test_frequency_mode_table31() -> None:
    out = cmd_scale.handler(
        _parse(
            [
                "--plant",
                PLANT,
                "--controller",
                C0,
                "--pair",
                C1,
                "--omega",
                "0.1",
                "--mode",
                "frequency",
            ]
        )
    )
    _check_schema(out)
    assert out["mode"] == "frequency" and out["omega"] == 0.1 and out["solver"] == "CLARABEL"
    assert out["b_unscaled"] == pytest.approx(0.5495, abs=0.002)
    assert out["nugap_unscaled"] == pytest.approx(0.5407, abs=0.002)
    assert out["b_scaled"] >= 0.9964


@pytest.mark.slow
def test_simultaneous_mode() -> None:
    out = cmd_scale.handler(
        _parse(
            [
                "--plant",
                PLANT,
                "--controller",
                C0,
                "--pair",
                C1,
                "--omega",
                "0.1",
                "--mode",
                "simultaneous",
            ]
        )
    )
    _check_schema(out)
    assert out["implied_b"] > 0.2188 and out["wnc_scaled"] == "holds"


def test_diagonal_mode_exact() -> None:
    out = cmd_scale.handler(_parse(["--plant", PLANT, "--controller", C0, "--pair", C1]))
    _check_schema(out)
    assert out["mode"] == "diagonal" and out["omega"] is None and out["bound"] == "exact"
    assert out["b_scaled"] >= out["b_unscaled"]
    assert all(z[1] == 0.0 for row in out["W_i"] for z in row)


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--mode", "frequency"], "needs --omega"),
        (["--mode", "simultaneous", "--omega", "0.1"], "needs --pair"),
        (["--mode", "diagonal", "--omega", "0.1"], "frequency-wise"),
        (["--omega", "-1"], "finite frequency"),
    ],
)
def test_bad_input(argv: list[str], msg: str) -> None:
    with pytest.raises(SchemaError, match=msg):
        cmd_scale.handler(_parse(["--plant", PLANT, "--controller", C0, *argv]))


def test_main_in_process(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Through cli.main() with the module appended (as the lead will wire it)."""
    if not _wired():
        mods = _modules()
        monkeypatch.setattr(cli_main, "_command_modules", lambda: [*mods, cmd_scale])
    assert (
        cli_main.main(["scale", "--plant", PLANT, "--controller", C0, "--omega", "0.1", "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["b_scaled"] >= 0.9964 and out["nugap_scaled"] is None
    assert (
        cli_main.main(["scale", "--plant", PLANT, "--controller", C0, "--mode", "frequency"]) == 2
    )
    assert "needs --omega" in capsys.readouterr().err
    assert cli_main.main(["scale", "--plant", PLANT, "--controller", C0, "--omega", "0.1"]) == 0
    assert "b scaled" in capsys.readouterr().out


def _modules() -> list:
    get = getattr(cli_main, "_command_modules", None)
    return list(get()) if callable(get) else list(getattr(cli_main, "_COMMAND_MODULES", []))


def _wired() -> bool:
    return any(getattr(m, "__name__", "").endswith("cmd_scale") for m in _modules())


@pytest.mark.skipif(not _wired(), reason="cmd_scale not yet wired into cli.py")
def test_end_to_end_json() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ccert",
            "scale",
            "--plant",
            PLANT,
            "--controller",
            C0,
            "--pair",
            C1,
            "--omega",
            "0.1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    _check_schema(out)
    assert out["b_scaled"] >= 0.9964


@pytest.mark.skipif(not _wired(), reason="cmd_scale not yet wired into cli.py")
def test_end_to_end_error_is_one_line() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ccert",
            "scale",
            "--plant",
            PLANT,
            "--controller",
            C0,
            "--mode",
            "frequency",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "needs --omega" in r.stderr
