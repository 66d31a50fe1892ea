"""schemas/documents.py: the one non-finite-number check that the CLI, the API and the wire
messages share."""

from __future__ import annotations

import json
import math

import pytest

from ccert.schemas.documents import SchemaError, find_nonfinite, reject_json_constant


def test_find_nonfinite_names_the_path() -> None:
    assert find_nonfinite({"a": [1.0, {"b": math.inf}]}) == ("a[1].b", math.inf)
    assert find_nonfinite({"a": [1.0, 2]}) is None
    assert find_nonfinite(-math.inf) == ("value", -math.inf)
    path, x = find_nonfinite({"priors": {"M": math.nan}})  # type: ignore[misc]
    assert path == "priors.M" and math.isnan(x)


def test_odd_keys_are_quoted_so_a_message_stays_one_line() -> None:
    found = find_nonfinite({"\n": math.inf})
    assert found is not None and "\n" not in found[0] and found[0] == "['\\n']"


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_json_constants_are_refused(token: str) -> None:
    with pytest.raises(SchemaError, match=f"non-finite number {token}"):
        json.loads(f'{{"x": {token}}}', parse_constant=reject_json_constant)
