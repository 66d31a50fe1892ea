"""The lti/1 system format and controller sets: valid forms, files, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import scipy.io
import yaml

from ccert.schemas.documents import SchemaError, load_controller_set, load_system, parse_system
from ccert.schemas.export import JSON_DIR, render, schemas
from ccert.schemas.lti import from_state_space
from ccert.workers.lti import freqresp
from tests.conftest import EXAMPLES

SS = {
    "type": "ss",
    "A": [[-1.0, 0.0], [1.0, -2.0]],
    "B": [[1.0], [0.0]],
    "C": [[0.0, 1.0]],
    "D": [[0.5]],
    "dt": None,
}


def test_ss_and_tf_forms_agree():
    G = parse_system(SS)
    # the same system as a transfer function: C(sI−A)⁻¹B + D = 1/((s+1)(s+2)) + 0.5
    T = parse_system({"type": "tf", "num": [0.5, 1.5, 2.0], "den": [1.0, 3.0, 2.0]})
    w = np.array([0.0, 0.7, 3.0])
    np.testing.assert_allclose(freqresp(G, w), freqresp(T, w), atol=1e-12)


def test_static_gain_and_name_and_dt():
    G = parse_system({"type": "ss", "A": [], "D": [[1.0, 2.0]], "dt": 0.5, "name": "K"})
    assert G.n_states == 0 and G.D.shape == (1, 2) and G.dt == 0.5 and G.name == "K"


def test_yaml_json_and_mat_files(tmp_path: Path):
    (tmp_path / "g.yaml").write_text(yaml.safe_dump(SS))
    (tmp_path / "g.json").write_text(json.dumps(SS))
    scipy.io.savemat(tmp_path / "g.mat", {k: np.array(SS[k]) for k in "ABCD"} | {"Ts": 0.0})
    scipy.io.savemat(tmp_path / "gd.mat", {k: np.array(SS[k]) for k in "ABCD"} | {"Ts": 0.01})
    ref = parse_system(SS)
    for name in ("g.yaml", "g.json", "g.mat"):
        G = load_system(tmp_path / name)
        assert np.array_equal(G.A, ref.A) and np.array_equal(G.D, ref.D) and G.dt is None
    assert load_system(tmp_path / "gd.mat").dt == 0.01


def test_round_trip_through_wire_form():
    G = load_system(EXAMPLES / "f100_plant.json")
    again = parse_system(json.loads(from_state_space(G).model_dump_json()))
    assert np.array_equal(again.A, G.A) and np.array_equal(again.D, G.D)


BAD = [
    ({"type": "ss", "A": [[1, 2]], "B": [[1]], "C": [[1]], "D": [[0]]}, "A must be square"),
    ({"type": "ss", "A": [[1]], "B": [[1]], "C": [[1]], "D": [["x"]]}, "D[0][0] is not a number"),
    ({"type": "ss", "A": [[1]], "B": [[True]], "C": [[1]], "D": [[0]]}, "B[0][0] is not a number"),
    (
        {"type": "ss", "A": [[float("nan")]], "B": [[1]], "C": [[1]], "D": [[0]]},
        "A[0][0] is not finite",
    ),
    (
        {"type": "ss", "A": [[1]], "B": [[1]], "C": [[1]], "D": [[0]], "dt": -1},
        "dt must be positive",
    ),
    (
        {"type": "ss", "A": [[1]], "B": [[1]], "C": [[1]], "D": [[0]], "dt": 0},
        "dt must be positive",
    ),
    ({"type": "ss", "A": [[1]], "B": [[1]], "C": [[1, 2]], "D": [[0]]}, "C is 1x2, expected 1x1"),
    ({"type": "ss", "A": [[1]], "B": [[1, 2]], "C": [[1]], "D": [[0]]}, "B is 1x2, expected 1x1"),
    (
        {"type": "ss", "A": [[1, 0], [0]], "B": [[1], [1]], "C": [[1, 1]], "D": [[0]]},
        "A row 1 has 1",
    ),
    ({"type": "ss", "A": [], "D": []}, "D is empty"),
    ({"type": "ss", "A": [], "D": [[]]}, "D is empty"),
    ({"type": "tf", "num": [1, 2, 3], "den": [1, 2]}, "improper transfer function"),
    ({"type": "tf", "num": [1], "den": [0, 0]}, "den is empty or all zeros"),
    ({"type": "tf", "num": [1], "den": [1, "a"]}, "den[1] is not a number"),
    ({"type": "tf", "num": [1], "den": [1, 1], "foo": 1}, "foo"),
    ({"type": "zz"}, "does not match any of the expected tags"),
    ({"A": [[1]]}, "type: missing"),
    ([1, 2], "must be a JSON object"),
]


@pytest.mark.parametrize("data,message", BAD)
def test_bad_systems_get_one_line_errors(data, message):
    with pytest.raises(SchemaError) as exc:
        parse_system(data, "x.json")
    text = str(exc.value)
    assert message in text and "\n" not in text and text.startswith("x.json")


def test_bad_files(tmp_path: Path):
    (tmp_path / "nan.json").write_text('{"type":"ss","A":[[NaN]],"B":[[1]],"C":[[1]],"D":[[0]]}')
    (tmp_path / "broken.json").write_text('{"type": "ss",')
    (tmp_path / "broken.yaml").write_text("type: [ss\n")
    scipy.io.savemat(tmp_path / "noD.mat", {"A": np.eye(1)})
    scipy.io.savemat(tmp_path / "ts.mat", {k: np.eye(1) for k in "ABCD"} | {"Ts": -1.0})
    (tmp_path / "junk.mat").write_bytes(b"not a mat file")
    cases = {
        "nan.json": "non-finite number NaN",
        "broken.json": "invalid JSON at line 1",
        "broken.yaml": "invalid YAML",
        "noD.mat": "no system found",
        "ts.mat": "Ts: -1",
        "junk.mat": "cannot read MATLAB file",
        "missing.json": "cannot read file",
    }
    for name, message in cases.items():
        with pytest.raises(SchemaError, match=message):
            load_system(tmp_path / name)


def test_controller_sets(tmp_path: Path):
    ids, ctrls = load_controller_set(EXAMPLES / "park_siso_controllers.json")
    assert len(ids) == len(ctrls) == 73 and len(set(ids)) == 73
    bare = {"controllers": [SS, {"id": "two", "system": SS}, dict(SS, name="three")]}
    (tmp_path / "c.json").write_text(json.dumps(bare))
    assert load_controller_set(tmp_path / "c.json")[0] == ["0", "two", "three"]
    bad = {
        "dup.json": ({"controllers": [{"id": "a", "system": SS}] * 2}, "duplicate controller id"),
        "mixed.json": ({"controllers": [SS, dict(SS, dt=0.1)]}, "mixed dt"),
        "size.json": (
            {"controllers": [SS, dict(SS, D=[[0.5, 1.0]], B=[[1.0, 0.0], [0.0, 1.0]])]},
            "different sizes",
        ),
        "empty.json": ({"controllers": []}, "controllers"),
        "badsys.json": ({"controllers": [dict(SS, dt=-2)]}, "dt must be positive"),
    }
    for name, (data, message) in bad.items():
        (tmp_path / name).write_text(json.dumps(data))
        with pytest.raises(SchemaError, match=message):
            load_controller_set(tmp_path / name)


def test_exported_json_schema_is_current_and_validates_examples():
    for name, doc in schemas().items():
        assert (JSON_DIR / name).read_text() == render(doc), (
            f"schemas/json/{name} is stale: run python -m ccert.schemas.export"
        )
    lti = json.loads((JSON_DIR / "lti-system.v1.json").read_text())
    cs = json.loads((JSON_DIR / "controller-set.v1.json").read_text())
    camp = json.loads((JSON_DIR / "campaign.v1.json").read_text())
    design = json.loads((JSON_DIR / "excitation-design.v1.json").read_text())
    upload = json.loads((JSON_DIR / "test-upload.v1.json").read_text())
    priors = {"$defs": upload["$defs"], "$ref": "#/$defs/UploadPriors"}
    for f in EXAMPLES.glob("*.json"):
        data = json.loads(f.read_text())
        schema = (
            design
            if data.get("format") == "excitation/1"
            else camp
            if "plant" in data
            else cs
            if "controllers" in data
            else priors
            if "noise_amplitude" in data or "noise_bound" in data
            else lti
        )
        jsonschema.validate(data, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"type": "tf", "num": [1], "den": [1], "oops": 1}, lti)


def test_a_stored_document_skips_only_the_transfer_matrix_check() -> None:
    """``context=STORED`` (a spec read back from the database, checked when it was stored)
    skips the per-entry normalization of tf and zpk systems, and nothing else: values
    are still finite numbers of the right shapes, and the result equals a full check's."""
    from pydantic import TypeAdapter, ValidationError

    from ccert.schemas.lti import STORED, System

    adapter: TypeAdapter[object] = TypeAdapter(System)
    improper = {"type": "tf", "num": [1, 2, 3], "den": [1, 2]}
    with pytest.raises(ValidationError, match="improper"):
        adapter.validate_python(improper)
    assert adapter.validate_python(improper, context=STORED) is not None  # not re-checked
    zpk = {"type": "zpk", "z": [-1.0, -2.0], "p": [-3.0], "k": 1.0}
    with pytest.raises(ValidationError, match="improper"):
        adapter.validate_python(zpk)
    adapter.validate_python(zpk, context=STORED)
    # the cheap checks still run
    for bad in (
        {"type": "tf", "num": [1, "x"], "den": [1, 2]},
        {"type": "ss", "A": [[1, 2]], "B": [[1]], "C": [[1]], "D": [[0]]},
        {"type": "zpk", "z": [], "p": [-1.0], "k": [[1.0], [2.0]]},
    ):
        with pytest.raises(ValidationError):
            adapter.validate_python(bad, context=STORED)
    good = {"type": "tf", "num": [0.0, 1.0, 2.0], "den": [1.0, 0.5]}
    assert adapter.validate_python(good, context=STORED) == adapter.validate_python(good)
