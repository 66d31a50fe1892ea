"""Plain-JSON forms of numbers in stored facts and evidence (one definition for the service,
the report data and the certificate)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def enc(x: float) -> float | str:
    """JSON-safe float: ±inf as the strings "inf"/"-inf" (band edges of continuous time)."""
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def jsonable(x: Any) -> Any:
    """Evidence as plain JSON: numpy values unwrapped, ±inf as "inf"/"-inf", NaN as null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and math.isnan(x):
        return None  # not "-inf": a NaN is no number at all
    if isinstance(x, float) and not math.isfinite(x):
        return enc(x)
    return x
