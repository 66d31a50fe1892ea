"""The table-chunk job's three shapes (schemas/messages.py): strip, diagonal and
off-diagonal tile, each with exactly the controllers it needs."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from ccert.schemas.messages import TableChunkJob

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
    ],
)
def test_a_tile_with_the_wrong_controllers_or_columns_is_refused(
    n_ctrl: int, kw: dict[str, int], match: str | None
) -> None:
    if match is None:
        job(n_ctrl, **kw)
        return
    with pytest.raises(ValidationError, match=match):
        job(n_ctrl, **kw)
