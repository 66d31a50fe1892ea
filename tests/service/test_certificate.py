"""Certificates: every produced certificate verifies; any altered number is caught."""

from __future__ import annotations

import copy
import json
import random
from pathlib import Path

import pytest

from ccert.service.certificate import build_certificate, digest, verify_certificate


@pytest.fixture(scope="module")
def cert(park_run, park_campaign):
    """The certificate of Park's SISO campaign at α = 0.3 (the session's offline run)."""
    campaign, truth = park_campaign
    doc = build_certificate(park_run, campaign, truth)
    return json.loads(json.dumps(doc))  # exactly what a file holds


# Each altered certificate costs a full verification (every test re-run): the default suite
# checks the first part of each seeded sample, the slow suite the rest of it.
SPLIT = [pytest.param("first", id="first"), pytest.param("rest", id="rest", marks=pytest.mark.slow)]


def part(sample, which, n_first):
    return sample[:n_first] if which == "first" else sample[n_first:]


def test_certificate_verifies(cert):
    rep = verify_certificate(cert)
    assert rep.ok, rep.failures[:5]
    assert rep.checked > 100
    kinds = {d["inequality"].split(":")[0] for d in cert["decisions"]}
    assert "Park (2.16)" in kinds  # sup-based certifications are present


def _numeric_paths(x, path=()):
    if isinstance(x, bool):
        return
    if isinstance(x, int | float):
        yield path
    elif isinstance(x, dict):
        for k, v in x.items():
            if k not in ("software",):
                yield from _numeric_paths(v, (*path, k))
    elif isinstance(x, list):
        for k, v in enumerate(x):
            yield from _numeric_paths(v, (*path, k))


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def _set(doc, path, value):
    for p in path[:-1]:
        doc = doc[p]
    doc[path[-1]] = value


def _alter(v):
    return v * 1.01 + 1e-3 if isinstance(v, float) else v + 1


@pytest.mark.parametrize("which", SPLIT)
def test_any_altered_number_is_rejected(cert, which):
    paths = list(_numeric_paths(cert))
    rng = random.Random(7)
    for path in part(rng.sample(paths, 40), which, 10):
        doc = copy.deepcopy(cert)
        _set(doc, path, _alter(_get(doc, path)))
        assert not verify_certificate(doc).ok, path


EVIDENCE = [
    "b_lower",
    "b_upper",
    "nugap_upper",
    "kappa_at_omega",
    "band_lower",
    "point_upper",
    "certify_level",
    "reject_level",
    "alpha",
    "b_lower_implied",
]


@pytest.mark.parametrize("which", SPLIT)
def test_altered_evidence_fails_recomputation_even_if_resealed(cert, which):
    """Recomputation, not only the digest, catches altered evidence (the seeded sample of
    60: at least 20 alterations checked, 5 of them among the first 12)."""
    paths = [
        p
        for p in _numeric_paths(cert)
        if any(str(k) in EVIDENCE for k in p) or p[:1] == ("controllers",)
    ]
    rng = random.Random(11)
    checked = 0
    for path in part(rng.sample(paths, min(60, len(paths))), which, 12):
        # an altered controller coefficient only matters if a decision used it
        if path[0] == "controllers":
            cid = cert["controllers"][path[1]]["id"]
            used = any(
                cid == d["controller"] or cid in json.dumps(d["evidence"])
                for d in cert["decisions"]
            ) or any(cid == t["controller"] for t in cert["tests"])
            if not used:
                continue
        doc = copy.deepcopy(cert)
        old = _get(doc, path)
        _set(doc, path, _alter(old))
        doc["digest"] = digest(doc)
        assert not verify_certificate(doc).ok, path
        checked += 1
    assert checked >= (5 if which == "first" else 15)


def test_altered_status_or_inequality_is_rejected(cert):
    doc = copy.deepcopy(cert)
    d = next(d for d in doc["decisions"] if d["status"] == "rejected")
    d["status"] = "certified"
    doc["digest"] = digest(doc)
    assert not verify_certificate(doc).ok
    doc = copy.deepcopy(cert)
    doc["decisions"][0]["inequality"] = "trust me"
    doc["digest"] = digest(doc)
    assert not verify_certificate(doc).ok
    doc = copy.deepcopy(cert)
    doc["format"] = "other"
    assert not verify_certificate(doc).ok


@pytest.mark.background("certify_park")  # ccert certify ... --certificate cert.json --json
def test_cli_certify_and_verify(tmp_path, background):
    import shutil
    import subprocess
    import sys

    p = background.need("certify_park")
    assert p.returncode == 0, p.stderr
    out = tmp_path / "cert.json"
    shutil.copy(Path(p.args[p.args.index("--certificate") + 1]), out)
    s = json.loads(p.stdout)
    assert set(s) >= {"tests", "tested", "certified", "rejected", "undecided", "alpha", "strategy"}
    assert s["strategy"] == "park" and s["tests"] == len(s["tested"])
    assert all("b_lower" in v and "status" in v for v in s["controllers"].values())
    v = subprocess.run(
        [sys.executable, "-m", "ccert", "verify", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert v.returncode == 0 and json.loads(v.stdout)["verified"] is True
    doc = json.loads(out.read_text())
    doc["tests"][0]["b_lower"] *= 1.5
    out.write_text(json.dumps(doc))
    v = subprocess.run(
        [sys.executable, "-m", "ccert", "verify", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert v.returncode != 0 and "REJECTED" in v.stdout
