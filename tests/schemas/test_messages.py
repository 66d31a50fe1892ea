"""The table-chunk job's three shapes (schemas/messages.py): strip, diagonal and
off-diagonal tile, each with exactly the controllers it needs; the pivot of a layout and
of its margin jobs."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from ccert.schemas.messages import MarginsJob, MarginsOutcome, PrecomputeOutcome, TableChunkJob

SYS = {"type": "tf", "num": [1.0, 0.0], "den": [1.0, 0.5], "dt": 1.0}


def job(n_ctrl: int, **kw: Any) -> TableChunkJob:
    return TableChunkJob.model_validate(
        {
            "campaign_id": 1,
            "n": 10,
            "plant": SYS,
            "controllers": [SYS] * n_ctrl,
            "omega": [0.0, 1.0],
            **kw,
        }
    )


OFF = {"row_start": 2, "row_stop": 4, "col_start": 7, "col_stop": 10}


def test_a_strip_a_diagonal_and_an_off_diagonal_tile() -> None:
    strip = job(8, row_start=2, row_stop=4)
    assert strip.columns == (2, 10) and strip.diagonal
    diag = job(2, row_start=2, row_stop=4, col_start=2, col_stop=4)
    assert diag.columns == (2, 4) and diag.diagonal
    off = job(5, row_start=2, row_stop=4, col_start=7, col_stop=10)
    assert off.columns == (7, 10) and not off.diagonal


@pytest.mark.parametrize(
    ("n_ctrl", "kw", "match"),
    [
        (3, {"row_start": 2, "row_stop": 4, "col_start": 7, "col_stop": 10}, "need 5"),
        (8, {"row_start": 2, "row_stop": 4}, None),  # the valid strip, for contrast
        (7, {"row_start": 2, "row_stop": 4}, "need 8"),
        (3, {"row_start": 2, "row_stop": 4, "col_start": 3, "col_stop": 6}, "overlap"),
        (1, {"row_start": 2, "row_stop": 4, "col_start": 2, "col_stop": 3}, "end before"),
        (1, {"row_start": 2, "row_stop": 4, "col_start": 9, "col_stop": 9}, "non-empty"),
        (1, {"row_start": 2, "row_stop": 4, "col_start": 9, "col_stop": 11}, "non-empty"),
        (5, {**OFF, "uppers": [0.1] * 5}, None),  # pivot bounds, one per controller
        (5, {**OFF, "uppers": [0.1] * 4}, "4 pivot bounds for 5"),
        (5, {**OFF, "uppers": [0.1, 0.2, 1.5, 0.0, 0.3]}, "less than or equal to 1"),
        (5, {**OFF, "uppers": [0.1, 0.2, -0.1, 0.0, 0.3]}, "greater than or equal to 0"),
    ],
)
def test_a_tile_with_the_wrong_controllers_or_columns_is_refused(
    n_ctrl: int, kw: dict[str, Any], match: str | None
) -> None:
    if match is None:
        job(n_ctrl, **kw)
        return
    with pytest.raises(ValidationError, match=match):
        job(n_ctrl, **kw)


LAYOUT: dict[str, Any] = {
    "band_edges": [0.0, "inf"],
    "points": [0.5],
    "W_i": None,
    "W_o": None,
    "scaling": "none",
    "n_omega": 2,
    "n_controllers": 3,
    "chunks": [(0, 3)],
    "margin_blocks": [(0, 3)],
    "omega": [0.0, 1.0],
}


def test_pivot_bounds_belong_to_a_chunk_layout_of_as_many_controllers() -> None:
    layout = LAYOUT
    ok = PrecomputeOutcome.model_validate({**layout, "pivot_uppers": [0.1, 0.0, 1.0]})
    assert ok.pivot_uppers == [0.1, 0.0, 1.0]
    with pytest.raises(ValidationError, match="2 entries for 3 controllers"):
        PrecomputeOutcome.model_validate({**layout, "pivot_uppers": [0.1, 0.0]})


def test_a_layout_names_its_pivot_within_the_set_and_not_beside_its_bounds() -> None:
    assert PrecomputeOutcome.model_validate({**LAYOUT, "pivot": 2}).pivot == 2
    with pytest.raises(ValidationError, match="pivot 3 is not one of the 3 controllers"):
        PrecomputeOutcome.model_validate({**LAYOUT, "pivot": 3})
    with pytest.raises(ValidationError, match="not both"):
        PrecomputeOutcome.model_validate({**LAYOUT, "pivot": 1, "pivot_uppers": [0.1, 0, 1]})
    table = {k: LAYOUT[k] for k in ("band_edges", "points", "W_i", "W_o", "scaling")}
    one_chunk = {
        **table,
        "n_omega": 2,
        "nugap": [[0.0]],
        "exact": [[True]],
        "b_model": [0.5],
        "margins": [{"b_lower": 0.5, "stable": True, "omega_peak": 1.0, "bound_kind": "exact"}],
    }
    PrecomputeOutcome.model_validate(one_chunk)
    with pytest.raises(ValidationError, match="belong to a chunk layout"):
        PrecomputeOutcome.model_validate({**one_chunk, "pivot": 0})


def margins_job(**kw: Any) -> MarginsJob:
    return MarginsJob.model_validate(
        {"campaign_id": 1, "start": 4, "plant": SYS, "controllers": [SYS] * 3, **kw}
    )


@pytest.mark.parametrize(("index", "at"), [(4, 0), (6, 2), (3, None), (7, None)])
def test_a_margins_job_finds_the_pivot_among_its_controllers(index: int, at: int | None) -> None:
    assert margins_job(pivot=SYS, pivot_index=index).at_pivot == at
    assert margins_job().at_pivot is None


def test_a_margins_job_has_the_pivot_and_its_index_together_and_bounds_for_each() -> None:
    with pytest.raises(ValidationError, match="come together"):
        margins_job(pivot=SYS)
    with pytest.raises(ValidationError, match="come together"):
        margins_job(pivot_index=2)
    entry = {"b_lower": 0.5, "stable": True, "omega_peak": 1.0, "bound_kind": "exact"}
    out = {"start": 4, "b": [0.5, 0.5], "margins": [entry, entry]}
    assert MarginsOutcome.model_validate({**out, "pivot_uppers": [0.0, 1.0]}).pivot_uppers
    with pytest.raises(ValidationError, match="2 margins b, 1 pivot bounds"):
        MarginsOutcome.model_validate({**out, "pivot_uppers": [0.0]})
