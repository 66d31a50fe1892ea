"""Export the JSON Schemas of the file formats: ``python -m ccert.schemas.export [DIR]``.

The exported files live in schemas/json/ and are checked against the
models by the test suite, so they cannot drift.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter

from .campaign import Campaign
from .certificate import Certificate
from .controllers import ControllerSet
from .excitation_design import ExcitationDesignModel
from .lab_stream import LabBatch, LabFinish, LabOpen, LabReply, LiveView
from .lti import System
from .messages import (
    ClaimReply,
    ClaimRequest,
    HeartbeatReply,
    HeartbeatRequest,
    ResultAck,
    ResultSubmission,
)
from .record_meta import RecordMeta
from .record_upload import RecordUpload

JSON_DIR = Path(__file__).resolve().parent / "json"


def schemas() -> dict[str, dict[str, Any]]:
    """File name → JSON Schema document."""
    lti = TypeAdapter(System).json_schema()
    lti["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    lti["title"] = "ccert LTI system (lti/1)"
    cs = ControllerSet.model_json_schema()
    # an entry may also be a bare system (named by its "name" or position)
    system_ref = cs["$defs"]["ControllerEntry"]["properties"]["system"]
    cs["properties"]["controllers"]["items"] = {
        "anyOf": [
            {"$ref": "#/$defs/ControllerEntry"},
            {k: v for k, v in system_ref.items() if k != "title"},
        ]
    }
    cs["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    cs["title"] = "ccert controller set (v1)"
    camp = Campaign.model_json_schema()
    camp["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    camp["title"] = "ccert campaign (campaign/1)"
    out = {"lti-system.v1.json": lti, "controller-set.v1.json": cs, "campaign.v1.json": camp}
    # wire messages between coordinator and workers, and the test-data formats
    for name, model in (
        ("claim-request", ClaimRequest),
        ("claim-reply", ClaimReply),
        ("result-submission", ResultSubmission),
        ("result-ack", ResultAck),
        ("heartbeat-request", HeartbeatRequest),
        ("heartbeat-reply", HeartbeatReply),
        ("test-record-meta", RecordMeta),
        ("test-upload", RecordUpload),
        ("excitation-design", ExcitationDesignModel),
        ("lab-open", LabOpen),
        ("lab-batch", LabBatch),
        ("lab-finish", LabFinish),
        ("lab-reply", LabReply),
        ("live-view", LiveView),
    ):
        doc = model.model_json_schema()
        doc["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        out[f"{name}.v1.json"] = doc
    cert = Certificate.model_json_schema()
    cert["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    cert["title"] = "ccert certificate (ccert-certificate/2; /1 has no signature)"
    out["certificate.v2.json"] = cert
    return out


def render(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else JSON_DIR
    out.mkdir(parents=True, exist_ok=True)
    for name, doc in schemas().items():
        (out / name).write_text(render(doc))
        print(out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
