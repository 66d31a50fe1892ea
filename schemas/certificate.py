"""The certificate document (``ccert-certificate/2``): its shape, checked before any number.

``ccert verify`` validates a certificate against :class:`Certificate` first, so a malformed
document is a one-line failure, never a traceback.  The models say what each part is; they
do not make a number true: the verifier recomputes every bound, gap, κ and inequality from
the stored systems and test derivations (``ccert.service.certificate``), and checks each
decision's evidence against the keys its inequality names (:data:`EVIDENCE`).

Format versions:

* ``ccert-certificate/2`` adds the optional ``signature`` (Ed25519 over the canonical JSON
  without ``digest`` and ``signature``, the bytes the digest hashes).
* ``ccert-certificate/1`` has no signature; it is still verified the same way (every
  recomputation), and reported as unsigned, so ``ccert verify --key`` refuses it.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

FORMAT_V1 = "ccert-certificate/1"
FORMAT = "ccert-certificate/2"

BoundKind = Literal["exact", "deterministic", "statistical"]


class _Strict(BaseModel):
    # numbers are numbers (an int is a float), booleans booleans, no unknown keys
    model_config = ConfigDict(strict=True, extra="forbid")


class CampaignInfo(_Strict):
    name: str | None
    alpha: float
    certify_level: float
    reject_level: float
    strategy: Literal["park", "ccert"]
    allow_statistical: bool


class Scaling(_Strict):
    W_i: list[float] | None = Field(description="diagonal of W_i, or null")
    W_o: list[float] | None = Field(description="diagonal of W_o, or null")


class ControllerItem(_Strict):
    id: str
    system: dict[str, Any] = Field(description="an lti/1 system")


class SimulatedTruth(_Strict):
    type: Literal["simulated_truth"]
    truth: dict[str, Any] = Field(description="the simulated truth (lti/1), evaluated exactly")


class SimulatedRig(_Strict):
    type: Literal["simulated_rig"]
    truth: dict[str, Any]
    recipe: dict[str, Any] = Field(description="what the rig simulated and estimated")
    prior_violation: str | None


class TestRecord(_Strict):
    type: Literal["test_record"]
    sha256: str
    record: dict[str, Any] = Field(description="the canonical uploaded record")
    priors: dict[str, Any]
    dt: float
    assumes: str
    # estimated through the tested controller (a partial record, T = X·[C, I], Park (2.4))
    through_controller: bool = False
    # what the estimate resolved: checked against the re-run (priors_used, band_interpolation)
    priors_used: dict[str, Any] | None = None
    interpolation: str | None = None
    band_interpolation: list[str] = Field(default_factory=list)


Derivation = Annotated[SimulatedTruth | SimulatedRig | TestRecord, Field(discriminator="type")]


class CertTest(_Strict):
    test_id: str
    controller: str
    kind: BoundKind
    stable: bool
    b_lower: float
    b_upper: float
    band_lower: list[float] | None
    points: list[float] | None
    point_upper: list[float] | None
    confidence: float | None
    derived_from: Derivation


class CertDecision(_Strict):
    controller: str
    status: Literal["certified", "rejected"]
    tests: list[str] = Field(min_length=1)
    inequality: str
    bound: BoundKind
    evidence: dict[str, Any]


class Summary(_Strict):
    tests: int
    tested: list[str]
    certified: list[str]
    rejected: list[str]
    undecided: list[str]
    alpha: float
    certify_level: float
    reject_level: float
    strategy: Literal["park", "ccert"]
    model_unstable: list[str]


class Signature(_Strict):
    algorithm: Literal["ed25519"]
    public_key: str = Field(description="base64 of the raw 32-byte Ed25519 public key")
    fingerprint: str = Field(description="first 32 hex digits of sha256(raw public key)")
    value: str = Field(description="base64 Ed25519 signature of the canonical JSON")


class Certificate(_Strict):
    format: Literal["ccert-certificate/1", "ccert-certificate/2"]
    software: dict[str, str]
    campaign: CampaignInfo
    scaling: Scaling
    plant_model: dict[str, Any]
    controllers: list[ControllerItem]
    band_edges: list[float | Literal["inf"]]
    tests: list[CertTest]
    decisions: list[CertDecision]
    summary: Summary
    digest: str
    signature: Signature | None = None


# ---------------------------------------------------------------- decision evidence


class TestedEvidence(_Strict):
    b_lower: float
    b_upper: float
    certify_level: float
    reject_level: float


class Park216Evidence(_Strict):
    tested: str
    nugap_upper: float
    b_lower: float
    certify_level: float


class Park214Evidence(_Strict):
    tested: str
    nugap_upper: float
    b_upper: float
    reject_level: float


class PointwiseRejectEvidence(_Strict):
    tested: str
    omega: float
    b_upper_at_omega: float
    kappa_at_omega: float
    reject_level: float


class FrequencyWiseEvidence(_Strict):
    stability_test: str
    stability_nugap_upper: float
    b_lower_implied: float
    band_tests: list[str]
    kappa_bands: dict[str, list[float]]
    certify_level: float


# the inequality a decision names → the status it proves and its evidence
TESTED_CERTIFY = "tested: b⁻(P,C) > α"
TESTED_REJECT = "tested: b⁺(P,C) ≤ β"
PARK_CERTIFY = "Park (2.16)"
PARK_REJECT = "Park (2.14)"
POINTWISE_REJECT = "pointwise Vinnicombe: arcsin b⁺_i(ω₀) + arcsin κ_ij(ω₀) ≤ arcsin β"
FREQUENCY_WISE_CERTIFY = "pointwise Vinnicombe: min_k max_i sin(arcsin β_ik − arcsin κ⁺_ijk) > α"

EVIDENCE: dict[str, tuple[Literal["certified", "rejected"], type[_Strict]]] = {
    TESTED_CERTIFY: ("certified", TestedEvidence),
    TESTED_REJECT: ("rejected", TestedEvidence),
    PARK_CERTIFY: ("certified", Park216Evidence),
    PARK_REJECT: ("rejected", Park214Evidence),
    POINTWISE_REJECT: ("rejected", PointwiseRejectEvidence),
    FREQUENCY_WISE_CERTIFY: ("certified", FrequencyWiseEvidence),
}
