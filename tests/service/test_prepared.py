"""A ready campaign's prepared facts (service/campaigns/prepared.py) as loaded from the
database, on SQLite and PostgreSQL: the controllers' systems come back as their JSON text
and are parsed when used (``WireSystems``), equal to what was stored."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import Engine, select

from ccert.service.campaigns import precompute
from ccert.service.campaigns.prepared import WireSystems
from ccert.service.campaigns.service import CampaignService
from ccert.service.db import make_session_factory
from ccert.service.db.models import Controller
from tests.service.test_precompute_chunks import siso_spec, wait_ready


def test_wire_systems_parse_each_text_once_when_used() -> None:
    texts = [
        json.dumps({"type": "tf", "num": [k, 0.0], "den": [1.0, 0.5], "dt": 1.0}) for k in (1, 2, 3)
    ]
    w = WireSystems(texts)
    assert len(w) == 3 and w._parsed == [None, None, None]
    assert w[1]["num"] == [2, 0.0] and w._parsed[0] is None and w[1] is w[1]
    assert w[-1]["num"][0] == 3 and [s["num"][0] for s in w] == [1, 2, 3]
    assert [s["num"][0] for s in w[:2]] == [1, 2]
    with pytest.raises(IndexError):
        w[3]


def test_a_prepared_load_gives_the_stored_systems(engine: Engine) -> None:
    svc = CampaignService(make_session_factory(engine))
    svc.executor.start()
    try:
        spec = siso_spec(9, 2)
        spec["controllers"][4]["system"] = {
            "type": "ss",
            "A": [[0.5]],
            "B": [[1.0]],
            "C": [[0.25]],
            "D": [[0.1]],
            "dt": 1.0,
        }
        cid = svc.create_campaign(spec, "admin").id
        wait_ready(svc, cid)
        svc._prepared.clear()
        p = precompute._load_prepared(svc, cid)
        assert isinstance(p.systems, WireSystems)
        with svc.session_factory() as s:
            stored = list(
                s.scalars(
                    select(Controller.system)
                    .where(Controller.campaign_id == cid)
                    .order_by(Controller.index)
                )
            )
        assert [p.systems[k] for k in range(len(p.systems))] == stored
        assert p.systems[4]["type"] == "ss" and p.controllers[4].A.shape == (1, 1)
        # what GET /next and a test need work from it
        assert svc.next_test(cid, "admin").done is False
    finally:
        svc.executor.stop()
