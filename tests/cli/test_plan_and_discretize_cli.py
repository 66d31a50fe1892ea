"""``ccert excite --plan``, ``--method zippered`` end to end, ``ccert discretize`` and the one
priors schema of ``ccert estimate --priors``, each as a user types it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import load_campaign, load_system
from ccert.workers.margin import b_margin
from ccert.workers.rig import zoh
from tests.cli.test_estimate_cli import EX, run, run_here

# mostly processes started and waited for: in the child pytest of a full run (tests/conftest.py)
pytestmark = pytest.mark.in_child

MODEL = EX / "park_siso_plant_model.json"
TRUTH = EX / "park_siso_plant_true.json"
CTRL = EX / "park_siso_record_controller.json"


def _ok(*args: str) -> dict[str, object]:
    r = run(*args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)  # type: ignore[no-any-return]


def _refused(*args: str, says: str) -> None:
    r = run_here(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_excite_plan_writes_the_planned_design_and_its_bound_comes_true(tmp_path: Path) -> None:
    out = _ok(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--plan",
        "--noise-amplitude",
        "1e-4",
        "--out",
        str(tmp_path / "d.json"),
    )
    plan = out["plan"]
    assert isinstance(plan, dict) and plan["reached"] is True
    best = plan["best"]
    assert (out["n_period"], out["n_pre"], out["periods"]) == (
        best["n_period"],
        best["n_pre"],
        best["periods"],
    )
    assert all(c["samples"] >= best["samples"] for c in plan["candidates"])
    # run it on the rig and estimate with the same priors: the bound is close to the plan
    _ok(
        "simulate",
        "--plant",
        str(TRUTH),
        "--controller",
        str(CTRL),
        "--design",
        str(tmp_path / "d.json"),
        "--noise",
        "1e-4",
        "--noise-kind",
        "uniform",
        "--out",
        str(tmp_path / "r.npz"),
    )
    est = _ok(
        "estimate",
        str(tmp_path / "r.npz"),
        "--priors-from-model",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--safety",
        "3",
        "--noise-amplitude",
        "1e-4",
    )
    b_true = b_margin(load_system(TRUTH), load_system(CTRL)).b
    assert est["bound"] == "deterministic"
    lower = float(est["b_lower"])  # type: ignore[arg-type]
    assert lower <= b_true
    # the plan predicted b⁻ for b = b(P̂, C); the truth's b differs a little from the model's
    assert (
        lower
        >= 0.9
        * best["predicted_b_lower"]
        * b_true
        / b_margin(load_system(MODEL), load_system(CTRL)).b
    )


def test_excite_plan_for_alpha_and_bad_input(tmp_path: Path) -> None:
    out = _ok(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--plan",
        "--noise-amplitude",
        "1e-3",
        "--alpha",
        "0.5",
        "--margin",
        "0.05",
        "--out",
        str(tmp_path / "d.json"),
    )
    assert "α = 0.5" in out["plan"]["target"]  # type: ignore[index]
    d = str(tmp_path / "x.json")
    _refused(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--plan",
        "--out",
        d,
        says="--noise-amplitude",
    )
    _refused(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--plan",
        "--noise-amplitude",
        "1e-4",
        "--method",
        "zippered",
        "--out",
        d,
        says="standard test signal",
    )
    _refused(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--plan",
        "--noise-amplitude",
        "1e-4",
        "--alpha",
        "1.5",
        "--out",
        d,
        says="alpha",
    )
    assert not Path(d).exists()


def test_zippered_excite_simulate_estimate(tmp_path: Path) -> None:
    out = _ok(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--method",
        "zippered",
        "--samples",
        "512",
        "--out",
        str(tmp_path / "z.json"),
    )
    assert out["method"] == "zippered" and out["n_experiments"] == 1
    _ok(
        "simulate",
        "--plant",
        str(TRUTH),
        "--controller",
        str(CTRL),
        "--design",
        str(tmp_path / "z.json"),
        "--noise",
        "1e-4",
        "--noise-kind",
        "uniform",
        "--out",
        str(tmp_path / "z.npz"),
    )
    (tmp_path / "p.json").write_text(
        json.dumps({"M": 3.0, "rho": 0.95, "u_bar": 0.0, "noise_amplitude": 1e-4})
    )
    est = _ok("estimate", str(tmp_path / "z.npz"), "--priors", str(tmp_path / "p.json"))
    assert est["bound"] == "deterministic"
    b = b_margin(load_system(TRUTH), load_system(CTRL)).b
    assert float(est["b_lower"]) <= b <= float(est["b_upper"])  # type: ignore[arg-type]


def test_estimate_priors_file_is_the_upload_schema(tmp_path: Path) -> None:
    _ok(
        "excite",
        "--plant",
        str(MODEL),
        "--controller",
        str(CTRL),
        "--samples",
        "256",
        "--out",
        str(tmp_path / "d.json"),
    )
    _ok(
        "simulate",
        "--plant",
        str(TRUTH),
        "--controller",
        str(CTRL),
        "--design",
        str(tmp_path / "d.json"),
        "--noise",
        "1e-4",
        "--noise-kind",
        "uniform",
        "--out",
        str(tmp_path / "r.npz"),
    )
    rec = str(tmp_path / "r.npz")
    for name, doc, says in [
        ("amp.json", {"M": 3.0, "rho": 0.95, "u_bar": 0.0, "noise_amplitude": 1e-4}, None),
        (
            "vbar.json",
            {"M": 3.0, "rho": 0.95, "u_bar": 0.0, "u_max": 1.0, "noise_bound": 0.05},
            None,
        ),
        ("model.json", {"from_model_safety": 3.0, "u_bar": 0.0}, "--priors-from-model"),
        (
            "both.json",
            {"M": 3.0, "rho": 0.95, "u_bar": 0.0, "noise_bound": 1.0, "noise_amplitude": 1e-4},
            "give one of noise_bound, noise_amplitude, noise_from_data",
        ),
        ("extra.json", {"M": 3.0, "rho": 0.95, "u_bar": 0.0, "V": 1}, "V"),
        ("nobar.json", {"M": 3.0, "rho": 0.95}, "u_bar"),
    ]:
        (tmp_path / name).write_text(json.dumps(doc))
        if says is None:
            out = _ok("estimate", rec, "--priors", str(tmp_path / name))
            assert out["bound"] == "deterministic"
            assert float(out["b_lower"]) > 0.3  # type: ignore[arg-type]
        else:
            _refused("estimate", rec, "--priors", str(tmp_path / name), says=says)
    # noise_from_data c: V̄ from the record's noise-only bins, a statistical bound at c
    (tmp_path / "data.json").write_text(
        json.dumps({"M": 3.0, "rho": 0.95, "u_bar": 0.0, "noise_from_data": 0.9})
    )
    out = _ok("estimate", rec, "--priors", str(tmp_path / "data.json"))
    assert out["bound"] == "statistical" and out["confidence"] == 0.9, out
    assert "looks" not in out
    # ... over the L looks of a live test's stop: estimated at 1 − 0.1/L, labelled 0.9,
    # the same numbers as the record estimated at that level directly
    looks = {"M": 3.0, "rho": 0.95, "u_bar": 0.0, "noise_from_data": 0.9}
    (tmp_path / "looks.json").write_text(json.dumps({**looks, "noise_from_data_looks": 4}))
    (tmp_path / "level.json").write_text(json.dumps({**looks, "noise_from_data": 0.975}))
    chosen = _ok("estimate", rec, "--priors", str(tmp_path / "looks.json"))
    level = _ok("estimate", rec, "--priors", str(tmp_path / "level.json"))
    assert (chosen["confidence"], chosen["looks"]) == (0.9, 4), chosen
    assert (chosen["b_lower"], chosen["b_upper"]) == (level["b_lower"], level["b_upper"])
    assert chosen["b_lower"] < out["b_lower"]  # the looks' Bonferroni price


def _assert_same_document(got: object, want: object, where: str = "") -> None:
    """Equal JSON documents, floats to 1e-12 relative (structure, strings, ints exactly)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            _assert_same_document(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            _assert_same_document(g, w, f"{where}[{k}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert isinstance(got, int | float), where
        assert got == pytest.approx(want, rel=1e-12, abs=1e-15), where
    else:
        assert got == want, where


def test_discretize_campaign_and_truth(tmp_path: Path) -> None:
    out = _ok(
        "discretize", str(EX / "regan_2x2.yaml"), "--dt", "0.01", "-o", str(tmp_path / "c.json")
    )
    assert out["kind"] == "campaign" and out["systems"] == 50
    c = load_campaign(tmp_path / "c.json")
    assert c.sampled is not None and c.sampled.dt == 0.01 and "sampled" in (c.name or "")
    plant = c.plant.to_state_space()
    assert plant.dt == 0.01
    src = load_campaign(EX / "regan_2x2.yaml")
    C0 = src.controller_set().controllers[0].system.to_state_space()
    Cd = c.controller_set().controllers[0].system.to_state_space()
    assert np.allclose(Cd.A, zoh(C0, 0.01).A) and Cd.dt == 0.01
    _ok(
        "discretize",
        str(EX / "regan_2x2.truth.yaml"),
        "--dt",
        "0.01",
        "-o",
        str(tmp_path / "t.json"),
    )
    assert load_system(tmp_path / "t.json").dt == 0.01
    # the committed sampled example is this, to rounding (the matrix exponential's last bits
    # depend on the BLAS build and its threads)
    _assert_same_document(
        json.loads((tmp_path / "c.json").read_text()),
        json.loads((EX / "regan_2x2_sampled.json").read_text()),
    )
    _refused(
        "discretize",
        str(EX / "regan_2x2.yaml"),
        "--dt",
        "0",
        "-o",
        str(tmp_path / "x.json"),
        says="--dt",
    )
    _refused(
        "discretize",
        str(tmp_path / "c.json"),
        "--dt",
        "0.01",
        "-o",
        str(tmp_path / "x.json"),
        says="already discrete",
    )
    _refused(
        "discretize",
        str(tmp_path / "nope.json"),
        "--dt",
        "0.01",
        "-o",
        str(tmp_path / "x.json"),
        says="no such file",
    )
    _refused(
        "certify",
        str(EX / "regan_2x2.yaml"),
        "--simulate-truth",
        str(EX / "regan_2x2.truth.yaml"),
        "--lab",
        "rig",
        says="ccert discretize",
    )
