"""Campaign specification (``campaign/1``), JSON or YAML.

The minimal form always works::

    {"plant": <system>, "controllers": [{"id": str, "system": <system>}, ...],
     "alpha": float, "strategy": "park" | "ccert"}

Optional: ``"scaling": "none" | "diagonal"`` or explicit diagonal weights
``{"W_i": [...], "W_o": [...]}``; a rejection level ``beta`` or a band
``delta_alpha`` (certify at α − Δα, reject at α + Δα, Park §2.5.2); which
bound kinds a decision may rest on (deterministic only by default);
``accept_asserted_bounds`` (false by default: precomputed bounds without a raw record are
refused; true stores them as kind ``asserted``, see :mod:`ccert.schemas.bound_kind`);
priors for test-data bounds; and, instead of an explicit list, a
controller family over a parameter grid (at most ``MAX_CONTROLLERS`` controllers, the
product of the grid lengths, checked before the family is expanded):

* ``{"family": "tf", "num": [..], "den": [..], "dt": .., "grid": {"rho1": [..], ...}}``
  — coefficients are numbers or parameter names, e.g. Park (2.17)
  ``num: ["rho1", 0], den: [1, "rho2"]``;
* ``{"family": "pi", "kp": [[..]], "ki": [[..]], "vary": [{"gain": "kp",
  "entry": [0, 0], "span": 0.3, "points": 9}, ...]}`` — C(s) = K_P + K_I/s
  with chosen entries varied by ±span (Park §2.6.2).
"""

from __future__ import annotations

import itertools
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    field_validator,
    model_validator,
)

from .controllers import (
    MAX_CONTROLLERS,
    ControllerEntry,
    ControllerSet,
    check_count,
    normalize_entries,
)
from .lti import SSSystem, System, TFSystem, check_system_tag

Coefficient = float | str
MAX_PARAMETERS = 32  # parameters (grid axes or varied gain entries) of a controller family

# Every model here is strict: "0.3" or true where a number is meant is refused, not converted
# (pydantic's lax mode would turn "0.3" into 0.3 and true into 1.0).
_STRICT = ConfigDict(extra="forbid", frozen=True, strict=True)


def _family_size(lengths: list[int], what: str) -> None:
    """A family's size is the product of its grid lengths, refused over the cap before any
    controller is made (a few hundred bytes of grid can name billions of controllers)."""
    if len(lengths) > MAX_PARAMETERS:
        raise ValueError(f"{what}: {len(lengths)} parameters, at most {MAX_PARAMETERS} allowed")
    size = math.prod(lengths)
    if size > MAX_CONTROLLERS:
        raise ValueError(
            f"{what}: the grid names {' × '.join(map(str, lengths))} = {size} controllers, "
            f"at most {MAX_CONTROLLERS} allowed"
        )


class TFFamily(BaseModel):
    """SISO transfer functions whose coefficients are parameters on a grid."""

    model_config = _STRICT

    family: Literal["tf"]
    num: list[Coefficient]
    den: list[Coefficient]
    dt: float | None = None
    grid: dict[str, list[float]] = Field(min_length=1)

    @field_validator("num", "den", mode="before")
    @classmethod
    def _degree(cls, v: Any, info: Any) -> Any:
        from .lti import MAX_STATES

        if isinstance(v, list) and len(v) > MAX_STATES + 1:
            raise ValueError(
                f"{info.field_name}: {len(v)} coefficients, at most {MAX_STATES + 1} "
                f"(degree {MAX_STATES})"
            )
        return v

    @field_validator("grid", mode="before")
    @classmethod
    def _sized(cls, v: Any) -> Any:
        if isinstance(v, dict) and all(isinstance(x, list) for x in v.values()):
            _family_size([len(x) for x in v.values()], "grid")
        return v

    @model_validator(mode="after")
    def _names(self) -> TFFamily:
        used = {c for c in [*self.num, *self.den] if isinstance(c, str)}
        unknown = used - set(self.grid)
        if unknown:
            raise ValueError(f"coefficient parameter(s) {sorted(unknown)} have no grid")
        for k, v in self.grid.items():
            if not v:
                raise ValueError(f"grid.{k} is empty")
        return self

    def expand(self) -> list[ControllerEntry]:
        names = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[k] for k in names)):
            env = dict(zip(names, values, strict=True))

            def ev(c: Coefficient, env: dict[str, float] = env) -> float:
                return env[c] if isinstance(c, str) else float(c)

            cid = ",".join(f"{k}={env[k]:g}" for k in names)
            system = TFSystem(
                type="tf",
                num=[ev(c) for c in self.num],
                den=[ev(c) for c in self.den],
                dt=self.dt,
                name=cid,
            )
            out.append(ControllerEntry(id=cid, system=system))
        return out

    def parameters(self) -> list[dict[str, float]]:
        names = list(self.grid)
        return [
            dict(zip(names, v, strict=True))
            for v in itertools.product(*(self.grid[k] for k in names))
        ]


class GainVariation(BaseModel):
    model_config = _STRICT

    gain: Literal["kp", "ki"]
    # a JSON array (a list here) is the wire form of the pair; its entries stay strict
    entry: Annotated[tuple[StrictInt, StrictInt], Field(strict=False)]
    span: float = Field(gt=0, lt=1)
    points: int = Field(ge=1, le=1000)


class PIFamily(BaseModel):
    """C(s) = K_P + K_I/s with chosen gain entries varied by ±span on a grid."""

    model_config = _STRICT

    family: Literal["pi"]
    kp: list[list[float]]
    ki: list[list[float]]
    vary: list[GainVariation] = Field(min_length=1)

    @field_validator("kp", "ki", mode="before")
    @classmethod
    def _gain_size(cls, v: Any, info: Any) -> Any:
        from .lti import MAX_CHANNELS

        if isinstance(v, list) and (
            len(v) > MAX_CHANNELS or any(isinstance(r, list) and len(r) > MAX_CHANNELS for r in v)
        ):
            raise ValueError(
                f"{info.field_name}: at most {MAX_CHANNELS}x{MAX_CHANNELS} gain entries"
            )
        return v

    @model_validator(mode="before")
    @classmethod
    def _sized(cls, data: Any) -> Any:
        vary = data.get("vary") if isinstance(data, dict) else None
        if isinstance(vary, list):
            pts = [v.get("points") if isinstance(v, dict) else None for v in vary]
            ints = [x for x in pts if isinstance(x, int) and not isinstance(x, bool) and x >= 1]
            if len(ints) == len(pts):
                _family_size(ints, "vary")
            elif len(vary) > MAX_PARAMETERS:
                raise ValueError(f"vary: {len(vary)} entries, at most {MAX_PARAMETERS} allowed")
        return data

    @model_validator(mode="after")
    def _shapes(self) -> PIFamily:
        kp, ki = np.asarray(self.kp, dtype=float), np.asarray(self.ki, dtype=float)
        if kp.ndim != 2 or kp.shape != ki.shape or 0 in kp.shape:
            raise ValueError(f"kp {kp.shape} and ki {ki.shape} must be equal, non-empty matrices")
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(ki))):
            raise ValueError("kp and ki must be finite")
        for v in self.vary:
            r, c = v.entry
            if not (0 <= r < kp.shape[0] and 0 <= c < kp.shape[1]):
                raise ValueError(f"vary entry {v.entry} is outside the {kp.shape} gain matrix")
        return self

    def parameters(self) -> list[dict[str, float]]:
        axes = [
            np.linspace(1 - v.span, 1 + v.span, v.points) if v.points > 1 else np.ones(1)
            for v in self.vary
        ]
        keys = [f"{v.gain}{v.entry[0] + 1}{v.entry[1] + 1}" for v in self.vary]
        return [
            dict(zip(keys, (float(x) for x in f), strict=True)) for f in itertools.product(*axes)
        ]

    def expand(self) -> list[ControllerEntry]:
        out = []
        m, p = len(self.kp), len(self.kp[0])
        for params in self.parameters():
            kp, ki = np.array(self.kp, dtype=float), np.array(self.ki, dtype=float)
            for v, factor in zip(self.vary, params.values(), strict=True):
                (kp if v.gain == "kp" else ki)[v.entry] *= factor
            cid = ",".join(f"{k}x{f:.4g}" for k, f in params.items())
            # x' = e (p integrator states), u = K_I x + K_P e
            system = SSSystem(
                type="ss",
                A=np.zeros((p, p)).tolist(),
                B=np.eye(p).tolist(),
                C=ki.tolist(),
                D=kp.tolist(),
                dt=None,
                name=cid,
            )
            if m != ki.shape[0]:
                raise ValueError("kp and ki shapes differ")
            out.append(ControllerEntry(id=cid, system=system))
        return out


class DiagonalScaling(BaseModel):
    """Explicit constant diagonal scalings W_i (plant inputs), W_o (plant outputs)."""

    model_config = _STRICT

    W_i: list[float] = Field(min_length=1, max_length=100)
    W_o: list[float] = Field(min_length=1, max_length=100)

    @field_validator("W_i", "W_o")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if not all(np.isfinite(x) and x > 0 for x in v):
            raise ValueError("diagonal scalings must be finite and positive")
        return v


class CampaignPriors(BaseModel):
    """Park's priors for the deterministic ETFE bound: M̃, ρ̃, ū, u_max, V̄ or v (the same
    fields as an upload's priors, which override these)."""

    model_config = _STRICT

    M: float | None = Field(default=None, gt=0)
    rho: float | None = Field(default=None, gt=0, lt=1)
    u_bar: float | None = Field(default=None, ge=0, description="0: at rest before the test")
    u_max: float | None = Field(default=None, gt=0)
    noise_bound: float | None = Field(default=None, ge=0)
    noise_amplitude: float | None = Field(
        default=None, ge=0, description="|v_i(t)| ≤ this on every measured channel"
    )
    from_model_safety: float | None = Field(
        default=None, ge=1, description="derive the priors from T(P̂, C) with this factor"
    )

    @model_validator(mode="after")
    def _one_noise(self) -> CampaignPriors:
        if self.noise_bound is not None and self.noise_amplitude is not None:
            raise ValueError("give either noise_bound or noise_amplitude, not both")
        return self


class SampledFrom(BaseModel):
    """A campaign that is the sampled version of a continuous-time one (``ccert discretize``):
    the plant model and every controller ZOH-discretized at ``dt``."""

    model_config = _STRICT

    dt: float = Field(gt=0, allow_inf_nan=False)
    method: Literal["zoh"] = "zoh"
    loop: str = Field(
        default="T(P_d, C_d): plant and controllers ZOH-discretized at dt", max_length=500
    )


class Campaign(BaseModel):
    model_config = _STRICT

    version: Literal[1] = 1
    name: str | None = None
    plant: System
    controllers: list[ControllerEntry | System] | TFFamily | PIFamily
    alpha: float
    beta: float | None = None
    delta_alpha: float | None = Field(default=None, ge=0)
    strategy: Literal["park", "ccert"] = "ccert"
    scaling: Literal["none", "diagonal"] | DiagonalScaling = "none"
    allow_statistical: bool = False
    accept_asserted_bounds: bool = Field(
        default=False,
        description="accept precomputed bounds uploaded without a raw record (stored as kind "
        "'asserted', the uploader's word, shown as such; decisions resting on them are "
        "'asserted' and no certificate is issued over them); by default a campaign takes "
        "raw records (and simulated-truth results) only",
    )
    priors: CampaignPriors | None = None
    sampled: SampledFrom | None = None
    margin_floor: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        allow_inf_nan=False,
        description="live tests (ccert lab run) stop as unsafe when the live margin of the "
        "tested loop is under this: a deterministic b⁺, or the statistical estimate; a lab's "
        "own --margin-floor applies too, the stricter of the two wins",
    )

    estimate_through_controller: bool = Field(
        default=False,
        description="the rig runs each tested controller exactly as given (its discrete "
        "realization on the record's sample time): a record of fewer experiments than inputs "
        "is estimated as T̂ = X̂·[C, I] (Park (2.4)), so m of a standard design's p + m "
        "experiments bound b(P, C) and a live test can stop from experiment m on; every "
        "such record must show u − C(r − y) − d within its noise bound, or it is refused "
        "(docs/estimation.md); needs a discrete-time campaign",
    )

    @field_validator("alpha")
    @classmethod
    def _alpha(cls, v: float) -> float:
        if not (np.isfinite(v) and 0.0 <= v < 1.0):
            raise ValueError(f"alpha must be in [0, 1), got {v!r}")
        return v

    @field_validator("beta")
    @classmethod
    def _beta(cls, v: float | None) -> float | None:
        if v is not None and not (np.isfinite(v) and 0.0 <= v < 1.0):
            raise ValueError(f"beta must be in [0, 1), got {v!r}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _bare_entries(cls, data: Any) -> Any:
        if isinstance(data, dict):
            check_system_tag(data.get("plant"), "plant")
        if isinstance(data, dict) and isinstance(data.get("controllers"), list):
            check_count(data["controllers"], "controllers")
            # the controller-set normalization: bare systems get ids
            return {**data, "controllers": normalize_entries(data["controllers"])}
        return data

    @model_validator(mode="after")
    def _levels(self) -> Campaign:
        if self.beta is not None and self.delta_alpha is not None:
            raise ValueError("give either beta or delta_alpha, not both")
        if self.delta_alpha is not None and self.alpha - self.delta_alpha < 0:
            raise ValueError("alpha - delta_alpha must be ≥ 0")
        if self.delta_alpha is not None and self.alpha + self.delta_alpha >= 1:
            raise ValueError("alpha + delta_alpha must be < 1")
        if self.estimate_through_controller and self.plant.dt is None:
            raise ValueError(
                "estimate_through_controller: the plant is continuous-time; T = X·[C, I] holds "
                "for the sampled loop only when C is the discrete controller the rig runs "
                "(discretize the campaign: ccert discretize)"
            )
        return self

    @property
    def certify_level(self) -> float:
        return self.alpha - (self.delta_alpha or 0.0)

    @property
    def reject_level(self) -> float:
        if self.beta is not None:
            return self.beta
        return self.alpha + (self.delta_alpha or 0.0)

    def controller_entries(self) -> list[ControllerEntry]:
        if isinstance(self.controllers, TFFamily | PIFamily):
            return self.controllers.expand()
        return [
            e if isinstance(e, ControllerEntry) else ControllerEntry(id=str(k), system=e)
            for k, e in enumerate(self.controllers)
        ]

    def controller_set(self) -> ControllerSet:
        """The expanded, validated controller list (ids unique, sizes and dt consistent)."""
        return ControllerSet(controllers=self.controller_entries())

    def family_parameters(self) -> list[dict[str, float]] | None:
        """Parameter values of each controller for a family (for maps), else None."""
        if isinstance(self.controllers, TFFamily | PIFamily):
            return self.controllers.parameters()
        return None
