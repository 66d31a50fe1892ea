"""A lab that runs each test on the simulated rig and bounds b(P, C) from the record.

``RigLab`` implements the runner's ``Lab`` protocol with the estimation stack
of docs/estimation.md: design Park's standard test signal for the loop, simulate it on
the (scaled) truth with measurement noise, form the ETFE and the deterministic
bound (Park Thm 4.3.1 with the tighter between-bin bound), and turn the bound
into a ``TestFact``.

What each number of the fact is, and why it holds whenever the priors hold, is in
:mod:`ccert.workers.record_facts` (the same numbers a ``campaign.estimate`` job computes
from an uploaded record): b bounds (Park Thm 4.3.1), band-wise lower bounds from the tighter
of Park's Lipschitz cones and the periodic-interpolation envelope, pointwise upper bounds,
and ``stable`` (a growth warning ⇒ not stable; data cannot prove stability).  The design
always excites the two bins next to every probe point, so off-bin points pay at most Park's
Λπ/N.  If the data contradict the priors every number is replaced by the trivial ones.

Continuous time: the rig samples the loop at ``dt`` (DAC hold, exact ZOH of
T(P, C)); every bound above is on the sampled loop T_d the rig measures,
b(ω) := 1/σ̄(T_d(e^{jω·dt})) (ω folded into [0, π/dt]).  It equals the
continuous b(P, C)(ω) only up to the sampling error; see the report.

Priors against the truth (simulation only, ``check_priors``): the lab knows
the truth, so it checks that the envelope holds for the tested loop and that
the realized noise is within V̄.  A failed prior is a *prior violation*: it is
raised (``PriorViolation``) or, with ``on_prior_violation="withdraw"``,
recorded and the test returns only trivial bounds.  An unstable truth loop
whose record shows growth is not a violation (the test revealed it).

Every test is reproducible from ``lab.recipes[test_id]`` (JSON); see
:func:`verify_rig_test`.

The numerics after the simulation (and the geometry above) live in
:mod:`ccert.workers.record_facts`: the ``campaign.estimate`` job runs the same
:func:`~ccert.workers.record_facts.estimate_record` on a record a test team uploads.

One concept, one module (about 690 lines): the simulated rig lab: the test design, the
simulation and the record's fact for one tested loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ccert.schemas.documents import parse_system
from ccert.schemas.lti import from_state_space
from ccert.workers.error_bounds import (
    MarginBound,
    Priors,
    envelope_M,
    noise_bound_from_amplitude,
    priors_from_model,
)
from ccert.workers.excitation import DesignError, ExcitationDesign, standard_design
from ccert.workers.lti import FloatArray, StateSpace
from ccert.workers.record_facts import (  # noqa: F401  (re-exported: the lab's geometry)
    CONE_RTOL,
    THETA_ATOL,
    TWO_PI,
    FactNumbers,
    estimate_record,
    fold_interval,
    fold_point,
    lower_cone_at,
    numbers_from_bound,
    plant_frf,
    sup_upper_cones,
    trivial_numbers,
)
from ccert.workers.rig import RigOutput, simulate, true_loop

from .engine import TestFact

RECIPE_FORMAT = "ccert-rig-recipe/1"
VERIFY_RTOL, VERIFY_ATOL = 1e-6, 1e-12


class PriorViolation(ValueError):
    """A prior of a simulated test does not hold for the truth (a setup error)."""


@dataclass(frozen=True)
class RigConfig:
    """How the lab runs and evaluates a test.

    Design: Park's standard test signal with ``n_period`` samples per period,
    ``periods`` recorded periods, a pre-experiment of ``n_pre`` samples
    (default: one period), amplitude ``amplitude`` per channel (= u_max), and
    every bin excited (``max_bins=None``) or a thinned set (plus the bins next
    to each probe point).  ``dt``: sample time for continuous-time loops
    (discrete loops use their own).

    Priors: ``priors`` (explicit; its M̃ and ρ̃ are used, u_max, ū and V̄ come
    from the experiment) or, with ``priors=None``, derived from the model loop
    T(P̂, C) with ``safety`` (``priors_from_model``; the lab needs P̂).

    Noise: ``noise`` level per measured channel, ``noise_kind`` "uniform"
    (|v| ≤ level: V̄ from the amplitude, deterministic) or "gaussian" (then a
    ``noise_bound`` V̄ must be given, or ``statistical=True``), AR(1)
    ``noise_color``.  ``statistical=True``: V̄ is estimated from the data (needs
    ``periods ≥ 2``) and the bound is labelled "statistical" at ``confidence``.
    """

    n_period: int = 4096
    periods: int = 1
    n_pre: int | None = None
    max_bins: int | None = None
    amplitude: float = 1.0
    dt: float | None = None
    initial: Literal["rest", "consecutive", "random"] = "rest"
    u_bar: float = 0.0  # history amplitude for initial="random"
    noise: float = 1e-3
    noise_kind: Literal["uniform", "gaussian"] = "uniform"
    noise_color: float = 0.0
    noise_bound: float | None = None
    seed: int = 0
    priors: Priors | None = None
    safety: float = 3.0
    statistical: bool = False
    confidence: float = 0.95
    check_priors: bool = True
    on_prior_violation: Literal["raise", "withdraw"] = "raise"


# --------------------------------------------------------------------------- the lab


@dataclass
class RigLab:
    """The runner's ``Lab`` with the simulated rig and Park's deterministic bound.

    ``truth``/``model`` are the *scaled* truth P and model P̂ (W_o P W_i); the
    controllers passed to :meth:`run_test` are scaled too.  ``model`` is needed
    only when the priors come from the model (``config.priors is None``).
    After each test, ``recipes[test_id]`` holds the JSON recipe that
    :func:`verify_rig_test` reproduces it from, ``records[test_id]`` the
    estimate's warnings, the prior checks and any violation, ``frf[test_id]``
    the plant FRF recovered from T̂ at the probe points (ranking only), and
    ``violations`` every prior violation met.
    """

    truth: StateSpace
    band_edges: FloatArray
    points: FloatArray
    config: RigConfig = field(default_factory=RigConfig)
    model: StateSpace | None = None
    recipes: dict[str, dict[str, Any]] = field(default_factory=dict)
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    frf: dict[str, np.ndarray] = field(default_factory=dict)
    violations: list[str] = field(default_factory=list)
    _count: int = 0

    def run_test(self, test_id: str, controller: StateSpace, index: int) -> TestFact:
        seed = int(np.random.SeedSequence([self.config.seed, self._count]).generate_state(1)[0])
        self._count += 1
        recipe, reason = make_recipe(
            self.config, self.truth, controller, self.points, self.model, seed
        )
        if recipe is None:
            fact = trivial_fact(test_id, index, self.band_edges, self.points)
            self.records[test_id] = {"recipe": None, "skipped": reason}
            self.recipes[test_id] = {"format": RECIPE_FORMAT, "skipped": reason}
            return fact
        fact, info = execute_recipe(
            recipe,
            self.truth,
            controller,
            self.band_edges,
            self.points,
            test_id=test_id,
            index=index,
        )
        self.recipes[test_id] = recipe
        self.records[test_id] = info
        if info["frf"] is not None:
            self.frf[test_id] = info.pop("frf")
        else:
            info.pop("frf")
        if info["violation"] is not None:
            self.violations.append(f"{test_id}: {info['violation']}")
        return fact


def trivial_fact(
    test_id: str,
    index: int,
    band_edges: FloatArray,
    points: FloatArray,
    kind: Literal["deterministic", "statistical"] = "deterministic",
    confidence: float | None = None,
) -> TestFact:
    """Bounds that hold whatever the truth: b ∈ [0, 1], not known stable."""
    return to_fact(trivial_numbers(band_edges, points, kind, confidence), test_id, index)


def to_fact(n: FactNumbers, test_id: str, index: int) -> TestFact:
    """The engine's fact of a record's numbers (:mod:`ccert.workers.record_facts`)."""
    return TestFact(
        test_id,
        index,
        n.b_lower,
        n.b_upper,
        n.kind,
        n.stable,
        n.confidence,
        n.band_lower,
        n.points,
        n.point_upper,
    )


def _sample_time(config: RigConfig, controller: StateSpace, truth: StateSpace) -> float:
    dt = controller.dt if controller.dt is not None else truth.dt
    if dt is not None:
        return float(dt)
    if config.dt is None:
        raise ValueError("continuous-time loop: RigConfig.dt (the rig's sample time) is needed")
    return float(config.dt)


def _design_bins(config: RigConfig, dt: float, points: FloatArray) -> list[int]:
    N = config.n_period
    top = N // 2 - 1 if N % 2 == 0 else N // 2
    if config.max_bins is None or config.max_bins >= top:
        return list(range(1, top + 1))
    idx = np.unique(np.round(np.linspace(0, top - 1, config.max_bins)).astype(int))
    bins = {int(i) + 1 for i in idx}
    for w in points:  # the two bins next to each probe point (Lipschitz reach)
        x = fold_point(float(w) * dt) * N / TWO_PI
        for b in (math.floor(x), math.ceil(x)):
            if 1 <= b <= top:
                bins.add(int(b))
    return sorted(bins)


def _u_bar(config: RigConfig) -> float:
    if config.initial == "rest":
        return 0.0
    if config.initial == "consecutive":
        return float(config.amplitude)  # earlier experiments, |Q s| ≤ amplitude per channel
    return float(config.u_bar)


def _noise_bound(config: RigConfig, n_record: int, n_channels: int, n_exp: int) -> float | None:
    if config.statistical:
        return None
    if config.noise_bound is not None:
        return float(config.noise_bound)
    if config.noise_kind == "uniform":
        return noise_bound_from_amplitude(float(config.noise), n_record, n_channels, n_exp)
    raise ValueError(
        "gaussian noise has no deterministic bound: give RigConfig.noise_bound "
        "(checked against the realized noise) or set statistical=True"
    )


def _priors_dict(p: Priors) -> dict[str, Any]:
    return {
        "M": p.M,
        "rho": p.rho,
        "u_bar": p.u_bar,
        "u_max": p.u_max,
        "noise_bound": p.noise_bound,
        "source": p.source,
        "safety": p.safety,
        "rho_model": p.rho_model,
        "noise_amplitude": p.noise_amplitude,
    }


def _priors_from(d: dict[str, Any]) -> Priors:
    return Priors(
        M=float(d["M"]),
        rho=float(d["rho"]),
        u_bar=float(d["u_bar"]),
        u_max=float(d["u_max"]),
        noise_bound=None if d["noise_bound"] is None else float(d["noise_bound"]),
        source=str(d["source"]),
        safety=d["safety"],
        rho_model=d["rho_model"],
        noise_amplitude=d.get("noise_amplitude"),
    )


def _noise_amplitude(config: RigConfig) -> float | None:
    """v with |v(t)| ≤ v when V̄ comes from the uniform noise's amplitude, else None."""
    if config.statistical or config.noise_bound is not None or config.noise_kind != "uniform":
        return None
    return float(config.noise)


def _derive_priors(
    source: str,
    model: StateSpace | None,
    controller: StateSpace,
    dt: float,
    safety: float | None,
    explicit: Priors | None,
    u_max: float,
    u_bar: float,
    V: float | None,
    amplitude: float | None = None,
) -> Priors:
    if source == "model":
        if model is None:
            raise ValueError("priors from the model: the lab needs the scaled model P̂")
        assert safety is not None
        return priors_from_model(
            true_loop(model, controller, dt),
            safety=safety,
            u_max=u_max,
            u_bar=u_bar,
            noise_bound=V,
            noise_amplitude=amplitude,
        )
    assert explicit is not None
    return Priors(
        M=explicit.M,
        rho=explicit.rho,
        u_bar=u_bar,
        u_max=u_max,
        noise_bound=V,
        source="request",
        noise_amplitude=amplitude,
    )


def make_recipe(
    config: RigConfig,
    truth: StateSpace,
    controller: StateSpace,
    points: FloatArray,
    model: StateSpace | None,
    seed: int,
) -> tuple[dict[str, Any] | None, str | None]:
    """The JSON recipe of one test (design, seed, noise, priors), or (None, reason)."""
    dt = _sample_time(config, controller, truth)
    p, m = truth.n_outputs, truth.n_inputs
    n_pre = config.n_period if config.n_pre is None else config.n_pre
    if config.statistical and config.periods < 2:
        raise ValueError("statistical bounds need at least 2 recorded periods")
    bins = _design_bins(config, dt, points)
    n_exp = p + m  # the standard design runs q = p + m experiments
    V = _noise_bound(config, config.n_period * config.periods, p + m, n_exp)
    u_bar = _u_bar(config)
    source = "request" if config.priors is not None else "model"
    if source == "model" and model is None:
        raise ValueError("priors from the model: RigLab needs the scaled model P̂ (model=...)")
    try:
        pr = _derive_priors(
            source,
            model,
            controller,
            dt,
            config.safety,
            config.priors,
            float(config.amplitude),
            u_bar,
            V,
            _noise_amplitude(config),
        )
    except ValueError as exc:
        return None, f"no priors for this loop: {exc}"
    recipe: dict[str, Any] = {
        "format": RECIPE_FORMAT,
        "dt": dt,
        "loop": "discrete T(P, C)"
        if truth.dt is not None and controller.dt is not None
        else f"sampled loop: exact ZOH of the continuous T(P, C) at dt = {dt:g} s",
        "design": {
            "method": "standard",
            "n_period": config.n_period,
            "periods": config.periods,
            "n_pre": n_pre,
            "amplitude": float(config.amplitude),
            "bins": _runs(bins),
        },
        "seed": seed,
        "initial": {"mode": config.initial, "u_bar": u_bar},
        "noise": {
            "level": float(config.noise),
            "kind": config.noise_kind,
            "color": float(config.noise_color),
            "bound": V,
        },
        "priors": _priors_dict(pr),
        "model": None
        if source == "request" or model is None
        else from_state_space(model).model_dump(mode="json"),
        "estimate": {
            "statistical": bool(config.statistical),
            "confidence": float(config.confidence),
        },
        "check_priors": bool(config.check_priors),
        "on_prior_violation": config.on_prior_violation,
    }
    return recipe, None


def _design_of(recipe: dict[str, Any], n_inputs: int) -> ExcitationDesign:
    d = recipe["design"]
    if d["method"] != "standard":
        raise DesignError(f"recipe design method {d['method']!r} is not supported")
    return standard_design(
        dt=float(recipe["dt"]),
        n_inputs=n_inputs,
        n_period=int(d["n_period"]),
        periods=int(d["periods"]),
        n_pre=int(d["n_pre"]),
        amplitude=float(d["amplitude"]),
        bins=_unruns(d["bins"]),
    )


def _runs(bins: list[int]) -> list[list[int]]:
    """Sorted bins as inclusive runs [[first, last], ...] (compact in JSON)."""
    out: list[list[int]] = []
    for b in bins:
        if out and b == out[-1][1] + 1:
            out[-1][1] = b
        else:
            out.append([b, b])
    return out


def _unruns(runs: list[list[int]]) -> list[int]:
    return [b for a, z in runs for b in range(int(a), int(z) + 1)]


def realized_noise_bound(noise: FloatArray, design: ExcitationDesign) -> float:
    """max over excited bins of σ̄(𝕍^l): K·N-record DFT (1/√(K·N)) of the noise, outputs × exps."""
    v = np.asarray(noise, dtype=float)  # (e, L, ch)
    L = v.shape[1]
    Vf = np.fft.rfft(v, axis=1) / math.sqrt(L)
    idx = np.asarray(design.excited_bins(), dtype=int) * design.periods
    M = np.transpose(Vf[:, idx, :], (1, 2, 0))  # (nb, ch, e)
    return float(np.max(np.linalg.svd(M, compute_uv=False)[:, 0]))


def check_priors_against_truth(
    truth: StateSpace,
    controller: StateSpace,
    dt: float,
    pr: Priors,
    noise: FloatArray | None,
    design: ExcitationDesign,
) -> dict[str, Any]:
    """Envelope and noise priors checked on the tested (sampled) truth loop."""
    Td = true_loop(truth, controller, dt)
    srad = float(np.max(np.abs(np.linalg.eigvals(Td.A)))) if Td.n_states else 0.0
    M_true = envelope_M(Td, pr.rho) if srad < 1 else math.inf
    out: dict[str, Any] = {
        "spectral_radius": srad,
        "truth_stable": srad < 1,
        "envelope_M_truth": M_true if math.isfinite(M_true) else "inf",
        "envelope_ok": bool(M_true <= pr.M),
    }
    if pr.noise_bound is not None and noise is not None:
        Vr = realized_noise_bound(noise, design)
        out["noise_realized"] = Vr
        out["noise_ok"] = bool(Vr <= pr.noise_bound)
    else:
        out["noise_ok"] = True
    return out


def simulate_recipe(
    recipe: dict[str, Any], truth: StateSpace, controller: StateSpace
) -> tuple[ExcitationDesign, RigOutput]:
    """The record of one test exactly as the recipe says: the design and the rig's output
    (what a lab would record, plus the noise it added)."""
    if recipe.get("format") != RECIPE_FORMAT:
        raise ValueError(f"recipe format {recipe.get('format')!r}, expected {RECIPE_FORMAT!r}")
    design = _design_of(recipe, truth.n_outputs + truth.n_inputs)
    nz = recipe["noise"]
    out = simulate(
        truth,
        controller,
        design,
        rng=np.random.default_rng(int(recipe["seed"])),
        noise=float(nz["level"]),
        noise_kind=str(nz["kind"]),
        noise_color=float(nz["color"]),
        initial=str(recipe["initial"]["mode"]),
        u_bar=float(recipe["initial"]["u_bar"]),
    )
    return design, out


def execute_recipe(
    recipe: dict[str, Any],
    truth: StateSpace,
    controller: StateSpace,
    band_edges: FloatArray,
    points: FloatArray,
    *,
    test_id: str = "T",
    index: int = 0,
) -> tuple[TestFact, dict[str, Any]]:
    """Simulate, estimate and bound one test exactly as the recipe says.

    After the simulation this is :func:`ccert.workers.record_facts.estimate_record`, the
    same function a ``campaign.estimate`` job runs on an uploaded record; the lab adds the
    check of the priors against the truth it knows.
    """
    design, out = simulate_recipe(recipe, truth, controller)
    p = truth.n_outputs
    dt = float(recipe["dt"])
    pr = _priors_from(recipe["priors"])
    est_cfg = recipe["estimate"]
    info: dict[str, Any] = {
        "recipe": recipe,
        "warnings": [],
        "violation": None,
        "prior_check": None,
        "frf": None,
    }
    check = None
    if recipe["check_priors"]:
        check = check_priors_against_truth(truth, controller, dt, pr, out.noise, design)
        info["prior_check"] = check
    statistical = bool(est_cfg["statistical"])
    conf = float(est_cfg["confidence"])
    kind: Literal["deterministic", "statistical"] = (
        "statistical" if statistical else "deterministic"
    )
    r = estimate_record(
        out.injected,
        out.measured,
        design,
        n_outputs=p,
        priors=pr,
        band_edges=band_edges,
        points=points,
        statistical=statistical,
        confidence=conf,
    )
    if r.status == "estimation_failed":
        info["warnings"] = [f"estimation failed: {r.reason}"]
        return trivial_fact(
            test_id, index, band_edges, points, kind, conf if statistical else None
        ), info
    info["warnings"] = list(r.warnings)
    info["growth_ratio"] = r.growth_ratio if r.growth_ratio is not None else math.inf
    growth = r.growth
    if check is not None:
        problems = []
        if not check["envelope_ok"] and not (not check["truth_stable"] and growth):
            what = (
                "the tested loop is unstable but the record shows no growth"
                if not check["truth_stable"]
                else f"σ̄(H(n)) ≤ M̃ρ̃ⁿ fails: least M for ρ̃ = {pr.rho:.6g} is "
                f"{check['envelope_M_truth']}, prior M̃ = {pr.M:.6g}"
            )
            problems.append(
                f"envelope prior ({pr.source}"
                f"{'' if pr.safety is None else f', safety {pr.safety:g}'}): {what}"
            )
        if not check["noise_ok"]:
            problems.append(
                f"noise prior: realized σ̄(𝕍) = {check['noise_realized']:.6g} > "
                f"V̄ = {pr.noise_bound:.6g}"
            )
        if problems:
            msg = "; ".join(problems)
            info["violation"] = msg
            if recipe["on_prior_violation"] == "raise":
                raise PriorViolation(f"{test_id}: prior violation: {msg}")
            return trivial_fact(
                test_id, index, band_edges, points, kind, conf if statistical else None
            ), info
    if r.status == "withdrawn":
        # the data contradict the priors (b_upper < b_lower, the estimate withdrew its
        # lower bound): some prior is false, so no number of this test can be trusted
        info["warnings"].append("data contradict the priors: only trivial bounds returned")
        return trivial_fact(
            test_id, index, band_edges, points, kind, conf if statistical else None
        ), info
    if r.status != "ok":  # saturation or leakage: Park's bound does not apply
        info["warnings"].append(f"{r.reason}: only trivial bounds returned")
        return trivial_fact(
            test_id, index, band_edges, points, kind, conf if statistical else None
        ), info
    info["frf"] = r.frf
    return to_fact(r.numbers, test_id, index), info


def fact_from_bound(
    b: MarginBound,
    pr: Priors,
    growth: bool,
    band_edges: FloatArray,
    points: FloatArray,
    *,
    test_id: str,
    index: int,
    kind: Literal["deterministic", "statistical"] = "deterministic",
) -> TestFact:
    """The TestFact of a bound: b bounds, band-wise lower and pointwise upper bounds
    (:func:`ccert.workers.record_facts.numbers_from_bound`)."""
    return to_fact(numbers_from_bound(b, pr, growth, band_edges, points, kind), test_id, index)


def _plant_frf(
    T: np.ndarray, omega: FloatArray, dt: float, points: FloatArray, p: int
) -> np.ndarray | None:
    """P̃ = T₁₂ T₂₂⁻¹ at the bin nearest each probe point; ranking only (``plant_frf``)."""
    return plant_frf(T, omega, dt, points, p)


# --------------------------------------------------------------------------- verification


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= VERIFY_ATOL + VERIFY_RTOL * max(abs(a), abs(b))


def verify_rig_test(
    stored_test: dict[str, Any],
    truth: StateSpace,
    controller: StateSpace,
    band_edges: FloatArray,
    points: FloatArray,
    recipe: dict[str, Any],
) -> list[str]:
    """Re-simulate and re-estimate a stored test from its recipe; the mismatches (empty: OK).

    ``truth`` and ``controller`` are the scaled systems the lab saw.  Model-derived
    priors are re-derived from the recipe's model and compared; a prior that does
    not hold for the truth (when the recipe checked priors) is reported.
    """
    tid = str(stored_test.get("test_id", "test"))
    msgs: list[str] = []
    if recipe.get("skipped"):
        ref = trivial_fact(tid, 0, band_edges, points)
        again: TestFact | None = ref
    else:
        try:
            pr = _priors_from(recipe["priors"])
            if pr.source == "model":
                if recipe.get("model") is None:
                    msgs.append(f"{tid}: priors from the model but the recipe has no model")
                else:
                    model = parse_system(recipe["model"], "recipe model")
                    ctrl_dt = float(recipe["dt"])
                    re = priors_from_model(
                        true_loop(model, controller, ctrl_dt),
                        safety=float(pr.safety or 1.0),
                        u_max=pr.u_max,
                        u_bar=pr.u_bar,
                        noise_bound=pr.noise_bound,
                        noise_amplitude=pr.noise_amplitude,
                    )
                    for name in ("M", "rho"):
                        if not _close(getattr(re, name), getattr(pr, name)):
                            msgs.append(
                                f"{tid}: prior {name} = {getattr(pr, name)!r} is not "
                                f"what the model gives ({getattr(re, name)!r})"
                            )
            # the verifier knows the truth: it always checks the priors against it
            recipe_v = {**recipe, "on_prior_violation": "withdraw", "check_priors": True}
            again, info = execute_recipe(
                recipe_v, truth, controller, band_edges, points, test_id=tid
            )
            # a violated prior is a failure unless the test was withdrawn to trivial
            # bounds (then the comparison below checks that the stored bounds are those)
            if info["violation"] is not None and recipe.get("on_prior_violation") != "withdraw":
                msgs.append(f"{tid}: prior violation: {info['violation']}")
        except (KeyError, TypeError, ValueError) as exc:
            return [*msgs, f"{tid}: cannot re-run the recipe: {type(exc).__name__}: {exc}"]
    assert again is not None
    if "stable" in stored_test and bool(stored_test["stable"]) != again.stable:
        msgs.append(f"{tid}: stable {stored_test['stable']} vs {again.stable} re-run")
    if "kind" in stored_test and stored_test["kind"] != again.kind:
        msgs.append(f"{tid}: kind {stored_test['kind']!r} vs {again.kind!r} re-run")
    for name in ("b_lower", "b_upper"):
        if name in stored_test and not _close(float(stored_test[name]), getattr(again, name)):
            msgs.append(f"{tid}: {name} {stored_test[name]!r} vs {getattr(again, name)!r} re-run")
    for name in ("band_lower", "point_upper", "points"):
        stored = stored_test.get(name)
        new = getattr(again, name)
        if stored is None:
            continue
        if new is None or len(stored) != len(new):
            msgs.append(
                f"{tid}: {name} has {len(stored)} entries, re-run has "
                f"{0 if new is None else len(new)}"
            )
            continue
        for k, (x, y) in enumerate(zip(stored, new, strict=True)):
            if not _close(float(x), float(y)):
                msgs.append(f"{tid}: {name}[{k}] {x!r} vs {float(y)!r} re-run")
    return msgs
