"""Reading system and controller-set files: JSON, YAML and MATLAB .mat.

Every failure is a :class:`SchemaError` with a one-line message that names
the file and the offending field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel, TypeAdapter, ValidationError

from ccert.workers.lti import StateSpace

from .controllers import ControllerSet
from .lti import SSSystem, System, TFSystem, ZPKSystem

if TYPE_CHECKING:
    from .campaign import Campaign


class SchemaError(ValueError):
    """Bad input: the message is one line and names what is wrong."""


M = TypeVar("M", bound=BaseModel)

_system_adapter: TypeAdapter[SSSystem | TFSystem | ZPKSystem] = TypeAdapter(System)


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line: ``source: field.path: message`` (first error, count of the rest)."""
    errors = err.errors(include_url=False)
    # In a union the first branch's complaint is often irrelevant ("should be
    # 'none'"); our own validators' messages (value_error) say what is wrong.
    ours = [e for e in errors if e["type"] == "value_error"]
    # else the deepest complaint: inside the branch that matched the data's shape (e.g.
    # ``controllers.kp.0.0: not a number``), not "controllers: should be a list"
    first = ours[0] if ours else max(errors, key=lambda e: len(e["loc"]))
    loc = ".".join(str(x) for x in first["loc"] if not _is_union_tag(x))
    if first["type"] in ("union_tag_invalid", "union_tag_not_found"):
        loc = f"{loc}.type" if loc else "type"
    msg = first["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    where = f"{source}: " if source else ""
    return f"{where}{loc + ': ' if loc else ''}{msg}{more}"


_MODEL_NAMES = {
    "SSSystem",
    "TFSystem",
    "ZPKSystem",
    "ControllerEntry",
    "TFFamily",
    "PIFamily",
    "DiagonalScaling",
    "ss",
    "tf",
    "zpk",
}


def _is_union_tag(x: object) -> bool:
    """Location parts pydantic adds for union branches, not fields the user wrote."""
    return isinstance(x, str) and (x in _MODEL_NAMES or "[" in x)


def reject_json_constant(token: str) -> float:
    """``json.loads(..., parse_constant=...)``: refuse NaN, Infinity and -Infinity.

    Python's json accepts them; JSON (and every ccert format) does not."""
    raise SchemaError(f"non-finite number {token} is not allowed")


def _key_path(path: str, key: object) -> str:
    k = str(key)
    plain = k and all(ch.isalnum() or ch in "_-" for ch in k)
    return f"{path}.{k}" if plain else f"{path}[{k!r}]"


_SCALARS = frozenset({str, int, bool, type(None)})
_LEAVES = _SCALARS | {float}


def _has_nonfinite(data: Any) -> bool:
    """Is there a NaN or ±inf anywhere?  A long list is checked in C where it can be: a list
    of numbers by ``fsum`` (finite sum ⇒ every element finite), a list of strings, integers,
    booleans and nulls by the set of its element types."""
    isfinite, fsum = math.isfinite, math.fsum
    if isinstance(data, float):
        return not isfinite(data)
    stack: list[Any] = [data]
    while stack:
        x = stack.pop()
        if isinstance(x, list) and len(x) > 32:  # (for a short list the loop is cheaper)
            try:
                if isfinite(fsum(x)):
                    continue
            except (TypeError, OverflowError):  # not all numbers, or finite but huge
                pass
            if _SCALARS.issuperset(map(type, x)):
                continue
        for v in x.values() if isinstance(x, dict) else x if isinstance(x, list) else ():
            if isinstance(v, float):
                if not isfinite(v):
                    return True
            elif isinstance(v, dict | list):
                stack.append(v)
    return False


def find_nonfinite(data: Any) -> tuple[str, float] | None:
    """The first NaN or ±inf in decoded JSON/YAML data: (path such as ``a.b[2]``, value).

    YAML's ``.nan``/``.inf`` and json's NaN constants decode to floats that no ccert format
    may carry; the path names where the user wrote one (odd keys are quoted).
    """
    if not _has_nonfinite(data):  # the common case, without building a path per node
        return None
    stack: list[tuple[Any, str]] = [(data, "")]
    while stack:
        x, path = stack.pop()
        if isinstance(x, float) and not math.isfinite(x):
            return path.lstrip(".") or "value", x
        if isinstance(x, dict):
            stack.extend((v, _key_path(path, k)) for k, v in x.items())
        elif isinstance(x, list):
            stack.extend((v, f"{path}[{k}]") for k, v in enumerate(x))
    return None


def json_shape_error(data: Any, max_depth: int, max_containers: int) -> str | None:
    """Why decoded JSON is too deep (more than ``max_depth`` levels) or too branchy (more than
    ``max_containers`` arrays and objects), or None.  Level by level without recursion, and
    given up at the first excess (a long list of scalars is recognised in C)."""
    depth, seen = 0, 0
    level = [data] if isinstance(data, dict | list) else []
    while level:
        depth += 1
        seen += len(level)
        if depth > max_depth:
            return f"nested deeper than {max_depth} levels"
        if seen > max_containers:
            return f"more than {max_containers} arrays and objects"
        nxt: list[Any] = []
        for x in level:
            if isinstance(x, list) and len(x) > 32 and _LEAVES.issuperset(map(type, x)):
                continue
            for v in x.values() if isinstance(x, dict) else x:
                if isinstance(v, dict | list):
                    nxt.append(v)
            if len(nxt) > max_containers:
                return f"more than {max_containers} arrays and objects"
        level = nxt
    return None


def read_document(path: str | Path) -> Any:
    """Parse a JSON or YAML file into plain Python data."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SchemaError(f"{p}: cannot read file: {exc.strerror}") from None
    if p.suffix.lower() == ".json":
        try:
            return json.loads(text, parse_constant=reject_json_constant)
        except SchemaError as exc:
            raise SchemaError(f"{p}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise SchemaError(f"{p}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    import yaml  # on first use: `ccert gaps set.json` starts faster without it

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise SchemaError(f"{p}: invalid YAML{where}") from None


def parse_system(data: Any, source: str = "") -> StateSpace:
    """Validate wire data as an lti/1 system and return its state space."""
    if not isinstance(data, dict):
        raise SchemaError(f"{source + ': ' if source else ''}a system must be a JSON object")
    if "type" not in data:
        raise SchemaError(
            f'{source + ": " if source else ""}type: missing (expected "ss", "tf" or "zpk")'
        )
    if not isinstance(data["type"], str):  # (a nested value as the tag would reach pydantic)
        raise SchemaError(f'{source + ": " if source else ""}type: must be "ss", "tf" or "zpk"')
    try:
        model = _system_adapter.validate_python(data)
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, source)) from None
    return model.to_state_space()


def load_system(path: str | Path) -> StateSpace:
    """A system from .json, .yaml/.yml or a MATLAB .mat file."""
    p = Path(path)
    if p.suffix.lower() == ".mat":
        return _load_mat(p)
    return parse_system(read_document(p), str(p))


def load_controller_set(path: str | Path) -> tuple[list[str], list[StateSpace]]:
    """Ids and state spaces of a ``{"controllers": [...]}`` file."""
    p = Path(path)
    data = read_document(p)
    try:
        cs = ControllerSet.model_validate(data)
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, str(p))) from None
    return [e.id for e in cs.controllers], [e.system.to_state_space() for e in cs.controllers]


def _mat_coefficients(v: Any, what: str, p: Path, roots: bool = False) -> Any:
    """A .mat variable as JSON lists: a row vector (SISO) or a p×m cell array of them."""
    import numpy as np

    def row(x: Any) -> list[Any]:
        a = np.asarray(x)
        if not np.issubdtype(a.dtype, np.number):
            raise SchemaError(f"{p}: {what}: must hold numeric vectors")
        a = a.ravel()
        if roots and np.iscomplexobj(a):
            return [[float(z.real), float(z.imag)] if z.imag else float(z.real) for z in a]
        if np.iscomplexobj(a):
            raise SchemaError(f"{p}: {what}: must be real")
        return [float(x) for x in a.astype(float)]

    a = np.asarray(v)
    if a.dtype == object:  # a MATLAB cell array, p×m
        cells = np.atleast_2d(a)
        return [[row(c) for c in r] for r in cells]
    return row(a)


def _load_mat(p: Path) -> StateSpace:
    """MATLAB .mat with variables A, B, C, D, or num and den, or z, p and k, and optionally
    Ts (0: continuous).  num/den (and z/p) are row vectors for SISO or p×m cell arrays of
    row vectors, as MATLAB's ``tfdata`` and ``zpkdata`` return them."""
    import numpy as np
    import scipy.io

    try:
        raw = scipy.io.loadmat(p)
    except (OSError, ValueError, NotImplementedError, scipy.io.matlab.MatReadError) as exc:
        raise SchemaError(f"{p}: cannot read MATLAB file: {exc}") from None
    data: dict[str, Any]
    if "num" in raw or "den" in raw:
        if not ("num" in raw and "den" in raw):
            raise SchemaError(f"{p}: give both num and den")
        data = {
            "type": "tf",
            "num": _mat_coefficients(raw["num"], "num", p),
            "den": _mat_coefficients(raw["den"], "den", p),
        }
    elif "z" in raw or "p" in raw or "k" in raw:
        if not all(x in raw for x in ("z", "p", "k")):
            raise SchemaError(f"{p}: give z, p and k together")
        k = np.asarray(raw["k"])
        if not np.issubdtype(k.dtype, np.number) or np.iscomplexobj(k):
            raise SchemaError(f"{p}: k: must be a real numeric matrix")
        z = _mat_coefficients(raw["z"], "z", p, roots=True)
        mimo = k.size > 1 or np.asarray(raw["z"]).dtype == object
        data = {
            "type": "zpk",
            "z": z,
            "p": _mat_coefficients(raw["p"], "p", p, roots=True),
            "k": np.atleast_2d(k.astype(float)).tolist() if mimo else float(k.ravel()[0]),
        }
    elif "D" in raw:
        data = {"type": "ss"}
        for key in ("A", "B", "C", "D"):
            if key in raw:
                v = np.asarray(raw[key])
                if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
                    raise SchemaError(f"{p}: {key}: must be a real numeric matrix")
                data[key] = np.atleast_2d(v.astype(float)).tolist() if v.size else []
        data.setdefault("A", [])
    else:
        raise SchemaError(
            f"{p}: no system found: expected variables A, B, C, D (or num and den, or z, p "
            "and k) and optionally Ts"
        )
    ts = raw.get("Ts")
    if ts is not None:
        tsv = float(np.asarray(ts, dtype=float).ravel()[0])
        if tsv == -1.0:
            raise SchemaError(
                f"{p}: Ts: -1 (unspecified sample time) is not accepted; "
                "give the sample time in seconds"
            )
        data["dt"] = None if tsv == 0.0 else tsv
    return parse_system(data, str(p))


def load_campaign(path: str | Path) -> Campaign:
    """A campaign specification from JSON or YAML (validated, families expanded lazily)."""
    p = Path(path)
    data = read_document(p)
    return parse_campaign(data, str(p))


def parse_campaign(data: Any, source: str = "") -> Campaign:
    from .campaign import Campaign  # on first use (start-up of the commands without one)

    if not isinstance(data, dict):
        raise SchemaError(f"{source + ': ' if source else ''}a campaign must be a JSON object")
    try:
        c = Campaign.model_validate(data)
        c.controller_set()  # ids unique, sizes and dt consistent, family expandable
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, source)) from None
    return c
