"""Read and write test records (NPZ, or CSV + JSON) and designs (JSON).

Writes are atomic (temporary file, then rename), so nothing is half-stored;
reads validate everything before returning.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from .documents import SchemaError, format_validation_error, read_document
from .excitation_design import ExcitationDesignModel
from .record_meta import FloatArray, RecordError, RecordMeta, validate_arrays


@dataclass(frozen=True)
class ValidatedRecord:
    """A validated record: metadata and arrays (experiments, samples, channels)."""

    meta: RecordMeta
    injected: FloatArray
    y: FloatArray
    u: FloatArray

    @property
    def measured(self) -> FloatArray:
        """z = [y; u]."""
        return np.asarray(np.concatenate([self.y, self.u], axis=2), dtype=float)


def make_record(
    meta: RecordMeta, injected: FloatArray, y: FloatArray, u: FloatArray
) -> ValidatedRecord:
    try:
        validate_arrays(meta, injected, y, u)
    except RecordError as exc:
        raise SchemaError(str(exc)) from None
    return ValidatedRecord(
        meta, np.asarray(injected, float), np.asarray(y, float), np.asarray(u, float)
    )


def _atomic_write(path: Path, write: object) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)  # type: ignore[operator]
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_record(rec: ValidatedRecord, path: str | Path) -> None:
    """NPZ with arrays injected, y, u, time and the JSON metadata in ``meta``."""
    L = rec.injected.shape[1]
    t = np.arange(L) * rec.meta.dt

    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                injected=rec.injected,
                y=rec.y,
                u=rec.u,
                time=t,
                meta=np.array(rec.meta.model_dump_json()),
            )

    _atomic_write(Path(path), w)


def load_record(path: str | Path) -> ValidatedRecord:
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in ("injected", "y", "u", "meta") if k not in z.files]
            if missing:
                raise SchemaError(f"{p}: missing array(s) {', '.join(missing)}")
            meta_txt = str(z["meta"])
            arrs = {k: np.asarray(z[k], dtype=float) for k in ("injected", "y", "u")}
            time = np.asarray(z["time"], dtype=float) if "time" in z.files else None
    except (OSError, ValueError) as exc:
        if isinstance(exc, SchemaError):
            raise
        raise SchemaError(f"{p}: cannot read NPZ record: {exc}") from None
    try:
        meta = RecordMeta.model_validate_json(meta_txt)
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, f"{p}: meta")) from None
    try:
        validate_arrays(meta, arrs["injected"], arrs["y"], arrs["u"], time)
    except RecordError as exc:
        raise SchemaError(f"{p}: {exc}") from None
    return ValidatedRecord(meta, arrs["injected"], arrs["y"], arrs["u"])


def save_record_csv(rec: ValidatedRecord, path: str | Path) -> None:
    """CSV: columns experiment, time, injected…, y…, u…; metadata in ``<path>.json``."""
    p = Path(path)
    q, L, _ = rec.injected.shape
    t = np.arange(L) * rec.meta.dt
    rows = []
    for e in range(q):
        rows.append(np.column_stack([np.full(L, e), t, rec.injected[e], rec.y[e], rec.u[e]]))
    data = np.vstack(rows)
    names = [
        "experiment",
        "time",
        *rec.meta.injected_names,
        *rec.meta.output_names,
        *rec.meta.input_names,
    ]

    def w(tmp: str) -> None:
        np.savetxt(tmp, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")

    _atomic_write(p, w)
    _atomic_write(
        p.with_suffix(p.suffix + ".json"),
        lambda tmp: Path(tmp).write_text(rec.meta.model_dump_json(indent=1)),
    )


def load_record_csv(path: str | Path) -> ValidatedRecord:
    p = Path(path)
    raw = read_document(p.with_suffix(p.suffix + ".json"))
    try:
        meta = RecordMeta.model_validate(raw)
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, str(p))) from None
    try:
        data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise SchemaError(f"{p}: cannot parse CSV: {exc}") from None
    p_, m_ = len(meta.output_names), len(meta.input_names)
    if data.shape[1] != 2 + 2 * (p_ + m_):
        raise SchemaError(f"{p}: {data.shape[1]} columns, expected {2 + 2 * (p_ + m_)}")
    exps = np.unique(data[:, 0]).astype(int)
    blocks = [data[data[:, 0] == e] for e in exps]
    if len({b.shape[0] for b in blocks}) != 1:
        raise SchemaError(f"{p}: experiments have different lengths")
    arr = np.stack(blocks)
    w = arr[:, :, 2 : 2 + p_ + m_]
    y = arr[:, :, 2 + p_ + m_ : 2 + 2 * p_ + m_]
    u = arr[:, :, 2 + 2 * p_ + m_ :]
    try:
        validate_arrays(meta, w, y, u, arr[0, :, 1])
    except RecordError as exc:
        raise SchemaError(f"{p}: {exc}") from None
    return ValidatedRecord(meta, w, y, u)


def save_design(m: ExcitationDesignModel, path: str | Path) -> None:
    _atomic_write(Path(path), lambda tmp: Path(tmp).write_text(m.model_dump_json(indent=1)))


def load_design(path: str | Path) -> ExcitationDesignModel:
    p = Path(path)
    raw = read_document(p)
    try:
        return ExcitationDesignModel.model_validate(raw)
    except ValidationError as err:
        raise SchemaError(format_validation_error(err, str(p))) from None


def save_design_timeseries(m: ExcitationDesignModel, s: FloatArray, path: str | Path) -> None:
    """The design's injected time series ``s`` (experiments, N_r + K·N samples, channels:
    ``ccert.workers.excitation.signals(design, include_pre=True)``), NPZ or CSV."""
    t = np.arange(-m.n_pre, m.n_period * m.periods) * m.dt
    if s.shape[:2] != (len(m.Q[0]), t.size):
        raise ValueError(f"signals: shape {s.shape} does not match the design's {t.size} samples")
    p = Path(path)
    names = [c.name for c in m.channels]
    if p.suffix.lower() == ".csv":
        rows = [np.column_stack([np.full(t.size, e), t, s[e]]) for e in range(s.shape[0])]
        hdr = ",".join(["experiment", "time", *names])
        _atomic_write(
            p,
            lambda tmp: np.savetxt(
                tmp, np.vstack(rows), delimiter=",", header=hdr, comments="", fmt="%.17g"
            ),
        )
    else:

        def w(tmp: str) -> None:
            with open(tmp, "wb") as f:
                np.savez(
                    f,
                    time=t,
                    signals=s,
                    channel_names=np.array(names),
                    dt=np.array(m.dt),
                    design=np.array(json.dumps(m.model_dump())),
                )

        _atomic_write(p, w)
