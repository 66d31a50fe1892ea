"""``ccert excite``, ``ccert simulate`` and ``ccert estimate`` (docs/estimation.md).

* excite: an excitation design for measuring T(P, C) (Park's standard signal or
  Regan's zippered multisine), written as JSON (optionally also the time series).
* simulate: run the design on a truth plant and controller (the rig) into an NPZ record.
* estimate: the margin b(P, C) with bounds from a record.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ccert.progress import add_progress_option, note
from ccert.schemas.documents import SchemaError, load_system, read_document


def register(sub: Any) -> None:
    e = sub.add_parser("excite", help="design an excitation for measuring T(P,C)")
    e.add_argument("--plant", required=True)
    e.add_argument("--controller", required=True)
    e.add_argument("--method", choices=["standard", "zippered"], default="standard")
    e.add_argument("--samples", type=int, default=1024, help="samples per period N")
    e.add_argument("--pre", type=int, default=None, help="pre-experiment N_r (default N/2)")
    e.add_argument("--periods", type=int, default=2)
    e.add_argument("--amplitude", type=float, default=1.0)
    e.add_argument("--dt", type=float, default=None, help="sample time for continuous systems")
    e.add_argument(
        "--band",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=None,
        help="excited band in rad/s",
    )
    e.add_argument("--max-bins", type=int, default=None)
    e.add_argument("--timeseries", default=None, help="also write the time series (.npz/.csv)")
    e.add_argument(
        "--plan",
        action="store_true",
        help="choose N, N_r and K: the shortest standard design whose predicted "
        "deterministic b⁻ reaches --target·b(P̂,C), or certifies at --alpha when "
        "b ≥ α + --margin (needs --noise-amplitude; priors from the model loop "
        "with --safety)",
    )
    e.add_argument(
        "--noise-amplitude",
        type=float,
        default=None,
        help="plan: |v(t)| ≤ this on every measured channel",
    )
    e.add_argument("--target", type=float, default=0.95, help="plan: b⁻/b(P̂,C) to reach")
    e.add_argument(
        "--alpha",
        type=float,
        default=None,
        help="plan: certify at α when b ≥ α + --margin (instead of --target)",
    )
    e.add_argument("--margin", type=float, default=0.02, help="plan: see --alpha")
    e.add_argument(
        "--safety",
        type=float,
        default=3.0,
        help="plan: safety factor of the envelope from the model loop",
    )
    e.add_argument("--out", required=True)
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_excite, human=print_excite)

    s = sub.add_parser("simulate", help="run a design on the simulated test rig")
    s.add_argument("--plant", required=True)
    s.add_argument("--controller", required=True)
    s.add_argument("--design", required=True)
    s.add_argument("--noise", type=float, default=0.0, help="noise level (std or bound)")
    s.add_argument("--noise-kind", choices=["gaussian", "uniform"], default="gaussian")
    s.add_argument("--noise-color", type=float, default=0.0)
    s.add_argument("--initial", choices=["rest", "consecutive", "random"], default="rest")
    s.add_argument("--saturation", type=float, default=None)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--controller-id", default=None)
    s.add_argument("--out", required=True)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_simulate, human=print_simulate)

    t = sub.add_parser("estimate", help="b(P,C) with bounds from a test record")
    t.add_argument("record")
    g = t.add_mutually_exclusive_group()
    g.add_argument(
        "--priors",
        default=None,
        help='{"M", "rho", "u_bar", "u_max", '
        '"noise_bound" | "noise_amplitude"} (the upload API\'s priors schema)',
    )
    g.add_argument("--priors-from-model", default=None, help="model plant P̂ for the priors")
    t.add_argument("--controller", default=None, help="controller (with --priors-from-model)")
    t.add_argument("--safety", type=float, default=2.0)
    t.add_argument(
        "--noise-amplitude",
        type=float,
        default=None,
        help="with --priors-from-model: |v(t)| ≤ this on every measured channel "
        "(else V̄ is estimated from the data: a statistical bound)",
    )
    t.add_argument("--confidence", type=float, default=0.95)
    t.add_argument("--plot", default=None, help="write a σ̄(T̂) plot with its bound (PNG)")
    add_progress_option(t)
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_estimate, human=print_estimate)


def _sample_time(P: Any, C: Any, dt: float | None) -> float:
    if P.dt is not None or C.dt is not None:
        if P.dt != C.dt:
            raise SchemaError("plant and controller have different sample times")
        if dt is not None and abs(dt - float(P.dt)) > 1e-12 * float(P.dt):
            raise SchemaError(f"--dt {dt:g} differs from the systems' sample time {P.dt:g}")
        return float(P.dt)
    if dt is None:
        raise SchemaError("--dt: required for continuous-time systems")
    if not (math.isfinite(dt) and dt > 0):
        raise SchemaError(f"--dt: must be positive, got {dt}")
    return dt


def cmd_excite(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.schemas.excitation_design import design_summary, design_to_model
    from ccert.schemas.record_io import save_design, save_design_timeseries
    from ccert.workers.excitation import DesignError, standard_design, zippered_design

    P = load_system(args.plant)
    C = load_system(args.controller)
    if C.n_inputs != P.n_outputs or C.n_outputs != P.n_inputs:
        raise SchemaError(
            f"controller is {C.n_outputs}x{C.n_inputs}, plant is {P.n_outputs}x{P.n_inputs}"
        )
    dt = _sample_time(P, C, args.dt)
    p, m = P.n_outputs, P.n_inputs
    names = tuple([f"r{i + 1}" for i in range(p)] + [f"d{j + 1}" for j in range(m)])
    N = args.samples
    pre = N // 2 if args.pre is None else args.pre
    band = tuple(args.band) if args.band else None
    plan_out = None
    if args.plan:
        if args.method != "standard":
            raise SchemaError("--plan designs Park's standard test signal: drop --method zippered")
        plan = _plan(args, P, C, dt)
        N, pre, args.periods = plan.best.n_period, plan.best.n_pre, plan.best.periods
        plan_out = _plan_dict(plan)
    try:
        if args.method == "standard":
            d = standard_design(
                dt=dt,
                n_inputs=p + m,
                n_period=N,
                periods=args.periods,
                n_pre=pre,
                amplitude=args.amplitude,
                band=band,
                max_bins=args.max_bins,
                channel_names=names,
            )
        else:
            d = zippered_design(
                dt=dt,
                n_inputs=p + m,
                n_period=N,
                periods=args.periods,
                n_pre=pre,
                amplitude=args.amplitude,
                band=band,
                channel_names=names,
            )
    except DesignError as exc:
        raise SchemaError(f"design refused: {exc}") from None
    model = design_to_model(d, plant_outputs=p)
    save_design(model, args.out)
    if args.timeseries:
        from ccert.workers.excitation import signals

        save_design_timeseries(model, signals(d, include_pre=True), args.timeseries)
    out = design_summary(model)
    out["out"] = str(args.out)
    if plan_out is not None:
        out["plan"] = plan_out
    return out


def _plan(args: argparse.Namespace, P: Any, C: Any, dt: float) -> Any:
    from ccert.workers.error_bounds import priors_from_model
    from ccert.workers.experiment_planner import PlanPriors, plan_test
    from ccert.workers.margin import b_margin
    from ccert.workers.rig import true_loop, zoh

    v = args.noise_amplitude
    if v is None or not (math.isfinite(v) and v >= 0):
        raise SchemaError(
            "--plan needs --noise-amplitude v ≥ 0 (|v(t)| ≤ v on every measured channel)"
        )
    if not (math.isfinite(args.amplitude) and args.amplitude > 0):
        raise SchemaError("--amplitude: must be positive")
    if not args.safety >= 1:
        raise SchemaError("--safety: must be ≥ 1")
    Pd = P if P.dt is not None else zoh(P, dt)
    Cd = C if C.dt is not None else zoh(C, dt)
    b = b_margin(Pd, Cd).b
    if b <= 0:
        raise SchemaError(
            "--plan: the controller does not stabilize the model: no test length can certify it"
        )
    try:
        pm = priors_from_model(
            true_loop(P, C, dt), safety=args.safety, u_max=args.amplitude, u_bar=0.0
        )
        return plan_test(
            PlanPriors(pm.M, pm.rho, 0.0, v, P.n_outputs + P.n_inputs),
            b,
            amplitude=args.amplitude,
            target_ratio=None if args.alpha is not None else args.target,
            alpha=args.alpha,
            margin=args.margin,
        )
    except ValueError as exc:
        raise SchemaError(f"--plan: {exc}") from None


def _plan_dict(plan: Any) -> dict[str, Any]:
    def row(c: Any) -> dict[str, Any]:
        return {
            "n_period": c.n_period,
            "n_pre": c.n_pre,
            "periods": c.periods,
            "samples": c.samples,
            "predicted_b_lower": c.b_lower,
            "ratio": c.ratio,
            "interpolation": c.interpolation,
            "eps_noise": c.eps_noise,
            "eps_transient": c.eps_transient,
        }

    return {
        "target": plan.target,
        "reached": plan.reached,
        "best": row(plan.best),
        "candidates": [row(c) for c in plan.candidates],
        "kind": "prediction (the certifying bound is computed from the record)",
    }


def print_excite(out: dict[str, Any]) -> None:
    if "plan" in out:
        pl = out["plan"]
        b = pl["best"]
        print(
            f"plan ({pl['target']}): {'reached' if pl['reached'] else 'NOT reached'} by "
            f"N = {b['n_period']}, N_r = {b['n_pre']}, K = {b['periods']} "
            f"({b['samples']} samples in all): predicted b⁻ = {b['predicted_b_lower']:.4f} "
            f"({100 * b['ratio']:.1f} % of b(P̂,C), {b['interpolation']} between bins)"
        )
    print(
        f"{out['method']} design: {out['n_inputs']} inputs, {out['n_experiments']} "
        f"experiment(s), N = {out['n_period']}, K = {out['periods']}, N_r = {out['n_pre']}, "
        f"dt = {out['dt']:g} s"
    )
    print(
        f"{out['n_bins']} excited bins, {out['null_bins']} null bins; Q: {out['q_kind']}, "
        f"cond(Q) = {out['cond_Q']:.4g}; peak factor {out['peak_factor']:.3f}"
    )
    print(f"written to {out['out']}")


def load_rig(plant: str, controller: str, design: str) -> tuple[Any, Any, Any]:
    """The simulated rig's truth P, controller C and design (``ccert simulate``,
    ``ccert lab run``); SchemaError if the design's channels are not T(P, C)'s p + m."""
    from ccert.schemas.record_io import load_design

    P, C, dm = load_system(plant), load_system(controller), load_design(design)
    n, want = len(dm.channels), P.n_outputs + P.n_inputs
    if n != want:
        raise SchemaError(f"{design}: design has {n} channels, T(P,C) needs {want}")
    return P, C, dm


def cmd_simulate(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from ccert.schemas.record_io import make_record, save_record
    from ccert.schemas.record_meta import RecordMeta
    from ccert.workers.rig import simulate

    P, C, dm = load_rig(args.plant, args.controller, args.design)
    d = dm.to_design()
    p, m = P.n_outputs, P.n_inputs
    if P.dt is not None and abs(P.dt - d.dt) > 1e-12 * d.dt:
        raise SchemaError(f"design dt {d.dt:g} differs from the plant's {P.dt:g}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise SchemaError("--noise: must be a non-negative number")
    out = simulate(
        P,
        C,
        d,
        rng=np.random.default_rng(args.seed),
        noise=args.noise,
        noise_kind=args.noise_kind,
        noise_color=args.noise_color,
        initial=args.initial,
        u_bar=max(d.u_max),
        saturation=args.saturation,
    )
    cid = args.controller_id or C.name or Path(args.controller).stem
    meta = RecordMeta(
        dt=d.dt,
        controller_id=cid,
        output_names=[f"y{i + 1}" for i in range(p)],
        input_names=[f"u{j + 1}" for j in range(m)],
        injected_names=list(d.channel_names),
        design=dm,
        actuator_limit=args.saturation,
        notes=f"simulated: noise {args.noise_kind} {args.noise:g}, seed {args.seed}",
    )
    rec = make_record(meta, out.injected, out.measured[:, :, :p], out.measured[:, :, p:])
    save_record(rec, args.out)
    return {
        "out": str(args.out),
        "experiments": int(out.injected.shape[0]),
        "samples": int(out.injected.shape[1]),
        "saturated_fraction": out.saturated_fraction,
        "controller_id": cid,
    }


def print_simulate(out: dict[str, Any]) -> None:
    print(
        f"{out['experiments']} experiment(s) × {out['samples']} samples written to "
        f"{out['out']} (controller {out['controller_id']}; saturated "
        f"{100 * out['saturated_fraction']:.2f}% of samples)"
    )


def _load_priors(path: str, design: Any, n_channels: int) -> tuple[Any, float | None, int]:
    """The priors file in the one priors schema (``UploadPriors``, as the upload API takes
    it): M and rho, u_bar, u_max (default: the design's), noise_bound V̄ or noise_amplitude v
    (neither, or noise_from_data c: V̄ estimated from the data, a statistical bound, with
    noise_from_data_looks L for a record a live test's stop chose); returns the priors, c
    (None if not given) and L (1 if not given)."""
    from pydantic import ValidationError

    from ccert.schemas.record_upload import UploadPriors
    from ccert.workers.error_bounds import Priors, noise_bound_from_amplitude

    raw = read_document(path)
    if not isinstance(raw, dict):
        raise SchemaError(f"{path}: priors must be a JSON object")
    try:
        up = UploadPriors.model_validate(raw)
    except ValidationError as err:
        e = err.errors()[0]
        where = ".".join(str(x) for x in e["loc"]) or "priors"
        raise SchemaError(f"{path}: {where}: {e['msg']}") from None
    if up.from_model_safety is not None:
        raise SchemaError(
            f"{path}: from_model_safety: use --priors-from-model P̂ --controller "
            "C --safety S for priors from the model loop"
        )
    if up.M is None or up.rho is None:
        raise SchemaError(f"{path}: M, rho: the envelope σ̄(H(n)) ≤ M̃ρ̃ⁿ is needed")
    if up.u_bar is None:
        raise SchemaError(
            f"{path}: u_bar: needed (the injected amplitude before the "
            "pre-experiment; 0 if the loop was at rest)"
        )
    u_max = up.u_max if up.u_max is not None else max(design.u_max)
    V = up.noise_bound
    if up.noise_amplitude is not None:
        V = noise_bound_from_amplitude(
            up.noise_amplitude, design.n_record, n_channels, design.n_experiments
        )
    try:
        return (
            Priors(
                M=up.M,
                rho=up.rho,
                u_bar=up.u_bar,
                u_max=u_max,
                noise_bound=V,
                noise_amplitude=up.noise_amplitude,
            ),
            up.noise_from_data,
            up.noise_from_data_looks or 1,
        )
    except ValueError as exc:
        raise SchemaError(f"{path}: {exc}") from None


def _clean(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def cmd_estimate(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.schemas.record_io import load_record
    from ccert.workers.error_bounds import (
        look_level,
        noise_bound_from_amplitude,
        priors_from_model,
    )
    from ccert.workers.etfe import EstimationError
    from ccert.workers.margin_from_data import estimate_margin
    from ccert.workers.rig import true_loop

    rec = load_record(args.record)
    d = rec.meta.design.to_design()
    p = len(rec.meta.output_names)
    priors = None
    confidence = args.confidence
    looks = 1
    if args.priors:
        priors, from_data, looks = _load_priors(
            args.priors, d, len(rec.meta.output_names) + len(rec.meta.input_names)
        )
        confidence = from_data if from_data is not None else confidence
    elif args.priors_from_model:
        if not args.controller:
            raise SchemaError("--priors-from-model needs --controller (the tested controller)")
        Pm = load_system(args.priors_from_model)
        Cm = load_system(args.controller)
        try:
            Tm = true_loop(Pm, Cm, d.dt)
            amp = args.noise_amplitude
            if amp is not None and not (math.isfinite(amp) and amp >= 0):
                raise ValueError("--noise-amplitude must be ≥ 0")
            V = (
                None
                if amp is None
                else noise_bound_from_amplitude(
                    amp, d.n_record, p + len(rec.meta.input_names), d.n_experiments
                )
            )
            priors = priors_from_model(
                Tm, safety=args.safety, u_max=max(d.u_max), noise_bound=V, noise_amplitude=amp
            )
        except ValueError as exc:
            raise SchemaError(f"priors from model: {exc}") from None
    if not 0 < confidence < 1:
        raise SchemaError("--confidence: must be in (0, 1)")
    mode = "none" if args.json and args.progress == "auto" else args.progress
    note(mode, "estimate", f"estimating b from {rec.injected.shape[1]} samples per experiment")
    try:
        est = estimate_margin(
            rec.injected,
            rec.measured,
            d,
            n_outputs=p,
            priors=priors,
            # a record a sequential stop chose among L looks: each look at 1 − (1 − c)/L
            confidence=look_level(confidence, looks),
            actuator_limit=rec.meta.actuator_limit,
        )
    except (EstimationError, ValueError) as exc:
        raise SchemaError(f"{args.record}: {exc}") from None
    note(mode, "estimate", "done")
    b = est.bound
    out: dict[str, Any] = {
        "b_lower": b.b_lower,
        "b_upper": b.b_upper,
        "b_nominal": b.b_nominal,
        "bound": b.kind,
        "confidence": None if b.confidence is None else confidence,
        "omega_peak": b.omega_peak,
        "warnings": list(est.warnings),
        "noise_source": b.noise_source,
        "controller_id": rec.meta.controller_id,
        "n_bins": int(b.omega.size),
        "growth_ratio": _clean(est.growth_ratio),
        "frequency_wise": {
            "omega": b.omega.tolist(),
            "b_lower": b.b_lower_bins.tolist(),
            "b_upper": b.b_upper_bins.tolist(),
        },
    }
    if looks > 1:
        out["looks"] = looks
    if est.priors is not None:
        pr = est.priors
        out["priors"] = {
            "M": pr.M,
            "rho": pr.rho,
            "u_bar": pr.u_bar,
            "u_max": pr.u_max,
            "noise_bound": _clean(b.details.get("noise_bound")),
            "source": pr.source,
            "safety": pr.safety,
            "rho_model": pr.rho_model,
        }
    if est.statistical is not None and est.statistical is not b:
        s = est.statistical
        out["statistical"] = {
            "b_lower": s.b_lower,
            "b_upper": s.b_upper,
            "confidence": s.confidence,
        }
    if est.kappa is not None:
        k = est.kappa
        out["kappa"] = {
            "kappa_ns": k.kappa_ns,
            "omega_ns": k.omega_ns,
            "kappa_rs_u": k.kappa_rs_u,
            "kappa_rs_s": k.kappa_rs_s,
            "kind": k.kind,
            "confidence": k.confidence,
        }
    if args.plot:
        _plot(b, args.plot)
        out["plot"] = str(args.plot)
    return out


def _plot(b: Any, path: str) -> None:
    """σ̄(T̂) with its per-bin bounds, and what produced b⁻: the between-bin upper bound
    on ‖T‖∞ (1/b⁻, by the interpolation named) and the terms of ε (bias, noise)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def db(x: Any) -> Any:
        return 20 * np.log10(np.maximum(x, 1e-12))

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    ax.semilogx(b.omega, db(b.sigma_hat), label="σ̄(T̂(ω_k)) at the excited bins")
    ax.semilogx(b.omega, db(b.sigma_hat + b.eps), "--", label="σ̄ + ε_k (bin upper bound)")
    ax.semilogx(b.omega, db(b.sigma_hat - b.eps), ":", label="σ̄ − ε_k (bin lower bound)")
    if b.b_lower > 0:
        ax.axhline(
            db(1.0 / b.b_lower),
            color="C3",
            lw=0.9,
            label=f"‖T‖∞ ≤ 1/b⁻ over all ω ({b.interpolation} interpolation)",
        )
    ax.axhline(db(1.0 / b.b_upper), color="C2", lw=0.9, ls="-.", label="1/b⁺ (largest bin)")
    d = b.details
    terms = [f"bias term {b.bias_term:.3g}", f"noise: {b.noise_source}"]
    if d.get("noise_bound") is not None:
        terms.append(f"V̄ = {d['noise_bound']:.3g}")
    ax.text(0.01, 0.02, "; ".join(terms), transform=ax.transAxes, fontsize=7, va="bottom")
    ax.set_xlabel("ω (rad/s)")
    ax.set_ylabel("dB")
    ax.set_title(f"b ∈ [{b.b_lower:.4g}, {b.b_upper:.4g}] ({b.kind})", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def print_estimate(out: dict[str, Any]) -> None:
    conf = f", confidence {out['confidence']:g}" if out.get("confidence") else ""
    if out.get("looks"):
        conf += f" over {out['looks']} looks"
    print(f"b(P,C) ∈ [{out['b_lower']:.6f}, {out['b_upper']:.6f}]  ({out['bound']}{conf})")
    print(f"nominal b = {out['b_nominal']:.6f}; peak of σ̄(T̂) at ω = {out['omega_peak']:.6g} rad/s")
    if "statistical" in out:
        s = out["statistical"]
        print(
            f"statistical alternative: [{s['b_lower']:.6f}, {s['b_upper']:.6f}] at "
            f"{s['confidence']:g}"
        )
    if "kappa" in out:
        k = out["kappa"]
        print(
            f"κ_NS = {k['kappa_ns']:.4f} at ω = {k['omega_ns']:.4g} rad/s; κ_RS_U = "
            f"{k['kappa_rs_u']:.4f}, κ_RS_S = {k['kappa_rs_s']:.4f} ({k['kind']})"
        )
    for w in out["warnings"]:
        print(f"WARNING: {w}")
