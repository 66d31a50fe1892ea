"""Certificates: self-contained JSON evidence of every decision, and their verification.

``build_certificate`` writes the systems, the scaling, the test-derived
bounds (with what they were derived from), the decisions with their
evidence, and software versions.  ``verify_certificate`` recomputes every
number a decision rests on from the stored systems and test evidence —
exact ν-gaps, pointwise and band-wise κ, the test bounds — and re-checks
every inequality with the recomputed numbers.  Any mismatch fails.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np

from ccert.schemas.campaign import Campaign
from ccert.schemas.documents import parse_system
from ccert.schemas.lti import SSSystem, TFSystem, from_state_space
from ccert.workers.lti import StateSpace
from ccert.workers.margin import scale_controller, scale_plant
from ccert.workers.nugap import kappa, nugap

from .encoding import enc, jsonable
from .offline import CampaignRun, TruthLab, band_points, kappa_band_sups

FORMAT = "ccert-certificate/1"
# stored vs recomputed numbers must agree this closely (relative, plus absolute)
RTOL, ATOL = 1e-6, 1e-9


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("ccert", "numpy", "scipy", "slycot", "control", "pydantic"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _dec(x: float | str) -> float:
    return float(x)


def digest(doc: dict[str, Any]) -> str:
    """The sha256 of a certificate's canonical JSON without its ``digest`` field.

    Parameters
    ----------
    doc : dict
        The certificate document.

    Returns
    -------
    str
        Hex digest (unkeyed: it detects changes, it does not authenticate).
    """
    body = {k: v for k, v in doc.items() if k != "digest"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, ensure_ascii=False).encode()).hexdigest()


def build_certificate(
    run: CampaignRun,
    campaign: Campaign,
    truth: StateSpace | None,
    derivations: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The certificate of a finished run (tests from the simulated truth).

    Parameters
    ----------
    run : CampaignRun
        The finished run (facts, final plan, tests).
    campaign : Campaign
        Its spec (stored in the certificate so that it can be re-run).
    truth : StateSpace or None
        The simulated truth of exact tests; None when every test has a derivation.
    derivations : dict, optional
        test id → what its bounds were derived from when it is not the simulated truth
        (e.g. ``{"type": "test_record", ...}``: the record and its priors, see
        :func:`record_derivation`).

    Returns
    -------
    dict
        The certificate document (strict JSON), with its ``digest``.
    """
    cs = campaign.controller_set()
    by_test = {t.test_id: t for t in run.facts.tests}
    assert run.facts.band_edges is not None
    plant = campaign.plant
    assert isinstance(plant, SSSystem | TFSystem)
    tests = []
    for t in run.facts.tests:
        tests.append(
            {
                "test_id": t.test_id,
                "controller": run.ids[t.controller],
                "kind": t.kind,
                "stable": t.stable,
                "b_lower": t.b_lower,
                "b_upper": t.b_upper,
                "band_lower": None if t.band_lower is None else [float(x) for x in t.band_lower],
                "points": None if t.points is None else [float(x) for x in t.points],
                "point_upper": None if t.point_upper is None else [float(x) for x in t.point_upper],
                "confidence": t.confidence,
                "derived_from": (derivations or {}).get(t.test_id)
                or _derivation(run, t.test_id, truth),
            }
        )
    decisions = []
    for j in sorted(run.final.decisions):
        d = run.final.decisions[j]
        decisions.append(
            {
                "controller": run.ids[j],
                "status": d.status,
                "tests": list(d.tests),
                "inequality": d.inequality,
                "bound": d.bound_kind,
                "evidence": jsonable(d.evidence),
            }
        )
        for tid in d.tests:
            assert tid in by_test
    doc: dict[str, Any] = {
        "format": FORMAT,
        "software": _versions(),
        "campaign": {
            "name": campaign.name,
            "alpha": campaign.alpha,
            "certify_level": campaign.certify_level,
            "reject_level": campaign.reject_level,
            "strategy": run.facts.strategy,
            "allow_statistical": campaign.allow_statistical,
        },
        "scaling": {
            "W_i": None if run.W_i is None else np.diag(run.W_i).tolist(),
            "W_o": None if run.W_o is None else np.diag(run.W_o).tolist(),
        },
        "plant_model": plant.model_dump(mode="json"),
        "controllers": [
            {"id": e.id, "system": e.system.model_dump(mode="json")} for e in cs.controllers
        ],
        "band_edges": [enc(float(x)) for x in run.facts.band_edges],
        "tests": tests,
        "decisions": decisions,
        "summary": {k: v for k, v in run.summary().items() if k != "controllers"},
    }
    doc["digest"] = digest(doc)
    return doc


def record_derivation(job_payload: dict[str, Any], record: dict[str, Any]) -> dict[str, Any]:
    """The derivation of a test estimated from an uploaded record: the canonical record
    (sha256), the resolved priors and the sample time; ``verify`` re-runs the estimate job
    with the certificate's controllers, scaling, plant model and band edges.  The priors
    are the bound's assumptions: data cannot prove them (Park Thm 4.2.2)."""
    return {
        "type": "test_record",
        "sha256": job_payload["sha256"],
        "record": record,
        "priors": job_payload["priors"],
        "dt": job_payload["dt"],
        "assumes": "the priors hold for the tested (sampled) loop: σ̄(H(n)) ≤ M̃ρ̃ⁿ, "
        "|s(t)| ≤ u_max (ū before the pre-experiment), σ̄(𝕍) ≤ V̄",
    }


def _verify_record_test(
    t: dict[str, Any], src: dict[str, Any], doc: dict[str, Any], rep: VerifyReport
) -> None:
    from ccert.schemas.messages import EstimateJob
    from ccert.workers.runtime.estimate_job import verify_record_fact

    ctrl = next((c for c in doc["controllers"] if c["id"] == t["controller"]), None)
    if ctrl is None:
        rep.fail(f"{t['test_id']}: controller {t['controller']!r} is not in the certificate")
        return
    job = EstimateJob.model_validate(
        {
            "campaign_id": 0,
            "test_id": t["test_id"],
            "sha256": src["sha256"],
            "record": src["record"],
            "controller": ctrl["system"],
            "model": doc["plant_model"] if src["priors"].get("envelope") == "model" else None,
            "W_i": doc["scaling"]["W_i"],
            "W_o": doc["scaling"]["W_o"],
            "priors": src["priors"],
            "band_edges": doc["band_edges"],
            "points": t["points"],
            "dt": src["dt"],
        }
    )
    rep.checked += 1
    for msg in verify_record_fact(t, job):
        rep.fail(msg)


def _derivation(run: CampaignRun, test_id: str, truth: StateSpace | None) -> dict[str, Any]:
    """What a test's bounds were derived from, enough to recompute them."""
    if truth is None:
        raise ValueError(f"test {test_id}: no derivation given and no truth to derive it from")
    truth_doc = from_state_space(truth).model_dump(mode="json")
    recipes = getattr(run.lab, "recipes", None)
    if recipes is not None and test_id in recipes:
        record = getattr(run.lab, "records", {}).get(test_id, {})
        violation = record.get("violation") if isinstance(record, dict) else None
        return {
            "type": "simulated_rig",
            "truth": truth_doc,
            "recipe": recipes[test_id],
            "prior_violation": None if violation is None else str(violation),
        }
    return {"type": "simulated_truth", "truth": truth_doc}


@dataclass
class VerifyReport:
    ok: bool = True
    checked: int = 0
    failures: list[str] = field(default_factory=list)

    def fail(self, msg: str) -> None:
        self.ok = False
        self.failures.append(msg)

    def same(self, what: str, stored: float, recomputed: float) -> None:
        self.checked += 1
        if not math.isclose(stored, recomputed, rel_tol=RTOL, abs_tol=ATOL):
            self.fail(f"{what}: stored {stored!r}, recomputed {recomputed!r}")

    def holds(self, what: str, condition: bool) -> None:
        self.checked += 1
        if not condition:
            self.fail(f"{what}: inequality does not hold")


def verify_certificate(doc: dict[str, Any]) -> VerifyReport:
    """Recompute every number and inequality in a certificate.

    Parameters
    ----------
    doc : dict
        The certificate document as read from its file.

    Returns
    -------
    VerifyReport
        ``ok``, how many numbers were checked, and each failure in one line.  A malformed
        document is a failure, not an exception.
    """
    rep = VerifyReport()
    try:
        _verify(doc, rep)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        rep.fail(f"malformed certificate: {type(exc).__name__}: {exc}")
    return rep


def _verify(doc: dict[str, Any], rep: VerifyReport) -> None:
    if doc.get("format") != FORMAT:
        rep.fail(f"format is {doc.get('format')!r}, expected {FORMAT!r}")
        return
    if doc.get("digest") != digest(doc):
        rep.fail("digest mismatch: the document was modified after it was issued")
    camp = doc["campaign"]
    a_c, a_r = float(camp["certify_level"]), float(camp["reject_level"])
    alpha = float(camp["alpha"])
    if not 0 <= alpha < 1 or a_c > alpha + 1e-15 or a_r < alpha - 1e-15:
        rep.fail(f"levels inconsistent: alpha={alpha}, certify={a_c}, reject={a_r}")
    W_i = None if doc["scaling"]["W_i"] is None else np.diag(doc["scaling"]["W_i"])
    W_o = None if doc["scaling"]["W_o"] is None else np.diag(doc["scaling"]["W_o"])
    ids = [c["id"] for c in doc["controllers"]]
    index = {cid: k for k, cid in enumerate(ids)}
    ctrls = [
        scale_controller(parse_system(c["system"], f"controller {c['id']}"), W_i, W_o)
        for c in doc["controllers"]
    ]
    edges = np.array([_dec(x) for x in doc["band_edges"]])
    tests = {t["test_id"]: t for t in doc["tests"]}

    # 1. every test's bounds, recomputed from what they were derived from
    for t in doc["tests"]:
        src = t["derived_from"]
        if src["type"] == "test_record":
            _verify_record_test(t, src, doc, rep)
            continue
        truth = scale_plant(parse_system(src["truth"], "truth"), W_i, W_o)
        if src["type"] == "simulated_rig":
            from .rig_lab import verify_rig_test

            rep.checked += 1
            for msg in verify_rig_test(
                t, truth, ctrls[index[t["controller"]]], edges, np.array(t["points"]), src["recipe"]
            ):
                rep.fail(f"{t['test_id']}: {msg}")
            continue
        if src["type"] != "simulated_truth":
            rep.fail(f"{t['test_id']}: cannot verify evidence of type {src['type']!r}")
            continue
        lab = TruthLab(truth, edges, band_points(edges))
        again = lab.run_test(t["test_id"], ctrls[index[t["controller"]]], index[t["controller"]])
        rep.holds(f"{t['test_id']} stability", again.stable == t["stable"])
        rep.same(f"{t['test_id']} b_lower", t["b_lower"], again.b_lower)
        rep.same(f"{t['test_id']} b_upper", t["b_upper"], again.b_upper)
        rep.holds(f"{t['test_id']} b_lower ≤ b_upper", t["b_lower"] <= t["b_upper"])
        for name in ("band_lower", "point_upper"):
            stored, new = t[name], getattr(again, name)
            if stored is None:
                continue
            for k, (x, y) in enumerate(zip(stored, new, strict=True)):
                rep.same(f"{t['test_id']} {name}[{k}]", x, float(y))

    # 2. every decision, its numbers recomputed and its inequality re-checked
    for d in doc["decisions"]:
        j = index[d["controller"]]
        ev = d["evidence"]
        kinds = {tests[tid]["kind"] for tid in d["tests"]}
        rep.holds(
            f"{d['controller']}: bound kind {d['bound']}",
            d["bound"] in ("exact", "deterministic", "statistical")
            and (camp["allow_statistical"] or "statistical" not in kinds),
        )
        # evidence copies of stored facts must be those facts
        first = tests[d["tests"][0]]
        for key, value in (
            ("certify_level", a_c),
            ("reject_level", a_r),
            ("b_lower", first["b_lower"]),
            ("b_upper", first["b_upper"]),
        ):
            if key in ev:
                rep.same(f"{d['controller']}: evidence {key}", ev[key], value)
        if "tested" in ev:
            rep.holds(
                f"{d['controller']}: evidence names the tested controller",
                ev["tested"] == first["controller"],
            )
        ineq = d["inequality"]
        asin = math.asin
        if ineq.startswith("tested"):
            t = tests[d["tests"][0]]
            rep.holds(
                f"{d['controller']} is the tested controller", t["controller"] == d["controller"]
            )
            if d["status"] == "certified":
                rep.holds(f"{d['controller']}: b⁻ > α", t["stable"] and t["b_lower"] > a_c)
            else:
                rep.holds(f"{d['controller']}: b⁺ ≤ β", t["b_upper"] <= a_r)
        elif ineq in ("Park (2.16)", "Park (2.14)"):
            t = tests[d["tests"][0]]
            i = index[t["controller"]]
            r = nugap(ctrls[i], ctrls[j])
            rep.same(
                f"{d['controller']}: δν⁺({t['controller']}, ·)", ev["nugap_upper"], r.nugap_upper
            )
            gap = max(ev["nugap_upper"], r.nugap_upper)
            if ineq == "Park (2.16)":
                rep.holds(
                    f"{d['controller']}: Park (2.16)",
                    t["stable"] and asin(min(gap, 1)) < asin(t["b_lower"]) - asin(a_c),
                )
            else:
                rep.holds(
                    f"{d['controller']}: Park (2.14)",
                    t["b_upper"] <= a_r and asin(min(gap, 1)) <= asin(a_r) - asin(t["b_upper"]),
                )
        elif ineq.startswith("pointwise Vinnicombe: arcsin b⁺_i"):
            t = tests[d["tests"][0]]
            i = index[t["controller"]]
            w0 = float(ev["omega"])
            k = t["points"].index(w0)
            kap = float(kappa(ctrls[i], ctrls[j], np.array([w0]))[0])
            rep.same(f"{d['controller']}: κ at ω={w0:g}", ev["kappa_at_omega"], kap)
            rep.holds(
                f"{d['controller']}: pointwise rejection (stable tested loop)",
                bool(t["stable"])
                and asin(min(t["point_upper"][k], 1)) + asin(min(kap, 1)) <= asin(a_r),
            )
        elif ineq.startswith("pointwise Vinnicombe: min_k"):
            _verify_frequency_wise(d, ev, tests, index, ctrls, edges, a_c, rep)
        else:
            rep.fail(f"{d['controller']}: unknown inequality {ineq!r}")

    # 3. the summary agrees with the decisions
    s = doc["summary"]
    cert = sorted(d["controller"] for d in doc["decisions"] if d["status"] == "certified")
    rej = sorted(d["controller"] for d in doc["decisions"] if d["status"] == "rejected")
    rep.holds("summary certified list", sorted(s["certified"]) == cert)
    rep.holds("summary rejected list", sorted(s["rejected"]) == rej)
    rep.holds("summary test count", s["tests"] == len(doc["tests"]))
    rep.holds("summary tested list", s["tested"] == [t["controller"] for t in doc["tests"]])
    for key in ("alpha", "certify_level", "reject_level"):
        rep.same(f"summary {key}", s[key], float(camp[key]))
    rep.holds("summary strategy", s["strategy"] == camp["strategy"])


def _verify_frequency_wise(
    d: dict[str, Any],
    ev: dict[str, Any],
    tests: dict[str, Any],
    index: dict[str, int],
    ctrls: list[StateSpace],
    edges: np.ndarray,
    a_c: float,
    rep: VerifyReport,
) -> None:
    j = index[d["controller"]]
    name = d["controller"]
    per_test = []
    for tid, stored in ev["kappa_bands"].items():
        t = tests[tid]
        i = index[t["controller"]]
        again = kappa_band_sups(ctrls[i], ctrls[j], edges)
        for k, (x, y) in enumerate(zip(stored, again, strict=True)):
            rep.same(f"{name}: κ⁺ band {k} vs {tid}", x, float(y))
        kb = np.maximum(np.array(stored), again)
        per_test.append(np.arcsin(np.clip(t["band_lower"], 0, 1)) - np.arcsin(np.minimum(kb, 1)))
        if tid == ev["stability_test"]:
            r = nugap(ctrls[i], ctrls[j])
            rep.holds(f"{name}: WNC with {tid}", r.wnc.holds)
            rep.holds(
                f"{name}: κ⁺ < β in every band ({tid})",
                t["stable"] and bool(np.all(kb < np.array(t["band_lower"]))),
            )
    best = np.max(np.array(per_test), axis=0)
    rep.holds(f"{name}: frequency-wise level", float(np.min(best)) > math.asin(a_c))
    rep.same(f"{name}: implied b⁻", ev["b_lower_implied"], float(np.sin(np.min(best))))
