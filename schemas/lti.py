"""Versioned LTI system format (``lti/1``), docs/design.md §1.

JSON (YAML accepted) of one of three forms::

    {"type": "ss", "A": [[..]], "B": [[..]], "C": [[..]], "D": [[..]], "dt": null | float}
    {"type": "tf", "num": [..], "den": [..], "dt": null | float}
    {"type": "zpk", "z": [..], "p": [..], "k": 2.0, "dt": null | float}

``tf`` coefficients are in descending powers of s or z; a p×m transfer matrix nests them
(``num[i][j]``, as python-control and MATLAB write it), with ``den`` of the same shape or one
common list.  ``zpk`` roots are numbers or ``[re, im]`` pairs (with their conjugates); MIMO
nests them likewise, with ``k`` a p×m matrix.  Both are realized minimally
(:mod:`ccert.workers.realization`): a static gain has no states, and common factors cancel
with a :class:`CancellationWarning`.  An optional ``"name"`` and ``"version": 1`` may be
given.  A static gain is also an ``ss`` with ``A = []`` and ``B``/``C`` empty (or omitted).
"""

from __future__ import annotations

import math
import reprlib
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ccert.workers.lti import StateSpace

SCHEMA_VERSION = 1
# Largest order accepted: the exact H∞ and ν-gap computations are O(n³) on 2n×2n
# Hamiltonians of the closed loop (plant + controller), minutes beyond this; a larger system
# is refused with a clear message instead of tying up a worker for hours.
MAX_STATES = 1000
MAX_CHANNELS = 100  # inputs or outputs

Matrix = list[list[float]]


# the largest (rows, columns) of each matrix, checked before any element is converted
_MATRIX_CAPS = {
    "A": (MAX_STATES, MAX_STATES),
    "B": (MAX_STATES, MAX_CHANNELS),
    "C": (MAX_CHANNELS, MAX_STATES),
    "D": (MAX_CHANNELS, MAX_CHANNELS),
}


def _check_finite_matrix(value: Any, field: str) -> Matrix:
    if not isinstance(value, list):
        raise ValueError(f"{field} must be a list of rows")
    max_rows, max_cols = _MATRIX_CAPS.get(field, (MAX_STATES, MAX_STATES))
    if len(value) > max_rows:
        raise ValueError(f"{field} has {len(value)} rows; at most {max_rows} are supported")
    rows: Matrix = []
    width: int | None = None
    for i, row in enumerate(value):
        if not isinstance(row, list):
            raise ValueError(f"{field} row {i} must be a list of numbers")
        if len(row) > max_cols:
            raise ValueError(
                f"{field} row {i} has {len(row)} entries; at most {max_cols} are supported"
            )
        if width is not None and len(row) != width:
            raise ValueError(f"{field} row {i} has {len(row)} entries, row 0 has {width}")
        out = _finite_numbers(row) or [
            _finite_number(x, f"{field}[{i}][{j}]") for j, x in enumerate(row)
        ]
        if width is None:
            width = len(out)
        rows.append(out)
    return rows


def _finite_numbers(v: list[Any]) -> list[float] | None:
    """Fast path: the list as floats when every entry is a finite int or float (not a
    bool), else None (then each entry is checked with its location for the message).
    Formatting a location string per number cost a large campaign's POST about a second."""
    if not all(type(x) is float or type(x) is int for x in v):
        return None
    try:
        out = [float(x) for x in v]
    except OverflowError:
        return None
    return out if all(math.isfinite(x) for x in out) else None


def _finite_number(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ValueError(f"{where} is not a number: {reprlib.repr(x)}")
    try:
        xf = float(x)
    except OverflowError:  # an integer of hundreds of digits
        digits = int(x.bit_length() * math.log10(2)) + 1 if isinstance(x, int) else None
        raise ValueError(f"{where} is too large to be a number (about {digits} digits)") from None
    if not math.isfinite(xf):
        raise ValueError(f"{where} is not finite: {x!r}")
    return xf


def check_system_tag(data: Any, where: str) -> None:
    """A system's ``type`` must be a string before the discriminated union reads it (a deeply
    nested value there makes pydantic's error reporting recurse)."""
    if isinstance(data, dict) and "type" in data and not isinstance(data["type"], str):
        raise ValueError(f'{where}.type: must be "ss", "tf" or "zpk"')


def _shape(M: Matrix) -> tuple[int, int]:
    return (len(M), len(M[0]) if M else 0)


class _SystemBase(BaseModel):
    # strict: a string or a boolean where a number is meant is refused, not converted
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    version: Literal[1] = 1
    name: str | None = None
    dt: float | None = Field(
        default=None, description="null for continuous time, else the sample time in seconds"
    )

    @field_validator("dt", mode="before")
    @classmethod
    def _dt(cls, v: Any) -> float | None:
        if v is None:
            return None
        x = _finite_number(v, "dt")
        if x <= 0:
            raise ValueError(f"dt must be positive (or null for continuous time), got {v!r}")
        return x


class SSSystem(_SystemBase):
    """State-space quadruple (A, B, C, D)."""

    type: Literal["ss"]
    A: Matrix
    B: Matrix = Field(default_factory=list)
    C: Matrix = Field(default_factory=list)
    D: Matrix

    @field_validator("A", "B", "C", "D", mode="before")
    @classmethod
    def _finite(cls, v: Any, info: Any) -> Matrix:
        return _check_finite_matrix(v, info.field_name)

    @model_validator(mode="after")
    def _shapes(self) -> SSSystem:
        p, m = _shape(self.D)
        if p == 0 or m == 0:
            raise ValueError("D is empty: a system needs at least one input and one output")
        nA, nA2 = _shape(self.A)
        if nA != nA2:
            raise ValueError(f"A must be square, got {nA}x{nA2}")
        n = nA
        if n > MAX_STATES:
            raise ValueError(f"A has {n} states; at most {MAX_STATES} are supported")
        if p > MAX_CHANNELS or m > MAX_CHANNELS:
            raise ValueError(
                f"D is {p}x{m}; at most {MAX_CHANNELS} outputs and inputs are supported"
            )
        nB, mB = _shape(self.B)
        if n == 0 and nB == 0:
            pass
        elif (nB, mB) != (n, m):
            raise ValueError(f"B is {nB}x{mB}, expected {n}x{m} (A is {n}x{n}, D is {p}x{m})")
        pC, nC = _shape(self.C)
        if n == 0 and pC in (0, p) and nC == 0:
            pass
        elif (pC, nC) != (p, n):
            raise ValueError(f"C is {pC}x{nC}, expected {p}x{n} (A is {n}x{n}, D is {p}x{m})")
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(outputs, inputs)."""
        return _shape(self.D)

    def to_state_space(self) -> StateSpace:
        p, m = _shape(self.D)
        n = len(self.A)
        return StateSpace(
            np.asarray(self.A, dtype=float).reshape(n, n),
            np.asarray(self.B, dtype=float).reshape(n, m),
            np.asarray(self.C, dtype=float).reshape(p, n),
            np.asarray(self.D, dtype=float).reshape(p, m),
            self.dt,
            self.name,
        )


class CancellationWarning(UserWarning):
    """Common pole-zero factors of a transfer function were cancelled in its realization."""


Coefficients = list[float]
# a p×m transfer matrix: entry (i, j) is num[i][j] / den[i][j]
CoefficientMatrix = list[list[list[float]]]


def _coefficient_list(v: Any, where: str) -> list[float]:
    if not isinstance(v, list):
        raise ValueError(f"{where} must be a list of coefficients")
    if len(v) > MAX_STATES + 1:
        raise ValueError(
            f"{where} has {len(v)} coefficients; at most {MAX_STATES + 1} "
            f"(degree {MAX_STATES}) are supported"
        )
    fast = _finite_numbers(v)
    if fast is not None:
        return fast
    return [_finite_number(x, f"{where}[{i}]") for i, x in enumerate(v)]


def _nested(v: Any, where: str, leaf: Any) -> Any:
    """A flat list (SISO) through ``leaf``, or a p×m matrix of them, sizes checked first."""
    if not isinstance(v, list):
        raise ValueError(f"{where} must be a list (SISO) or a p×m matrix of lists")
    if not v or not isinstance(v[0], list) or not (not v[0] or isinstance(v[0][0], list)):
        return leaf(v, where)
    if len(v) > MAX_CHANNELS:
        raise ValueError(f"{where} has {len(v)} rows; at most {MAX_CHANNELS} outputs")
    out = []
    for i, row in enumerate(v):
        if not isinstance(row, list) or len(row) != len(v[0]) or not row:
            raise ValueError(f"{where}[{i}] must be a row of {len(v[0]) or 'at least 1'} entries")
        if len(row) > MAX_CHANNELS:
            raise ValueError(f"{where}[{i}] has {len(row)} entries; at most {MAX_CHANNELS} inputs")
        out.append([leaf(x, f"{where}[{i}][{j}]") for j, x in enumerate(row)])
    return out


def _is_matrix(v: list[Any]) -> bool:
    return bool(v) and isinstance(v[0], list)


def _matrix_of(v: Any, shape: tuple[int, int]) -> list[list[Any]]:
    """``v`` as a p×m matrix: a flat value is shared by every entry (SISO: the one entry)."""
    if isinstance(v, list) and _is_matrix(v):
        return v
    return [[v] * shape[1] for _ in range(shape[0])]


# the validation context of a document read back from the database: it passed every check
# when it was stored, so the costly transfer-matrix check (a normalization of every entry:
# half the time of loading a 20,000-controller campaign's spec) is not run again
STORED = {"stored": True}


def _stored(info: ValidationInfo) -> bool:
    return bool(info.context and info.context.get("stored"))


def _check_transfer_matrix(
    num: list[list[list[float]]], den: list[list[list[float]]], what: str
) -> None:
    from ccert.workers.realization import RealizationError, normalized_entry

    p, m = len(num), len(num[0])
    if (len(den), len(den[0])) != (p, m):
        raise ValueError(f"{what}: den is {len(den)}x{len(den[0])}, num is {p}x{m}")
    total = 0
    for i in range(p):
        for j in range(m):
            try:
                _, d = normalized_entry(num[i][j], den[i][j])
            except RealizationError as err:
                where = f"entry ({i}, {j}): " if p * m > 1 else ""
                raise ValueError(f"{where}{err}") from None
            total += d.size - 1
    if total > MAX_STATES:
        raise ValueError(
            f"the denominators have total degree {total}; at most {MAX_STATES} are supported"
        )


class TFSystem(_SystemBase):
    """Transfer function, coefficients in descending powers of s or z.

    SISO: ``num`` and ``den`` are coefficient lists.  MIMO (p×m): ``num[i][j]`` is entry
    (i, j)'s numerator, as python-control and MATLAB write it, and ``den`` is either the same
    shape or one list, the common denominator of every entry.
    """

    type: Literal["tf"]
    num: Coefficients | CoefficientMatrix
    den: Coefficients | CoefficientMatrix

    @field_validator("num", "den", mode="before")
    @classmethod
    def _finite(cls, v: Any, info: Any) -> Any:
        return _nested(v, info.field_name, _coefficient_list)

    @model_validator(mode="after")
    def _proper(self, info: ValidationInfo) -> TFSystem:
        if _is_matrix(self.den) and not _is_matrix(self.num):
            raise ValueError("den is a matrix but num is one list: give num as a p×m matrix")
        if not _stored(info):
            num, den = self.entries()
            _check_transfer_matrix(num, den, "tf")
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(outputs, inputs)."""
        num: list[Any] = self.num
        return (len(num), len(num[0])) if _is_matrix(num) else (1, 1)

    def entries(self) -> tuple[list[list[list[float]]], list[list[list[float]]]]:
        """(num, den) as p×m matrices of coefficient lists."""
        shape = self.shape
        return _matrix_of(self.num, shape), _matrix_of(self.den, shape)

    def to_state_space(self) -> StateSpace:
        """A minimal realization (a static gain has no states), warning of cancellations."""
        num, den = self.entries()
        return _realize(num, den, self.dt, self.name)


Root = float | tuple[float, float]  # a real root, or [re, im]


def _root(x: Any, where: str) -> Root:
    if isinstance(x, list):
        if len(x) != 2:
            raise ValueError(f"{where} must be a number or a [re, im] pair")
        return (_finite_number(x[0], f"{where}[0]"), _finite_number(x[1], f"{where}[1]"))
    return _finite_number(x, where)


def _root_list(v: Any, where: str) -> list[Root]:
    if not isinstance(v, list):
        raise ValueError(f"{where} must be a list of roots")
    if len(v) > MAX_STATES:
        raise ValueError(f"{where} has {len(v)} roots; at most {MAX_STATES} are supported")
    return [_root(x, f"{where}[{i}]") for i, x in enumerate(v)]


def _is_root_matrix(v: list[Any]) -> bool:
    # a SISO list may hold [re, im] pairs; a matrix's entries are lists of roots
    return bool(v) and isinstance(v[0], list) and (not v[0] or isinstance(v[0][0], list))


class ZPKSystem(_SystemBase):
    """Zeros, poles and gain: k·∏(s − z_i)/∏(s − p_i).

    SISO: ``z`` and ``p`` are lists of roots and ``k`` a number.  A complex root is written
    ``[re, im]`` and comes with its conjugate.  MIMO (p×m): ``z[i][j]`` and ``p[i][j]`` are
    entry (i, j)'s roots and ``k`` is the p×m matrix of gains.
    """

    type: Literal["zpk"]
    z: list[Root] | list[list[list[Root]]]
    p: list[Root] | list[list[list[Root]]]
    k: float | Matrix

    @field_validator("z", "p", mode="before")
    @classmethod
    def _roots(cls, v: Any, info: Any) -> Any:
        if isinstance(v, list) and _is_root_matrix(v):
            return _nested(v, info.field_name, _root_list)
        return _root_list(v, info.field_name)

    @field_validator("k", mode="before")
    @classmethod
    def _gain(cls, v: Any) -> Any:
        if isinstance(v, list):
            return _check_finite_matrix(v, "k")
        return _finite_number(v, "k")

    @model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> ZPKSystem:
        mimo = [_is_root_matrix(self.z), _is_root_matrix(self.p), isinstance(self.k, list)]
        if any(mimo) and not all(mimo):
            raise ValueError("z, p and k must all be SISO (lists and a number) or all p×m")
        if all(mimo):
            shapes = {_shape(self.z), _shape(self.p), _shape(self.k)}  # type: ignore[arg-type]
            if len(shapes) > 1:
                raise ValueError(
                    "z, p and k must have one shape: " + ", ".join(f"{a}x{b}" for a, b in shapes)
                )
        if not _stored(info):
            num, den = self.entries()
            _check_transfer_matrix(num, den, "zpk")
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(outputs, inputs)."""
        return _shape(self.k) if isinstance(self.k, list) else (1, 1)

    def entries(self) -> tuple[list[list[list[float]]], list[list[list[float]]]]:
        """(num, den) of every entry, as p×m matrices of coefficient lists."""
        from ccert.workers.realization import RealizationError, zpk_to_tf

        p, m = self.shape
        z: list[list[Any]] = self.z if _is_root_matrix(self.z) else [[self.z]]  # type: ignore[assignment]
        poles: list[list[Any]] = self.p if _is_root_matrix(self.p) else [[self.p]]  # type: ignore[assignment]
        k = self.k if isinstance(self.k, list) else [[self.k]]
        num: list[list[list[float]]] = []
        den: list[list[list[float]]] = []
        for i in range(p):
            nr, dr = [], []
            for j in range(m):
                try:
                    a, b = zpk_to_tf(_complex(z[i][j]), _complex(poles[i][j]), k[i][j])
                except RealizationError as err:
                    where = f"entry ({i}, {j}): " if p * m > 1 else ""
                    raise ValueError(f"{where}{err}") from None
                nr.append(a.tolist())
                dr.append(b.tolist())
            num.append(nr)
            den.append(dr)
        return num, den

    def to_state_space(self) -> StateSpace:
        """A minimal realization, warning of cancelled pole-zero pairs."""
        num, den = self.entries()
        return _realize(num, den, self.dt, self.name)


def _complex(roots: list[Root]) -> list[complex]:
    return [complex(r[0], r[1]) if isinstance(r, tuple) else complex(r) for r in roots]


def _realize(
    num: list[list[list[float]]], den: list[list[list[float]]], dt: float | None, name: str | None
) -> StateSpace:
    import warnings

    from ccert.workers.realization import tf_realization

    r = tf_realization(num, den, dt, name)
    for c in r.cancelled:
        warnings.warn(f"{name or 'transfer function'}: {c.describe()}", CancellationWarning, 3)
    return r.system


System = Annotated[SSSystem | TFSystem | ZPKSystem, Field(discriminator="type")]


def from_state_space(G: StateSpace, name: str | None = None) -> SSSystem:
    """The wire form of a StateSpace."""
    return SSSystem(
        type="ss",
        A=G.A.tolist(),
        B=G.B.tolist(),
        C=G.C.tolist(),
        D=G.D.tolist(),
        dt=G.dt,
        name=name if name is not None else G.name,
    )
