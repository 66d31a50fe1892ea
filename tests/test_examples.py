"""Every file in examples/ parses with its loader, and examples/generate.py reproduces them."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from ccert.schemas.documents import (
    load_campaign,
    load_controller_set,
    load_system,
    parse_system,
    read_document,
)
from ccert.schemas.kcell import is_kcell_document, parse_kcell_campaign
from ccert.schemas.record_io import load_design, load_record
from tests.conftest import EXAMPLES

FILES = sorted(p for p in EXAMPLES.iterdir() if p.suffix in (".json", ".yaml", ".yml", ".npz"))


def kind_of(path: Path) -> str:
    if path.suffix == ".npz":
        return "record"
    doc = read_document(path)
    assert isinstance(doc, dict), path.name
    if is_kcell_document(doc):
        return "kcell"
    if "plant" in doc:
        return "campaign"
    if "controllers" in doc:
        return "controllers"
    if "channels" in doc:
        return "design"
    if "type" in doc:
        return "system"
    if "noise_amplitude" in doc or "noise_bound" in doc:
        return "priors"
    raise AssertionError(f"{path.name}: not a known example format")


def test_the_examples_are_there():
    names = {p.name for p in FILES}
    assert {
        "park_siso_campaign.json",
        "park_infinite.yaml",
        "f100.yaml",
        "f100.truth.yaml",
        "regan_2x2.yaml",
        "regan_2x2.truth.yaml",
        "regan_2x2_model.yaml",
        "regan_2x2_controllers.yaml",
        "park_siso_record.npz",
        "park_siso_record_design.json",
    } <= names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_every_example_parses(path: Path):
    kind = kind_of(path)
    if kind == "record":
        rec = load_record(path)
        assert rec.meta.format == "test-record/1" and rec.injected.shape[0] >= 1
    elif kind == "kcell":
        kc = parse_kcell_campaign(read_document(path), str(path))
        assert len(kc.campaign.controller_set().controllers) >= 1
    elif kind == "campaign":
        c = load_campaign(path)
        assert len(c.controller_set().controllers) >= 1
    elif kind == "controllers":
        ids, ctrls = load_controller_set(path)
        assert len(ids) == len(ctrls) >= 1
    elif kind == "design":
        load_design(path)
    elif kind == "priors":
        from ccert.schemas.record_upload import UploadPriors

        UploadPriors.model_validate(read_document(path))
    else:
        load_system(path)


@pytest.mark.parametrize("name", ["f100.yaml", "regan_2x2.yaml", "park_infinite.yaml"])
def test_campaigns_and_their_truths_fit(name: str):
    """The truth beside a campaign (``<stem>.truth.yaml``, found by ``ccert demo``) has the
    plant model's size and time base."""
    from ccert.cmd_demo import sibling_truth

    doc = read_document(EXAMPLES / name)
    c = (
        parse_kcell_campaign(doc).campaign
        if is_kcell_document(doc)
        else load_campaign(EXAMPLES / name)
    )
    truth_path = sibling_truth(EXAMPLES / name)
    assert truth_path is not None and truth_path.name == name.replace(".yaml", ".truth.yaml")
    truth = load_system(truth_path)
    model = parse_system(c.plant.model_dump(mode="json"))
    assert (truth.n_outputs, truth.n_inputs, truth.dt) == (
        model.n_outputs,
        model.n_inputs,
        model.dt,
    )


def test_the_record_estimate_contains_the_true_margin():
    """examples/park_siso_record.npz (ccert simulate on the truth): ccert estimate's bounds
    contain b(P, C) of the simulated truth."""
    import contextlib
    import io

    from ccert.cli import main
    from ccert.workers.margin import b_margin

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            [
                "estimate",
                str(EXAMPLES / "park_siso_record.npz"),
                "--priors-from-model",
                str(EXAMPLES / "park_siso_plant_model.json"),
                "--controller",
                str(EXAMPLES / "park_siso_record_controller.json"),
                "--json",
            ]
        )
    assert code == 0
    out = json.loads(buf.getvalue())
    b = b_margin(
        load_system(EXAMPLES / "park_siso_plant_true.json"),
        load_system(EXAMPLES / "park_siso_record_controller.json"),
    ).b
    assert out["b_lower"] <= b <= out["b_upper"]
    assert out["controller_id"] == "rho=(-0.125,0.5)"


# --------------------------------------------------------------------------- regeneration


def _same(a: Any, b: Any, where: str) -> None:
    """Equal documents; numbers to 1e-9 relative (BLAS last bits), strings exactly."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{k}]")
    elif isinstance(a, bool) or a is None or isinstance(a, str):
        assert a == b, where
    else:
        assert isinstance(b, int | float) and not isinstance(b, bool), where
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (where, a, b)


def test_generate_reproduces_the_examples(tmp_path: Path):
    """examples/generate.py into a temporary directory gives the committed files (the F100
    scaling, a ~30 s optimization, is passed in from f100.yaml)."""
    spec = importlib.util.spec_from_file_location(
        "ccert_examples_generate", EXAMPLES / "generate.py"
    )
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    sc = read_document(EXAMPLES / "f100.yaml")["scaling"]
    gen.main(tmp_path, f100_scaling=(sc["W_i"], sc["W_o"]))
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == [p.name for p in FILES]
    for name in made:
        new, old = tmp_path / name, EXAMPLES / name
        if name.endswith(".npz"):
            with np.load(new) as a, np.load(old) as b:
                assert sorted(a.files) == sorted(b.files)
                for k in a.files:
                    if k == "meta":
                        _same(json.loads(str(a[k])), json.loads(str(b[k])), name)
                    else:
                        assert np.allclose(a[k], b[k], rtol=1e-9, atol=1e-12), (name, k)
            continue
        if name.endswith(".yaml"):  # the comment header too (sources and assumptions)
            head = [x for x in new.read_text().splitlines() if x.startswith("#")]
            assert head == [x for x in old.read_text().splitlines() if x.startswith("#")], name
            _same(yaml.safe_load(new.read_text()), yaml.safe_load(old.read_text()), name)
        else:
            _same(json.loads(new.read_text()), json.loads(old.read_text()), name)
