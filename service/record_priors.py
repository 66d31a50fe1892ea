"""The priors of an uploaded record: the upload's own, completed from the campaign's.

Park Thm 4.2.2 / 4.3.1 need the envelope M̃, ρ̃ (or a safety factor to derive it from the
model loop), ū, u_max and a noise bound V̄ beyond the data.  An upload may give each; what it
leaves out comes from the campaign's ``priors``; a prior that is still missing refuses the
upload with :class:`PriorsError` (one line, naming the field), before anything is stored.
"""

from __future__ import annotations

from typing import Literal

from ccert.schemas.campaign import CampaignPriors
from ccert.schemas.record_meta import RecordMeta
from ccert.schemas.record_upload import EstimatePriors, UploadPriors
from ccert.workers.error_bounds import noise_bound_from_amplitude


class PriorsError(ValueError):
    """A prior is missing or inconsistent; one line, names the field."""


def resolve_priors(
    upload: UploadPriors,
    campaign: CampaignPriors | None,
    meta: RecordMeta,
    *,
    allow_statistical: bool = False,
) -> EstimatePriors:
    """The upload's priors, completed from the campaign's; :class:`PriorsError` if one is
    still missing, or if the upload asks for a V̄ from the data (a statistical fact) where
    the campaign does not allow statistical bounds (module docstring)."""
    c = campaign or CampaignPriors()
    src: dict[str, str] = {}
    M: float | None = None
    rho: float | None = None
    safety: float | None = None
    envelope: Literal["explicit", "model"]
    if upload.M is not None:
        envelope, M, rho, src["envelope"] = "explicit", upload.M, upload.rho, "upload"
    elif upload.from_model_safety is not None:
        envelope, safety, src["envelope"] = "model", upload.from_model_safety, "upload"
    elif c.M is not None and c.rho is not None:
        envelope, M, rho, src["envelope"] = "explicit", c.M, c.rho, "campaign"
    elif c.from_model_safety is not None:
        envelope, safety, src["envelope"] = "model", c.from_model_safety, "campaign"
    else:
        raise PriorsError(
            "priors.M: the envelope σ̄(H(n)) ≤ M̃ρ̃ⁿ of the tested loop is "
            "needed: give M and rho, or from_model_safety, in the upload or "
            "the campaign's priors"
        )
    if upload.u_bar is not None:
        u_bar, src["u_bar"] = upload.u_bar, "upload"
    elif c.u_bar is not None:
        u_bar, src["u_bar"] = c.u_bar, "campaign"
    else:
        raise PriorsError(
            "priors.u_bar: needed: the bound on the injected amplitude before "
            "the pre-experiment (0 if the loop was at rest)"
        )
    if upload.u_max is not None:
        u_max, src["u_max"] = upload.u_max, "upload"
    elif c.u_max is not None:
        u_max, src["u_max"] = c.u_max, "campaign"
    else:
        u_max, src["u_max"] = max(meta.design.u_max), "design"
    d = meta.design
    amp: float | None = None
    V: float | None
    confidence: float | None = None
    looks = 1
    if upload.noise_from_data is not None:
        if not allow_statistical:
            raise PriorsError(
                "priors.noise_from_data: a V̄ estimated from the data gives a statistical "
                "bound, and this campaign does not allow statistical bounds "
                "(allow_statistical: false); give noise_bound or noise_amplitude"
            )
        V, confidence = None, upload.noise_from_data
        looks = upload.noise_from_data_looks or 1
        src["noise_bound"] = f"estimated from the record at confidence {confidence:g}" + (
            f" over {looks} looks (a sequential stop)" if looks > 1 else ""
        )
    elif upload.noise_bound is not None:
        V, src["noise_bound"] = upload.noise_bound, "upload"
    elif upload.noise_amplitude is not None or c.noise_amplitude is not None:
        amp = upload.noise_amplitude if upload.noise_amplitude is not None else c.noise_amplitude
        assert amp is not None
        channels = len(meta.output_names) + len(meta.input_names)
        V = noise_bound_from_amplitude(amp, d.n_period * d.periods, channels, len(d.Q[0]))
        src["noise_bound"] = (
            "upload noise_amplitude"
            if upload.noise_amplitude is not None
            else "campaign noise_amplitude"
        )
    elif c.noise_bound is not None:
        V, src["noise_bound"] = c.noise_bound, "campaign"
    else:
        raise PriorsError(
            "priors.noise_bound: needed: V̄ ≥ σ̄ of the noise DFT matrix, or "
            "noise_amplitude v with |v(t)| ≤ v on every measured channel (a "
            "bound estimated from the data would only be statistical)"
        )
    return EstimatePriors(
        envelope=envelope,
        M=M,
        rho=rho,
        safety=safety,
        u_max=u_max,
        u_bar=u_bar,
        noise_bound=V,
        noise_amplitude=amp,
        confidence=confidence,
        looks=looks,
        sources=src,
    )
