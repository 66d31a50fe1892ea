"""service/encoding.py: one plain-JSON form of evidence numbers, used by the service, the
report data and the certificate (the certificate once kept a copy that wrote NaN as "-inf")."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from ccert.schemas.documents import load_campaign, load_system
from ccert.service.certificate import build_certificate
from ccert.service.encoding import enc, jsonable
from ccert.service.offline import run_campaign
from tests.conftest import EXAMPLES


def test_jsonable_maps_nan_to_null_and_infinities_to_strings() -> None:
    x = {"a": math.nan, "b": [math.inf, -math.inf, np.float64(0.5)], 3: np.arange(2)}
    assert jsonable(x) == {"a": None, "b": ["inf", "-inf", 0.5], "3": [0, 1]}
    assert enc(1.5) == 1.5 and enc(math.inf) == "inf" and enc(-math.inf) == "-inf"
    assert isinstance(jsonable(np.float64(0.25)), float)


def test_certificate_evidence_writes_nan_as_null_not_minus_inf() -> None:
    campaign = load_campaign(EXAMPLES / "park_siso_campaign.json").model_copy(update={"alpha": 0.3})
    truth = load_system(EXAMPLES / "park_siso_plant_true.json")
    run = run_campaign(campaign, truth)
    j = min(run.final.decisions)
    d = run.final.decisions[j]
    odd = dataclasses.replace(d, evidence={**d.evidence, "probe": math.nan, "edge": math.inf})
    run.final.decisions[j] = odd
    doc = build_certificate(run, campaign, truth)
    text = json.dumps(doc, allow_nan=False)  # a certificate is strict JSON
    ev = next(x for x in json.loads(text)["decisions"] if x["controller"] == run.ids[j])
    assert ev["evidence"]["probe"] is None
    assert ev["evidence"]["edge"] == "inf"
