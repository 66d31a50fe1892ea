"""Certificates: self-contained JSON evidence of every decision, and their verification.

``build_certificate`` writes the systems, the scaling, the test-derived
bounds (with what they were derived from), the decisions with their
evidence, and software versions; with a key it signs them (Ed25519 over the
canonical JSON, :mod:`.signing`).  ``verify_certificate`` trusts no stored
number: it checks the document's shape (``ccert.schemas.certificate``), the
digest and the signature, recomputes every test bound from its derivation and
every exact ν-gap and κ from the stored systems, compares every evidence copy
with the recomputed fact, re-derives each decision's status from the
inequality it names, and rebuilds the summary from the decisions.  Any
mismatch fails; a malformed document is a failure, never an exception.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from numpy.typing import NDArray
from pydantic import ValidationError

from ccert.schemas import certificate as cs
from ccert.schemas.campaign import Campaign
from ccert.schemas.documents import SchemaError, format_validation_error, parse_system
from ccert.schemas.lti import SSSystem, TFSystem, ZPKSystem, from_state_space
from ccert.workers.hinf import stability as loop_stability
from ccert.workers.lti import StateSpace
from ccert.workers.margin import closed_loop, scale_controller, scale_plant
from ccert.workers.nugap import kappa, nugap

from . import signing
from .encoding import enc, jsonable
from .offline import CampaignRun, TruthLab, band_points, kappa_band_sups

FORMAT = cs.FORMAT  # ccert-certificate/2: /1 plus an optional signature
# not covered by the digest and the signature (the bytes they cover are the rest)
UNSIGNED_FIELDS = ("digest", "signature")
# stored vs recomputed numbers must agree this closely (relative, plus absolute)
RTOL, ATOL = 1e-6, 1e-9
# the largest realization entry the verifier computes with (products must stay finite)
MAX_ENTRY = 1e100

FloatArray = NDArray[np.float64]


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


def canonical(doc: dict[str, Any]) -> bytes:
    """The bytes the digest and the signature cover: the JSON of the document without
    ``digest`` and ``signature``, keys sorted, UTF-8."""
    body = {k: v for k, v in doc.items() if k not in UNSIGNED_FIELDS}
    return json.dumps(body, sort_keys=True, ensure_ascii=False).encode()


def digest(doc: dict[str, Any]) -> str:
    """The sha256 of a certificate's canonical JSON (:func:`canonical`).

    Parameters
    ----------
    doc : dict
        The certificate document.

    Returns
    -------
    str
        Hex digest (unkeyed: it detects changes, it does not authenticate; the
        signature does).
    """
    return hashlib.sha256(canonical(doc)).hexdigest()


def sign_certificate(
    doc: dict[str, Any], key: Ed25519PrivateKey, fmt: str = FORMAT
) -> dict[str, Any]:
    """``doc`` with its digest and an Ed25519 ``signature`` of :func:`canonical` by ``key``
    (a new dict; a previous signature is replaced), as format ``fmt``."""
    out = {k: v for k, v in doc.items() if k not in UNSIGNED_FIELDS}
    out["format"] = fmt
    out["digest"] = digest(out)
    out["signature"] = {
        "algorithm": signing.ALGORITHM,
        "public_key": signing.public_key_text(key),
        "fingerprint": signing.fingerprint(key),
        "value": signing.sign(key, canonical(out)),
    }
    return out


def build_certificate(
    run: CampaignRun,
    campaign: Campaign,
    truth: StateSpace | None,
    derivations: dict[str, dict[str, Any]] | None = None,
    signing_key: Ed25519PrivateKey | None = None,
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
    signing_key : Ed25519PrivateKey, optional
        Sign the certificate with this key (None: unsigned).

    Returns
    -------
    dict
        The certificate document (strict JSON), with its ``digest`` (and ``signature``).
    """
    cs = campaign.controller_set()
    by_test = {t.test_id: t for t in run.facts.tests}
    assert run.facts.band_edges is not None
    plant = campaign.plant
    assert isinstance(plant, SSSystem | TFSystem | ZPKSystem)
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
    return doc if signing_key is None else sign_certificate(doc, signing_key)


def record_derivation(job_payload: dict[str, Any], record: dict[str, Any]) -> dict[str, Any]:
    """The derivation of a test estimated from an uploaded record: the canonical record
    (sha256), the resolved priors and the sample time; ``verify`` re-runs the estimate job
    with the certificate's controllers, scaling, plant model and band edges.  The priors
    are the bound's assumptions: data cannot prove them (Park Thm 4.2.2)."""
    out = {
        "type": "test_record",
        "sha256": job_payload["sha256"],
        "record": record,
        "priors": job_payload["priors"],
        "dt": job_payload["dt"],
        "assumes": "the priors hold for the tested (sampled) loop: σ̄(H(n)) ≤ M̃ρ̃ⁿ, "
        "|s(t)| ≤ u_max (ū before the pre-experiment), σ̄(𝕍) ≤ V̄",
    }
    conf = (job_payload["priors"] or {}).get("confidence")
    looks = int((job_payload["priors"] or {}).get("looks", 1))
    if conf is not None:  # V̄ estimated from the record: a statistical fact
        chosen = (
            f", for the record a sequential stop chose among {looks} looks (each at "
            f"1 − (1 − {conf:g})/{looks}, Bonferroni)"
            if looks > 1
            else ""
        )
        out["assumes"] = out["assumes"].replace(
            "σ̄(𝕍) ≤ V̄",
            "the noise spectrum is smooth near each excited bin, so that V̄ estimated from "
            f"the nearby noise-only bins bounds σ̄(𝕍) with probability ≥ {conf:g}{chosen} "
            "(statistical)",
        )
    if job_payload.get("through_controller"):
        out["through_controller"] = True
        out["assumes"] += "; the rig ran exactly the tested controller (T = X·[C, I])"
    return out


def _verify_record_test(
    t: dict[str, Any], src: dict[str, Any], doc: dict[str, Any], rep: VerifyReport
) -> None:
    from ccert.schemas.messages import EstimateJob
    from ccert.workers.runtime.estimate_job import verify_record_fact

    ctrl = next((c for c in doc["controllers"] if c["id"] == t["controller"]), None)
    if ctrl is None:
        rep.fail(f"{t['test_id']}: controller {t['controller']!r} is not in the certificate")
        return
    try:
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
                "through_controller": bool(src.get("through_controller", False)),
            }
        )
    except ValidationError as err:
        rep.fail(f"{t['test_id']}: {format_validation_error(err, 'derived_from')}")
        return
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
    """What ``verify_certificate`` found: ``ok`` only if every check passed."""

    ok: bool = True
    checked: int = 0
    failures: list[str] = field(default_factory=list)
    format: str | None = None
    # a signature is present, and it holds for this document under the public key it names
    signature_present: bool = False
    signed: bool = False
    fingerprint: str | None = None  # of that key (recomputed from the key itself)
    public_key: str | None = None
    # signed by the key the caller gave (``ccert verify --key``)
    authenticated: bool = False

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

    def check(self, what: str, condition: bool) -> bool:
        """A fact that must be so (not an inequality); returns it."""
        self.checked += 1
        if not condition:
            self.fail(what)
        return condition


def verify_certificate(doc: Any, key: Ed25519PublicKey | None = None) -> VerifyReport:
    """Check a certificate's shape, digest and signature, and recompute everything in it.

    Parameters
    ----------
    doc : dict
        The certificate document as read from its file.
    key : Ed25519PublicKey, optional
        Demand a signature by this key (``ccert verify --key``); an unsigned certificate or
        one signed by another key then fails.  Without it a signature is checked against
        the public key it names, which shows integrity, not who signed.

    Returns
    -------
    VerifyReport
        ``ok``, how many numbers were checked, each failure in one line, and the signature
        found.  A malformed document is a failure, not an exception.
    """
    rep = VerifyReport()
    if not isinstance(doc, dict):
        rep.fail("malformed certificate: not a JSON object")
        return rep
    try:
        c = _parse(doc, rep)
        if c is None:
            return rep
        check_seal(doc, c.digest, c.signature, key, rep)
        # a crafted system may overflow the numerics: a failure below, not a warning
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            _Verifier(c, doc, rep).run()
    except Exception as exc:  # no certificate may crash the verifier: it fails instead
        rep.fail(f"malformed certificate: cannot recompute it: {type(exc).__name__}: {exc}")
    return rep


def _parse(doc: dict[str, Any], rep: VerifyReport) -> cs.Certificate | None:
    fmt = doc.get("format")
    if fmt not in (cs.FORMAT, cs.FORMAT_V1):
        rep.fail(f"format is {fmt!r}, expected {cs.FORMAT!r} (or {cs.FORMAT_V1!r})")
        return None
    try:
        c = cs.Certificate.model_validate(doc)
    except ValidationError as err:
        rep.fail(f"malformed certificate: {format_validation_error(err, '')}")
        return None
    rep.format = str(fmt)
    if fmt == cs.FORMAT_V1 and c.signature is not None:
        rep.fail(f"a {cs.FORMAT_V1} certificate has no signature; this one claims one")
        return None
    return c


def check_seal(
    doc: dict[str, Any],
    stated_digest: str,
    sig: cs.Signature | None,
    key: Ed25519PublicKey | None,
    rep: VerifyReport,
) -> None:
    """The digest, and the signature: valid for the key it names, and that key the
    caller's when one is given."""
    rep.check(
        "digest mismatch: the document was modified after it was issued",
        stated_digest == digest(doc),
    )
    want = None if key is None else signing.fingerprint(key)
    if sig is None:
        if key is not None:
            rep.fail(f"not signed, but a signature by key {want} is demanded (--key)")
        return
    rep.signature_present = True
    try:
        pub = signing.parse_public_key(sig.public_key)
    except signing.SigningKeyError as exc:
        rep.fail(f"signature: its public key: {exc}")
        return
    fp = signing.fingerprint(pub)
    rep.fingerprint, rep.public_key = fp, signing.public_key_text(pub)
    rep.check(
        f"signature: the stated fingerprint {sig.fingerprint} is not that of its key ({fp})",
        sig.fingerprint == fp,
    )
    if not rep.check(
        f"signature: not a valid signature of this document by key {fp} (altered after "
        "signing, or the signature is another key's)",
        signing.signature_holds(pub, canonical(doc), sig.value),
    ):
        return
    rep.signed = True
    if key is not None:
        rep.authenticated = rep.check(
            f"signed by key {fp}, not by the given key {want}",
            signing.public_raw(key) == signing.public_raw(pub)
            and signing.signature_holds(key, canonical(doc), sig.value),
        )


_KIND_ORDER = ("exact", "deterministic", "statistical")


@dataclass
class _Bounds:
    """A test's bounds as the inequalities use them: the stored ones, made conservative
    with the recomputed ones where the verifier has them (the simulated truth)."""

    b_lower: float
    b_upper: float
    band_lower: FloatArray | None
    point_upper: list[float] | None


class _Verifier:
    def __init__(self, c: cs.Certificate, doc: dict[str, Any], rep: VerifyReport) -> None:
        self.c, self.doc, self.rep = c, doc, rep
        self.ids = [x.id for x in c.controllers]
        self.index: dict[str, int] = {}
        self.ctrls: list[StateSpace | None] = []  # scaled
        self.tests: dict[str, cs.CertTest] = {}
        self.bounds: dict[str, _Bounds] = {}
        self.unusable: set[str] = set()  # tests whose shape or controller is wrong
        self.plant: StateSpace | None = None
        self.W_i: FloatArray | None = None
        self.W_o: FloatArray | None = None
        self.edges: FloatArray = np.zeros(0)
        self.n_bands = 0
        camp = c.campaign
        self.alpha, self.a_c, self.a_r = camp.alpha, camp.certify_level, camp.reject_level

    def run(self) -> None:
        if not self._levels() or not self._scaling_and_bands():
            return
        self._controllers()
        self._tests()
        decided = self._decisions()
        self._summary(decided)

    # ---------------------------------------------------------------- set-up

    def _levels(self) -> bool:
        return self.rep.check(
            f"levels inconsistent: alpha={self.alpha}, certify={self.a_c}, reject={self.a_r} "
            "(need 0 ≤ certify ≤ alpha ≤ reject ≤ 1 and alpha < 1)",
            0 <= self.a_c <= self.alpha + 1e-15
            and self.alpha - 1e-15 <= self.a_r <= 1
            and 0 <= self.alpha < 1,
        )

    def _scaling_and_bands(self) -> bool:
        rep, sc = self.rep, self.c.scaling
        for name, w in (("W_i", sc.W_i), ("W_o", sc.W_o)):
            if w is not None and not rep.check(
                f"scaling {name}: entries must be positive and finite",
                bool(w) and all(math.isfinite(x) and x > 0 for x in w),
            ):
                return False
        self.W_i = None if sc.W_i is None else np.diag(sc.W_i)
        self.W_o = None if sc.W_o is None else np.diag(sc.W_o)
        self.edges = np.array([_dec(x) for x in self.c.band_edges], dtype=float)
        self.n_bands = self.edges.size - 1
        return rep.check(
            "band_edges: need at least two, increasing from 0, finite but the last",
            self.edges.size >= 2
            and bool(np.all(np.diff(self.edges) > 0))
            and self.edges[0] >= 0
            and bool(np.all(np.isfinite(self.edges[:-1]))),
        )

    def _controllers(self) -> None:
        rep = self.rep
        for item in self.c.controllers:
            if not rep.check(f"controller {item.id!r} is listed twice", item.id not in self.index):
                self.ctrls.append(None)
                continue
            self.index[item.id] = len(self.ctrls)
            self.ctrls.append(self._system(item.system, f"controller {item.id}", scale_controller))
        self.plant = self._system(self.c.plant_model, "plant_model", None)
        if self.plant is None:
            return
        dt = self.plant.dt
        for k, (item, ctrl) in enumerate(zip(self.c.controllers, self.ctrls, strict=True)):
            if ctrl is not None and not rep.check(
                f"controller {item.id}: time base dt={ctrl.dt}, the plant model's is dt={dt}",
                ctrl.dt == dt,
            ):
                self.ctrls[k] = None

    def _system(self, data: dict[str, Any], what: str, scale: Any) -> StateSpace | None:
        """A stored system, scaled with ``scale`` (None: as stored); None after a failure.
        Realizations with entries beyond ``MAX_ENTRY`` are refused: they overflow the
        numerics (a coprime factorization then never returns)."""
        try:
            system = parse_system(data, what)
        except SchemaError as exc:
            self.rep.fail(str(exc))
            return None
        out = system if scale is None else scale(system, self.W_i, self.W_o)
        big = max(
            (float(np.max(np.abs(M))) for M in (out.A, out.B, out.C, out.D) if M.size), default=0.0
        )
        if not self.rep.check(
            f"{what}: realization entries up to {big:.3g} (scaled); the verifier refuses "
            f"systems beyond {MAX_ENTRY:g}",
            big <= MAX_ENTRY,
        ):
            return None
        return out

    def _ctrl(self, cid: str) -> StateSpace | None:
        k = self.index.get(cid)
        return None if k is None else self.ctrls[k]

    def _raw_test(self, tid: str) -> dict[str, Any]:
        return next(x for x in self.doc["tests"] if x["test_id"] == tid)

    # ---------------------------------------------------------------- 1. tests

    def _tests(self) -> None:
        """Every test's bounds, recomputed from what they were derived from."""
        rep = self.rep
        truths = set()
        for t in self.c.tests:
            tid = t.test_id
            if not rep.check(f"test {tid!r} is listed twice", tid not in self.tests):
                continue
            self.tests[tid] = t
            self.bounds[tid] = _Bounds(
                t.b_lower,
                t.b_upper,
                None if t.band_lower is None else np.array(t.band_lower, dtype=float),
                t.point_upper,
            )
            ctrl = self._ctrl(t.controller)
            if not rep.check(
                f"{tid}: controller {t.controller!r} "
                + (
                    "could not be used"
                    if t.controller in self.index
                    else "is not in the certificate"
                ),
                ctrl is not None,
            ):
                self.unusable.add(tid)
                continue
            assert ctrl is not None
            if not self._test_shape(t):
                self.unusable.add(tid)
                continue
            src = t.derived_from
            if not isinstance(src, cs.TestRecord):
                truths.add(json.dumps(src.truth, sort_keys=True))
            try:
                self._recompute_test(t, ctrl)
            except Exception as exc:  # e.g. a crafted system the numerics refuse
                rep.fail(f"{tid}: cannot recompute the test: {type(exc).__name__}: {exc}")
        rep.check(
            "the tests are derived from different simulated truths (a certificate is of one plant)",
            len(truths) <= 1,
        )

    def _recompute_test(self, t: cs.CertTest, ctrl: StateSpace) -> None:
        tid, rep, src = t.test_id, self.rep, t.derived_from
        if isinstance(src, cs.TestRecord):
            _verify_record_test(self._raw_test(tid), src.model_dump(), self.doc, rep)
            return
        truth = self._system(src.truth, f"{tid} truth", scale_plant)
        if truth is None:
            return
        if not rep.check(
            f"{tid}: the truth's time base (dt={truth.dt}) is not the controllers' (dt={ctrl.dt})",
            truth.dt == ctrl.dt,
        ):
            return
        if isinstance(src, cs.SimulatedRig):
            from .rig_lab import verify_rig_test

            rep.checked += 1
            points = np.array(t.points if t.points is not None else band_points(self.edges))
            stored = self._raw_test(tid)
            for msg in verify_rig_test(stored, truth, ctrl, self.edges, points, src.recipe):
                rep.fail(f"{tid}: {msg}")
            return
        self._truth_test(t, truth, ctrl)

    def _test_shape(self, t: cs.CertTest) -> bool:
        tid, rep = t.test_id, self.rep
        ok = rep.check(
            f"{tid}: need 0 ≤ b_lower ≤ b_upper ≤ 1 (b_lower={t.b_lower}, b_upper={t.b_upper})",
            0 <= t.b_lower <= t.b_upper <= 1,
        )
        if t.band_lower is not None:
            ok &= rep.check(
                f"{tid}: band_lower has {len(t.band_lower)} entries, not one per band "
                f"({self.n_bands})",
                len(t.band_lower) == self.n_bands,
            )
        ok &= rep.check(
            f"{tid}: points and point_upper must both be given, of one length",
            (t.points is None) == (t.point_upper is None)
            and (t.points is None or len(t.points) == len(t.point_upper or ())),
        )
        if t.derived_from.type == "simulated_truth":
            ok &= rep.check(
                f"{tid}: a test on the simulated truth is of kind exact (not {t.kind!r}), "
                "with no confidence",
                t.kind == "exact" and t.confidence is None,
            )
        return ok

    def _truth_test(self, t: cs.CertTest, truth: StateSpace, ctrl: StateSpace) -> None:
        tid, rep = t.test_id, self.rep
        points = band_points(self.edges)
        lab = TruthLab(truth, self.edges, points)
        again = lab.run_test(tid, ctrl, self.index[t.controller])
        rep.check(
            f"{tid}: stable is {t.stable}, recomputed {again.stable}", again.stable == t.stable
        )
        rep.same(f"{tid} b_lower", t.b_lower, again.b_lower)
        rep.same(f"{tid} b_upper", t.b_upper, again.b_upper)
        b = self.bounds[tid]
        b.b_lower, b.b_upper = min(t.b_lower, again.b_lower), max(t.b_upper, again.b_upper)
        if t.points is not None and rep.check(
            f"{tid}: points are not the band points of band_edges",
            len(t.points) == points.size
            and all(x == float(y) for x, y in zip(t.points, points, strict=True)),
        ):
            stored_pu = t.point_upper or []
            new = [] if again.point_upper is None else [float(y) for y in again.point_upper]
            if self._same_list(f"{tid} point_upper", stored_pu, new):
                b.point_upper = [max(x, y) for x, y in zip(stored_pu, new, strict=True)]
        if t.band_lower is not None:
            new_bl = [] if again.band_lower is None else [float(y) for y in again.band_lower]
            if self._same_list(f"{tid} band_lower", t.band_lower, new_bl):
                b.band_lower = np.minimum(np.array(t.band_lower), np.array(new_bl))

    def _same_list(self, what: str, stored: list[float], new: list[float]) -> bool:
        if not self.rep.check(
            f"{what}: {len(stored)} entries, recomputed {len(new)}", len(stored) == len(new)
        ):
            return False
        before = len(self.rep.failures)
        for k, (x, y) in enumerate(zip(stored, new, strict=True)):
            self.rep.same(f"{what}[{k}]", x, y)
        return len(self.rep.failures) == before

    # ---------------------------------------------------------------- 2. decisions

    def _decisions(self) -> dict[str, str]:
        """Every decision: its status from its inequality, its evidence recomputed, its
        inequality re-checked.  Returns controller → status of the decisions present."""
        rep = self.rep
        decided: dict[str, str] = {}
        for d in self.c.decisions:
            name = d.controller
            if not rep.check(f"decision for {name!r}: no such controller", name in self.index):
                continue
            if not rep.check(f"{name}: decided twice", name not in decided):
                continue
            decided[name] = d.status
            rule = cs.EVIDENCE.get(d.inequality)
            if rule is None:
                rep.fail(f"{name}: unknown inequality {d.inequality!r}")
                continue
            proves, model = rule
            rep.check(
                f"{name}: status {d.status!r}, but {d.inequality!r} proves {proves!r}",
                d.status == proves,
            )
            missing = [tid for tid in d.tests if tid not in self.tests]
            if not rep.check(f"{name}: cites tests not in the certificate: {missing}", not missing):
                continue
            if not rep.check(f"{name}: cites a test twice", len(set(d.tests)) == len(d.tests)):
                continue
            bad = sorted(set(d.tests) & self.unusable)
            if not rep.check(f"{name}: rests on tests that cannot be used: {bad}", not bad):
                continue
            try:
                ev = model.model_validate(d.evidence)
            except ValidationError as err:
                rep.fail(format_validation_error(err, f"{name}: evidence"))
                continue
            kinds = [self.tests[tid].kind for tid in d.tests]
            weakest = max(kinds, key=_KIND_ORDER.index)
            rep.check(
                f"{name}: bound kind {d.bound!r}, but the weakest cited test is {weakest!r}",
                d.bound == weakest,
            )
            rep.check(
                f"{name}: rests on a statistical bound; the campaign does not allow them",
                self.c.campaign.allow_statistical or "statistical" not in kinds,
            )
            try:
                self._decision(d, ev)
            except Exception as exc:  # e.g. a crafted system the numerics refuse
                rep.fail(f"{name}: cannot recompute the decision: {type(exc).__name__}: {exc}")
        return decided

    def _decision(self, d: cs.CertDecision, ev: Any) -> None:
        name, rep = d.controller, self.rep
        if isinstance(ev, cs.FrequencyWiseEvidence):
            self._frequency_wise(d, ev)
            return
        if not rep.check(f"{name}: {d.inequality} rests on one test", len(d.tests) == 1):
            return
        t = self.tests[d.tests[0]]
        tb = self.bounds[t.test_id]
        asin = math.asin
        if isinstance(ev, cs.TestedEvidence):
            rep.check(f"{name}: cites {t.test_id}, a test of {t.controller}", t.controller == name)
            for key, value in (
                ("b_lower", t.b_lower),
                ("b_upper", t.b_upper),
                ("certify_level", self.a_c),
                ("reject_level", self.a_r),
            ):
                rep.same(f"{name}: evidence {key}", getattr(ev, key), value)
            if d.status == "certified":
                rep.holds(f"{name}: b⁻ > α", t.stable and tb.b_lower > self.a_c)
            else:
                rep.holds(f"{name}: b⁺ ≤ β", tb.b_upper <= self.a_r)
            return
        rep.check(
            f"{name}: evidence names {ev.tested!r} as tested, the test is of {t.controller!r}",
            ev.tested == t.controller,
        )
        ci, cj = self._ctrl(t.controller), self._ctrl(name)
        if ci is None or cj is None:
            rep.fail(f"{name}: a controller of the decision could not be read")
            return
        if isinstance(ev, cs.Park216Evidence | cs.Park214Evidence):
            rep.check(f"{name}: {d.inequality} infers from another controller's test", ci is not cj)
            r = nugap(ci, cj)
            rep.same(
                f"{name}: evidence nugap_upper, δν⁺({t.controller}, ·)",
                ev.nugap_upper,
                r.nugap_upper,
            )
            gap = min(max(ev.nugap_upper, r.nugap_upper), 1.0)
            if isinstance(ev, cs.Park216Evidence):
                rep.same(f"{name}: evidence b_lower", ev.b_lower, t.b_lower)
                rep.same(f"{name}: evidence certify_level", ev.certify_level, self.a_c)
                rep.holds(
                    f"{name}: Park (2.16)",
                    t.stable and asin(gap) < asin(tb.b_lower) - asin(self.a_c),
                )
            else:
                rep.same(f"{name}: evidence b_upper", ev.b_upper, t.b_upper)
                rep.same(f"{name}: evidence reject_level", ev.reject_level, self.a_r)
                rep.holds(
                    f"{name}: Park (2.14)",
                    tb.b_upper <= self.a_r and asin(gap) <= asin(self.a_r) - asin(tb.b_upper),
                )
            return
        assert isinstance(ev, cs.PointwiseRejectEvidence)
        rep.same(f"{name}: evidence reject_level", ev.reject_level, self.a_r)
        points, pu = t.points or [], tb.point_upper or []
        if not rep.check(
            f"{name}: evidence omega, ω = {ev.omega!r}, is not a point of {t.test_id}",
            ev.omega in points and len(pu) == len(points),
        ):
            return
        k = points.index(ev.omega)
        rep.same(
            f"{name}: evidence b_upper_at_omega", ev.b_upper_at_omega, (t.point_upper or pu)[k]
        )
        kap = float(kappa(ci, cj, np.array([ev.omega]))[0])
        rep.same(f"{name}: evidence kappa_at_omega, κ at ω={ev.omega:g}", ev.kappa_at_omega, kap)
        kap = min(max(kap, ev.kappa_at_omega), 1.0)
        rep.holds(
            f"{name}: pointwise rejection (stable tested loop)",
            t.stable and asin(min(max(pu[k], 0.0), 1.0)) + asin(kap) <= asin(self.a_r),
        )

    def _frequency_wise(self, d: cs.CertDecision, ev: cs.FrequencyWiseEvidence) -> None:
        """min_k max_i sin(arcsin β_ik − arcsin κ⁺_ijk) > α, stability from one test with
        the WNC and κ⁺ < β in every band (the frequency-wise Vinnicombe inequality)."""
        name, rep, nb = d.controller, self.rep, self.n_bands
        rep.same(f"{name}: evidence certify_level", ev.certify_level, self.a_c)
        cited = set(d.tests)
        if not (
            rep.check(
                f"{name}: κ⁺ bands are given for {sorted(ev.kappa_bands)}, the decision "
                f"cites {sorted(cited)}",
                set(ev.kappa_bands) == cited,
            )
            and rep.check(
                f"{name}: band_tests must name one cited test per band ({nb}), and with the "
                "stability test they are the cited tests",
                len(ev.band_tests) == nb and cited == set(ev.band_tests) | {ev.stability_test},
            )
        ):
            return
        cj = self._ctrl(name)
        if cj is None:
            rep.fail(f"{name}: its controller could not be read")
            return
        per_test: dict[str, FloatArray] = {}
        for tid in sorted(cited):
            t, tb = self.tests[tid], self.bounds[tid]
            ci = self._ctrl(t.controller)
            stored = ev.kappa_bands[tid]
            if not (
                rep.check(
                    f"{name}: {tid} is not a stable test with band bounds",
                    t.stable and tb.band_lower is not None and ci is not None,
                )
                and rep.check(
                    f"{name}: κ⁺ bands vs {tid} have {len(stored)} entries, not {nb}",
                    len(stored) == nb,
                )
            ):
                return
            assert ci is not None and tb.band_lower is not None
            again = kappa_band_sups(ci, cj, self.edges)
            for k, (x, y) in enumerate(zip(stored, again, strict=True)):
                rep.same(f"{name}: κ⁺ band {k} vs {tid}", x, float(y))
            kb = np.minimum(np.maximum(np.array(stored), again), 1.0)
            beta = np.clip(tb.band_lower, 0.0, 1.0)
            per_test[tid] = np.arcsin(beta) - np.arcsin(kb)
            if tid == ev.stability_test:
                rep.check(f"{name}: the stability test is of {name} itself", ci is not cj)
                r = nugap(ci, cj)
                rep.same(
                    f"{name}: evidence stability_nugap_upper",
                    ev.stability_nugap_upper,
                    r.nugap_upper,
                )
                rep.holds(f"{name}: WNC with {tid}", r.wnc.holds)
                rep.holds(f"{name}: κ⁺ < β in every band ({tid})", bool(np.all(kb < beta)))
        best = np.max(np.array(list(per_test.values())), axis=0)
        for k, tid in enumerate(ev.band_tests):
            rep.check(
                f"{name}: band {k}: {tid} is not the best cited test there",
                math.isclose(float(per_test[tid][k]), float(best[k]), rel_tol=RTOL, abs_tol=ATOL),
            )
        rep.holds(f"{name}: frequency-wise level", float(np.min(best)) > math.asin(self.a_c))
        rep.same(
            f"{name}: evidence b_lower_implied, b⁻", ev.b_lower_implied, float(np.sin(np.min(best)))
        )

    # ---------------------------------------------------------------- 3. summary

    def _summary(self, decided: dict[str, str]) -> None:
        """The summary, rebuilt from the decisions, the tests and the model."""
        s, camp, rep = self.c.summary, self.c.campaign, self.rep
        order = list(dict.fromkeys(self.ids))
        want = {
            "certified": [c for c in order if decided.get(c) == "certified"],
            "rejected": [c for c in order if decided.get(c) == "rejected"],
            "undecided": [c for c in order if c not in decided],
        }
        for key, ids in want.items():
            got = getattr(s, key)
            rep.check(
                f"summary {key}: lists {len(got)} controllers, the decisions give "
                f"{len(ids)}{_diff(got, ids)}",
                got == ids,
            )
        rep.check(
            f"summary tests: {s.tests}, the certificate has {len(self.c.tests)}",
            s.tests == len(self.c.tests),
        )
        rep.check(
            "summary tested: not the tests' controllers in order",
            s.tested == [t.controller for t in self.c.tests],
        )
        for key in ("alpha", "certify_level", "reject_level"):
            rep.same(f"summary {key}", getattr(s, key), getattr(camp, key))
        rep.check(
            f"summary strategy {s.strategy!r} is not the campaign's", s.strategy == camp.strategy
        )
        if self.plant is None or any(c is None for c in self.ctrls):
            return
        # b(P̂, C) = 0 exactly when the loop with the model is unstable (as b_margin decides)
        plant = scale_plant(self.plant, self.W_i, self.W_o)
        try:
            unstable = [
                cid
                for cid, ctrl in zip(self.ids, self.ctrls, strict=True)
                if ctrl is not None
                and not loop_stability(closed_loop(plant, ctrl).A, plant.dt).stable
            ]
        except Exception as exc:  # e.g. a controller that does not fit the plant
            rep.fail(f"summary model_unstable: cannot recompute it: {type(exc).__name__}: {exc}")
            return
        rep.check(
            "summary model_unstable: not the controllers with b(P̂,C) = 0"
            + _diff(s.model_unstable, unstable),
            s.model_unstable == unstable,
        )


def _diff(got: list[str], want: list[str]) -> str:
    extra = [x for x in got if x not in want][:5]
    lost = [x for x in want if x not in got][:5]
    parts = ([f"not so: {extra}"] if extra else []) + ([f"missing: {lost}"] if lost else [])
    if not parts and got != want:
        parts = ["not in the controllers' order, or listed twice"]
    return f" ({'; '.join(parts)})" if parts else ""
