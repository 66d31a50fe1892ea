"""Tables out of the CLI: CSV (to a file or stdout) and the rule that large arrays are never
printed on one line (they go to a file, or are summarized)."""

from __future__ import annotations

import csv
import io
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import orjson

# the most values a plain-text output prints before it summarizes
MAX_PRINTED = 12


def csv_text(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if x is None else _cell(x) for x in r])
    return buf.getvalue()


def _cell(x: Any) -> Any:
    if isinstance(x, float | np.floating):
        return repr(float(x))  # every digit: a CSV is read back by programs
    if isinstance(x, list | tuple):
        return " ".join(str(v) for v in x)
    return x


def write_csv(target: str, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """CSV to ``target``, a path, or ``-`` for stdout."""
    text = csv_text(header, rows)
    if target == "-":
        sys.stdout.write(text)
    else:
        Path(target).write_text(text)


def csv_out(out: dict[str, Any], target: str, text: str) -> None:
    """CSV ``text`` for a command's result ``out``: to stdout instead of the plain output
    when ``target`` is ``-`` (``out["_stdout"]``, ccert.cli.main), else to the file, named
    in ``out["csv"]``."""
    if target == "-":
        out["_stdout"] = text
    else:
        Path(target).write_text(text)
        out["csv"] = target


def summary(values: Sequence[float] | np.ndarray, fmt: str = "{:.4f}") -> str:
    """``n values: min …, median …, max …`` for a large array; the values for a small one."""
    a = np.asarray(values, dtype=float).ravel()
    if a.size <= MAX_PRINTED:
        return ", ".join(fmt.format(x) for x in a)
    return (
        f"{a.size} values: min {fmt.format(np.min(a))}, median {fmt.format(np.median(a))}, "
        f"max {fmt.format(np.max(a))}"
    )


def json_text(out: Any) -> str:
    """``out`` as one line of JSON, numpy arrays included, NaN and ±inf refused (ValueError,
    as ``json.dumps(allow_nan=False)``: orjson would write them as null).

    orjson writes a 1,000-controller table (1,000,000 floats, 27 MB) about 10× faster than
    ``json.dumps`` of its ``tolist()``, and reads the arrays without the lists."""
    _check_finite(out)
    data = orjson.dumps(out, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)
    return data.decode()


def _check_finite(x: Any) -> None:
    if isinstance(x, float):
        if not math.isfinite(x):
            raise ValueError(f"out of range float value in JSON output: {x!r}")
    elif isinstance(x, dict):
        for v in x.values():
            _check_finite(v)
    elif isinstance(x, list | tuple):
        for v in x:
            _check_finite(v)
    elif isinstance(x, np.ndarray | np.floating) and np.issubdtype(x.dtype, np.inexact):
        if not np.isfinite(x).all():
            raise ValueError("out of range float value in JSON output (an array)")
