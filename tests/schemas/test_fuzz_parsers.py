"""Fuzzing the parsers of untrusted input (hypothesis): systems, campaigns, test-record
metadata and arrays, and the API's test results.

Inputs are arbitrary JSON values and mutations of the valid example documents (one leaf
or key replaced, deleted or duplicated).  Each parser must either return its object or
raise its own one-line error type; anything else (a TypeError, an IndexError, a
numpy warning turned error, a multi-line message) is a bug.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from ccert.schemas.documents import (
    SchemaError,
    format_validation_error,
    parse_campaign,
    parse_system,
)
from ccert.schemas.excitation_design import design_to_model
from ccert.schemas.record_io import make_record
from ccert.schemas.record_meta import RecordMeta
from ccert.service.campaigns.inputs import parse_test_result
from ccert.service.errors import BadInput
from ccert.workers.excitation import signals, standard_design
from ccert.workers.lti import StateSpace
from tests.conftest import EXAMPLES

FUZZ = settings(max_examples=200, deadline=None)

json_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(10**30), 10**30)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
)
json_value = st.recursive(
    json_leaf,
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=10), inner, max_size=6)
    ),
    max_leaves=40,
)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for k, v in enumerate(doc[:8]):  # enough of each list to reach every kind of node
            out += _paths(v, (*prefix, k))
    return out


@st.composite
def mutated(draw: st.DrawFn, doc: Any) -> Any:
    """``doc`` with one node replaced by arbitrary JSON, deleted, or duplicated."""
    doc = copy.deepcopy(doc)
    paths = _paths(doc)
    path = draw(st.sampled_from(paths))
    if not path:
        return draw(json_value)
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    op = draw(st.sampled_from(["replace", "delete", "dup"]))
    key = path[-1]
    if op == "replace":
        parent[key] = draw(json_value)
    elif op == "delete":
        del parent[key]
    elif isinstance(parent, list):
        parent.insert(key, copy.deepcopy(parent[key]))
    else:
        parent[f"{key}_"] = copy.deepcopy(parent[key])
    return doc


def _one_line(exc: Exception) -> None:
    msg = str(exc)
    assert msg and "\n" not in msg and "Traceback" not in msg, repr(msg)


SYSTEM_DOCS = [
    json.loads((EXAMPLES / f).read_text())
    for f in ("park_siso_plant_true.json", "park_mimo_plant.json", "f100_plant_model_2state.json")
]
CAMPAIGN_DOC = json.loads((EXAMPLES / "park_siso_campaign.json").read_text())


def _check_system(doc: Any) -> None:
    try:
        G = parse_system(doc, "fuzz")
    except SchemaError as exc:
        _one_line(exc)
        return
    assert isinstance(G, StateSpace)
    assert all(np.all(np.isfinite(M)) for M in (G.A, G.B, G.C, G.D))


@FUZZ
@given(doc=json_value)
def test_system_parser_on_arbitrary_json(doc: Any) -> None:
    _check_system(doc)


@FUZZ
@given(data=st.data())
def test_system_parser_on_mutated_examples(data: st.DataObject) -> None:
    _check_system(data.draw(mutated(data.draw(st.sampled_from(SYSTEM_DOCS)))))


@FUZZ
@given(doc=st.one_of(json_value, mutated(CAMPAIGN_DOC)))
def test_campaign_parser(doc: Any) -> None:
    try:
        c = parse_campaign(doc, "fuzz")
    except SchemaError as exc:
        _one_line(exc)
        return
    # a campaign that parses builds its controller set (what the coordinator does next)
    try:
        c.controller_set()
    except SchemaError as exc:
        _one_line(exc)


RESULT_DOC = {
    "controller_id": "c0",
    "b_lower": 0.1,
    "b_upper": 0.2,
    "kind": "exact",
    "stable": True,
    "band_lower": [0.1, 0.1],
    "points": [0.0, 1.0],
    "point_upper": [0.3, 0.4],
    "evidence": {"truth": SYSTEM_DOCS[0]},
}


@FUZZ
@given(doc=st.one_of(json_value, mutated(RESULT_DOC)))
def test_test_result_parser(doc: Any) -> None:
    try:
        r = parse_test_result(doc)
    except BadInput as exc:
        _one_line(Exception(exc.message))
        return
    assert 0.0 <= r.b_lower <= r.b_upper <= 1.0


def _valid_record() -> tuple[dict[str, Any], np.ndarray]:
    d = standard_design(dt=0.5, n_inputs=2, n_period=64, periods=2, n_pre=8, max_bins=6)
    meta = RecordMeta(
        dt=0.5,
        controller_id="c0",
        output_names=["y1"],
        input_names=["u1"],
        injected_names=["r1", "d1"],
        design=design_to_model(d, plant_outputs=1),
    )
    return meta.model_dump(mode="json"), signals(d, include_pre=False)


META_DOC, INJECTED = _valid_record()


@FUZZ
@given(
    doc=st.one_of(json_value, mutated(META_DOC)),
    cut=st.integers(0, 130),
    extra_axis=st.booleans(),
    fill=st.sampled_from([None, 0.0, np.nan, np.inf]),
)
def test_record_metadata_and_arrays(
    doc: Any, cut: int, extra_axis: bool, fill: float | None
) -> None:
    try:
        meta = RecordMeta.model_validate(doc)
    except ValidationError as err:
        _one_line(SchemaError(format_validation_error(err, "meta")))
        return
    rng = np.random.default_rng(0)
    w = INJECTED[:, :cut]
    y, u = (rng.standard_normal((w.shape[0], cut, 1)) for _ in range(2))
    if extra_axis:
        y = y[..., None]
    if fill is not None and cut:
        w = w.copy()
        w[0, 0, 0] = fill
    try:
        make_record(meta, w, y, u)
    except SchemaError as exc:
        _one_line(exc)
