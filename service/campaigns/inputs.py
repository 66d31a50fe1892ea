"""Request bodies of the campaign service, parsed or refused with one line naming the field."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from ccert.schemas.bounds_upload import MAX_NAME, BoundsUpload
from ccert.schemas.documents import find_nonfinite, format_validation_error
from ccert.schemas.record_upload import RecordUpload

from ..errors import BadInput

MAX_CONTROLLERS = 20_000

__all__ = [
    "MAX_CONTROLLERS",
    "MAX_NAME",
    "is_record_upload",
    "parse_test_result",
    "parse_test_upload",
    "reject_nonfinite",
]


def reject_nonfinite(data: Any, where: str) -> None:
    """Refuse NaN and ±inf anywhere in decoded JSON (Python's json accepts them)."""
    found = find_nonfinite(data)
    if found is not None:
        raise BadInput(f"{where}: {found[0]}: non-finite number {found[1]} is not allowed")


def parse_test_result(data: Any) -> BoundsUpload:
    reject_nonfinite(data, "test result")
    try:
        return BoundsUpload.model_validate(data)
    except ValidationError as err:
        raise BadInput(format_validation_error(err, "test result")) from None


def parse_test_upload(data: Any) -> RecordUpload:
    """A raw-record upload (``test-upload/1``); NaN/inf are refused outside the arrays here
    and inside them by the record's validation (naming the array)."""
    if isinstance(data, RecordUpload):
        return data
    if isinstance(data, dict):
        reject_nonfinite({k: v for k, v in data.items() if k != "record"}, "test record")
        rec = data.get("record")
        if isinstance(rec, dict):
            reject_nonfinite(rec.get("meta"), "test record: record.meta")
    try:
        return RecordUpload.model_validate(data)
    except ValidationError as err:
        raise BadInput(format_validation_error(err, "test record")) from None


def is_record_upload(data: Any) -> bool:
    """Does a ``POST /campaigns/{id}/tests`` body carry a raw record (not bounds)?"""
    return isinstance(data, RecordUpload) or (isinstance(data, dict) and "record" in data)
