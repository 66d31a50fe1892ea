"""``ccert.tables``: the JSON line every ``--json`` output is written as."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ccert.tables import json_text


def test_json_text_writes_arrays_and_scalars_as_json_reads_them_back() -> None:
    table = np.array([[0.0, 0.1 + 1e-17], [1 / 3, 0.0]])
    out = {
        "ids": ["a", "b⁻"],
        "nugap": table,
        "exact": np.array([[True, False], [False, True]]),
        "b": np.float64(0.25),
        "n": np.int64(7),
        "pair": (1, 2),
        3: None,
    }
    got = json.loads(json_text(out))
    assert got["nugap"] == table.tolist()  # every digit, as repr(float) writes them
    assert got["exact"] == [[True, False], [False, True]]
    assert got["b"] == 0.25 and got["n"] == 7 and got["pair"] == [1, 2]
    assert got["3"] is None and got["ids"] == ["a", "b⁻"]
    assert "\n" not in json_text(out)


@pytest.mark.parametrize(
    "bad",
    [
        {"x": math.nan},
        {"x": [1.0, math.inf]},
        {"x": {"y": (-math.inf,)}},
        {"x": np.array([0.5, np.nan])},
        {"x": np.float32(np.inf)},
    ],
)
def test_json_text_refuses_nan_and_infinity_like_json_dumps(bad: dict[str, object]) -> None:
    """orjson alone would write NaN and ±inf as null: a table would read back wrong."""
    with pytest.raises(ValueError, match="out of range float"):
        json_text(bad)
