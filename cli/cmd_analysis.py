"""``ccert margin``, ``ccert nugap`` and ``ccert gaps``: the model-side numbers, with curves.

``margin`` gives the exact b(P, C), Park (2.5); with ``--omega``/``--grid`` also b(ω) and
σ̄(T(jω)) (pointwise values: a grid never certifies), as CSV or a plot with the peak marked;
for SISO loops the classical gain, phase and disk margins beside it, for orientation.
``nugap --curve`` gives κ(ω) with its sup (the exact δν when the WNC holds) and the WNC
outcome.  ``gaps`` writes big tables to ``--out`` (.npz or .csv, with ids) and prints only a
summary of them.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ccert.progress import add_progress_option, progress
from ccert.schemas.documents import SchemaError, load_controller_set, load_system
from ccert.tables import MAX_PRINTED, csv_out, csv_text, summary


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _add_curve_options(p: argparse.ArgumentParser, what: str) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--omega", type=float, nargs="+", metavar="W", help=f"{what} at these ω (rad/s)")
    g.add_argument(
        "--grid",
        type=int,
        metavar="N",
        help=f"{what} on N frequencies chosen from the systems' dynamics",
    )
    p.add_argument(
        "--csv",
        nargs="?",
        const="-",
        metavar="FILE",
        help="the curve as CSV, to FILE or (without one) to stdout",
    )
    p.add_argument("--plot", metavar="PNG", help="plot the curve, the exact value marked")


def register(sub: Any) -> None:
    m = sub.add_parser("margin", help="generalized stability margin b(P,C), and b(ω) curves")
    m.add_argument("--plant", required=True, help="plant system file (.json/.yaml/.mat)")
    m.add_argument("--controller", required=True, help="controller system file")
    _add_curve_options(m, "b(ω) and σ̄(T(jω))")
    m.add_argument("--json", action="store_true", help="machine-readable output")
    m.set_defaults(func=cmd_margin, human=print_margin)

    g = sub.add_parser("nugap", help="Vinnicombe ν-gap between two systems, and κ(ω)")
    g.add_argument("a", help="first system file")
    g.add_argument("b", help="second system file")
    g.add_argument("--curve", action="store_true", help="also κ(ω) on the default grid")
    _add_curve_options(g, "κ(ω)")
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=cmd_nugap, human=print_nugap)

    t = sub.add_parser("gaps", help="ν-gap table of a controller set")
    t.add_argument("controllers", help='controller set file {"controllers": [...]}')
    t.add_argument("--plant", help="plant model: also compute b(P̂,C_i) and prune the WNC")
    t.add_argument(
        "--out",
        metavar="FILE",
        help="write the table to FILE: .npz (ids, nugap, exact, b_model; numpy and pandas "
        "read it) or .csv (an n×n matrix with the ids as header and first column)",
    )
    add_progress_option(t)
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_gaps, human=print_gaps)


def _grid(args: argparse.Namespace, systems: list[Any]) -> np.ndarray | None:
    from ccert.workers.lti import default_grid

    if args.omega is not None:
        w = np.asarray(args.omega, dtype=float)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise SchemaError("--omega: frequencies must be finite and ≥ 0 (rad/s)")
        return np.sort(w)
    if args.grid is not None:
        if not 2 <= args.grid <= 100_000:
            raise SchemaError("--grid: between 2 and 100000 frequencies")
        return default_grid(systems, args.grid)
    if args.csv or args.plot or getattr(args, "curve", False):
        return default_grid(systems, 400)
    return None


def _classical(P: Any, C: Any) -> dict[str, Any] | None:
    """Gain, phase and disk margins of the SISO loop L = PC (python-control), for
    orientation only: b(P, C) is the margin ccert certifies."""
    if P.n_inputs != 1 or P.n_outputs != 1:
        return None
    import warnings

    import control

    L = control.ss(P.A, P.B, P.C, P.D, 0 if P.dt is None else P.dt) * control.ss(
        C.A, C.B, C.C, C.D, 0 if C.dt is None else C.dt
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, sm, wpc, wgc, _wms = control.stability_margins(L)
        dm = control.disk_margins(L, _disk_grid(P, C), skew=0.0)
    alpha_max = float(np.min(dm[0])) if np.size(dm[0]) else None
    return {
        "gain_margin": _num(float(gm)),
        "phase_margin_deg": _num(float(pm)),
        "stability_margin": _num(float(sm)),
        "phase_crossover": _num(float(wpc)),
        "gain_crossover": _num(float(wgc)),
        "disk_margin": _num(alpha_max),
        "note": "classical loop-at-a-time margins of L = PC, for orientation (python-control)",
    }


def _disk_grid(P: Any, C: Any) -> np.ndarray:
    from ccert.workers.lti import default_grid

    w = default_grid([P, C], 400)
    return w[w > 0]


def cmd_margin(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.workers.margin import b_margin, b_margin_freq

    P = load_system(args.plant)
    C = load_system(args.controller)
    r = b_margin(P, C)
    out: dict[str, Any] = {
        "b": r.b,
        "stable": r.stable,
        "omega_peak": _num(r.omega_peak),
        "b_lower": r.b_lower,
        "bound": r.bound_kind,
        "stability_ambiguous": r.stability.ambiguous,
        "classical": _classical(P, C) if r.stable else None,
    }
    w = _grid(args, [P, C])
    if w is not None:
        b = b_margin_freq(P, C, w)
        with np.errstate(divide="ignore"):
            smax = np.where(b > 0, 1.0 / np.maximum(b, 1e-300), math.inf)
        out["curve"] = {
            "omega": w.tolist(),
            "b": b.tolist(),
            "sigma_max": [_num(x) for x in smax],
            "bound": "pointwise",
        }
        if args.plot:
            _plot_margin(w, b, out, P.dt, args.plot)
            out["plot"] = args.plot
        if args.csv:
            text = csv_text(["omega_rad_s", "b", "sigma_max_T"], zip(w, b, smax, strict=True))
            csv_out(out, args.csv, text)
    return out


def _plot_margin(w: np.ndarray, b: np.ndarray, out: dict[str, Any], dt: Any, path: str) -> None:
    fig, ax = _figure()
    x = np.where(w > 0, w, np.nan)
    ax.semilogx(x, b, label="b(ω) = 1/σ̄(T(jω)) (pointwise)")
    if out["stable"]:
        peak = out["omega_peak"]
        where = peak if peak is not None and peak > 0 else float(np.nanmax(x))
        ax.axhline(out["b"], color="C3", lw=0.8, ls="--", label=f"b(P,C) = {out['b']:.4f} (exact)")
        ax.plot([where], [out["b"]], "o", color="C3")
    ax.set_xlabel("ω (rad/s)" + ("" if dt is None else f", Nyquist {math.pi / dt:.3g}"))
    ax.set_ylabel("b")
    ax.set_ylim(0, min(1.05, max(1e-3, float(np.nanmax(b)) * 1.1)))
    ax.legend(loc="best", fontsize=8)
    _save(fig, path)


def _figure() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["text.usetex"] = False
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.grid(True, which="both", alpha=0.3)
    return fig, ax


def _save(fig: Any, path: str) -> None:
    import matplotlib.pyplot as plt

    try:
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise SchemaError(f"--plot {path}: cannot write: {exc.strerror}") from None
    finally:
        plt.close(fig)


def print_margin(out: dict[str, Any]) -> None:
    state = "stable" if out["stable"] else "NOT stable (b = 0)"
    if out.get("stability_ambiguous"):
        state = (
            "NOT shown stable (b = 0): a closed-loop pole lies within rounding of "
            "the stability boundary"
        )
    peak = "ω = ∞" if out["omega_peak"] is None else f"ω = {out['omega_peak']:.6g} rad/s"
    print(f"b(P,C) = {out['b']:.6f}  ({state}; peak of ‖T‖ at {peak}; exact)")
    if out["stable"] and out["b_lower"] < out["b"] * (1 - 1e-3):
        print(
            f"guaranteed: b(P,C) ≥ {out['b_lower']:.6f} (the H∞ norm's upper bound "
            "could not be certified tighter)"
        )
    c = out.get("classical")
    if c:
        gm = "∞" if c["gain_margin"] is None else f"{c['gain_margin']:.4g}"
        pm = "∞" if c["phase_margin_deg"] is None else f"{c['phase_margin_deg']:.4g}°"
        dm = "–" if c["disk_margin"] is None else f"{c['disk_margin']:.4g}"
        print(f"classical (orientation only): gain margin {gm}, phase margin {pm}, disk α {dm}")
    curve = out.get("curve")
    if curve:
        b = curve["b"]
        print(f"b(ω) on {len(b)} frequencies (pointwise): {summary(b)}")
        if len(b) <= MAX_PRINTED:
            for w, v in zip(curve["omega"], b, strict=True):
                print(f"  ω = {w:<12.6g} b(ω) = {v:.6f}")
    for k in ("csv", "plot"):
        if out.get(k):
            print(f"{k}: {out[k]}")


def cmd_nugap(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.workers.nugap import kappa, nugap

    G0 = load_system(args.a)
    G1 = load_system(args.b)
    r = nugap(G0, G1)
    out: dict[str, Any] = {
        "nugap": r.nugap,
        "wnc": r.wnc.holds,
        "kappa_max": r.kappa_max,
        "omega_peak": _num(r.omega_peak),
        "wnc_status": r.wnc.status,
        "wnc_reason": r.wnc.reason,
        "nugap_upper": r.nugap_upper,
        "bound": r.bound_kind,
    }
    w = _grid(args, [G0, G1])
    if w is not None:
        k = kappa(G0, G1, w)
        out["curve"] = {"omega": w.tolist(), "kappa": k.tolist(), "bound": "pointwise"}
        if args.plot:
            fig, ax = _figure()
            ax.semilogx(np.where(w > 0, w, np.nan), k, label="κ(ω) (pointwise)")
            ax.axhline(r.kappa_max, color="C3", lw=0.8, ls="--", label=f"sup κ = {r.kappa_max:.4f}")
            ax.set_title(f"δν = {r.nugap:.4f} (WNC {r.wnc.status})", fontsize=9)
            ax.set_xlabel("ω (rad/s)")
            ax.set_ylabel("κ")
            ax.legend(loc="best", fontsize=8)
            _save(fig, args.plot)
            out["plot"] = args.plot
        if args.csv:
            csv_out(out, args.csv, csv_text(["omega_rad_s", "kappa"], zip(w, k, strict=True)))
    return out


def print_nugap(out: dict[str, Any]) -> None:
    peak = "ω = ∞" if out["omega_peak"] is None else f"ω = {out['omega_peak']:.6g} rad/s"
    print(f"δν = {out['nugap']:.6f}  (exact)")
    print(f"WNC: {out['wnc_status']} ({out['wnc_reason']})")
    print(f"sup κ = {out['kappa_max']:.6f} at {peak}")
    curve = out.get("curve")
    if curve:
        print(f"κ(ω) on {len(curve['kappa'])} frequencies (pointwise): {summary(curve['kappa'])}")
    for k in ("csv", "plot"):
        if out.get(k):
            print(f"{k}: {out[k]}")


def cmd_gaps(args: argparse.Namespace) -> dict[str, Any]:
    from ccert.workers.gaptable import gap_table

    if args.out and Path(args.out).suffix.lower() not in (".npz", ".csv"):
        raise SchemaError(f"--out {args.out}: the table is written as .npz or .csv")
    ids, ctrls = load_controller_set(args.controllers)
    plant = load_system(args.plant) if args.plant else None
    mode = "none" if args.json and args.progress == "auto" else args.progress
    with progress(mode, "gap table") as report:
        t = gap_table(ctrls, ids=ids, plant=plant, progress=report)
    # arrays, not lists: the human summary reads them, and --json writes them with orjson (a
    # million-entry table's tolist() was a fifth of `ccert gaps` on 1,000 controllers)
    out: dict[str, Any] = {
        "ids": t.ids,
        "nugap": t.nugap,
        "exact": t.exact,
        "b_model": t.b_model,
        "n_omega": int(t.omega.size),
    }
    if args.out:
        _write_table(Path(args.out), t)
        out["out"] = args.out
    return out


def _write_table(path: Path, t: Any) -> None:
    try:
        if path.suffix.lower() == ".npz":
            arrays: dict[str, Any] = {
                "ids": np.asarray(t.ids, dtype=str),
                "nugap": t.nugap,
                "exact": t.exact,
                "omega": t.omega,
            }
            if t.b_model is not None:
                arrays["b_model"] = t.b_model
            # uncompressed: float64 gaps barely compress, and it cost 0.3 s on a 1,000² table
            np.savez(path, **arrays)
        else:
            rows = ([cid, *row] for cid, row in zip(t.ids, t.nugap.tolist(), strict=True))
            path.write_text(csv_text(["id", *t.ids], rows))
    except OSError as exc:
        raise SchemaError(f"--out {path}: cannot write: {exc.strerror}") from None


def print_gaps(out: dict[str, Any]) -> None:
    ids = out["ids"]
    n = len(ids)
    nugap = np.asarray(out["nugap"], dtype=float)
    n_exact = int(np.count_nonzero(np.asarray(out["exact"], dtype=bool))) - n
    print(
        f"{n} controllers, {n * (n - 1) // 2} pairs on {out['n_omega']} frequencies; "
        f"{n_exact // 2} pairs exact, the rest grid lower bounds"
    )
    if n <= MAX_PRINTED:
        print("      " + " ".join(f"{i[:7]:>7}" for i in ids))
        for i, row in zip(ids, nugap, strict=True):
            print(f"{i[:6]:>6}" + " ".join(f"{x:7.4f}" for x in row))
    else:
        print(f"δν over the pairs: {summary(nugap[np.triu_indices(n, 1)])}")
    if out["b_model"] is not None:
        if n <= MAX_PRINTED:
            print(
                "b(P̂,C_i): "
                + ", ".join(f"{i}={b:.4f}" for i, b in zip(ids, out["b_model"], strict=True))
            )
        else:
            print(f"b(P̂,C_i): {summary(out['b_model'])}")
    if out.get("out"):
        print(f"table written to {out['out']}")
    elif n > MAX_PRINTED:
        print("(the whole table: --out table.npz or table.csv, or --json)", file=sys.stderr)
