"""Campaign reports: one self-contained HTML file with the PNGs beside it.

``write_report(run, campaign, out_dir)`` turns a finished offline campaign
(``runner.CampaignRun``) into ``out_dir/report.html``.  Every figure is also
written as a PNG next to it and embedded in the HTML as base64, so the HTML
alone can be handed to a reviewer.  Figures (matplotlib, Agg backend, no LaTeX):

* the certification map for 2-parameter sets, Park Fig. 2.6 style;
* the sequence of tests: b bounds per test and the decisions citing each;
* per tested controller, σ̄(T(P, C)) as the test bounds it (band-wise upper
  envelope 1/β_k, point lower bounds 1/b⁺(ω_k)) against σ̄(T(P̂, C));
* the ν-gap heatmap of the set, exact entries marked;
* the k-cell cover (Park Fig. 2.14) when an infinite-set result is given.

Everything drawn is read from the run's facts and decisions; nothing here
decides anything.
"""

from __future__ import annotations

import base64
import html
import itertools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ccert.schemas.campaign import Campaign, DiagonalScaling
from ccert.workers.hinf import sigma_max
from ccert.workers.lti import FloatArray, StateSpace
from ccert.workers.margin import closed_loop

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .infinite import InfiniteResult
    from .runner import CampaignRun

# Map categories: (key, label, marker, filled).  Park Fig. 2.6: □ untested,
# ○ certified, ● tested & certified, ▲ tested & rejected; ccert adds the rest.
MAP_CATEGORIES: list[tuple[str, str, str, bool]] = [
    ("untested", "untested, undecided", "s", False),
    ("certified", "certified (by inference)", "o", False),
    ("tested_certified", "tested & certified", "o", True),
    ("tested_rejected", "tested & rejected", "^", True),
    ("rejected", "rejected (by inference)", "^", False),
    ("tested_undecided", "tested, undecided", "D", True),
    ("model_unstable", "b(P̂,C) = 0: model loop unstable", "x", True),
]

NO_MAP_TEXT = "No certification map"

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_TUPLE_ID = re.compile(rf"^\s*([A-Za-z_]\w*)\s*=\s*\(\s*({_NUM})\s*,\s*({_NUM})\s*\)\s*$")
_PAIR = re.compile(rf"^\s*([A-Za-z_]\w*)\s*=\s*({_NUM})\s*$")


@dataclass(frozen=True)
class Figure_:
    """One written figure: its file name (beside the HTML) and its bytes."""

    name: str
    png: bytes
    caption: str


def controller_parameters(campaign: Campaign, ids: list[str]
                          ) -> tuple[list[str], FloatArray] | None:
    """Each controller's two parameter values (n × 2) and their names, or None.

    From the campaign's family when it has one; otherwise parsed from ids of
    the form ``rho=(a,b)`` (Park's explicit list) or ``p=a,q=b``.  None when
    the set has no 2-parameter structure.
    """
    fam = campaign.family_parameters()
    if fam is not None:
        if len(fam) != len(ids) or not fam or len(fam[0]) != 2:
            return None
        names = list(fam[0])
        return names, np.array([[p[k] for k in names] for p in fam], dtype=float)
    names_seen: list[str] | None = None
    values: list[tuple[float, float]] = []
    for cid in ids:
        m = _TUPLE_ID.match(cid)
        if m is not None:
            names = [f"{m.group(1)}1", f"{m.group(1)}2"]
            vals = (float(m.group(2)), float(m.group(3)))
        else:
            parts = [_PAIR.match(p) for p in cid.split(",")]
            if len(parts) != 2 or any(p is None for p in parts):
                return None
            names = [p.group(1) for p in parts if p is not None]
            vals = tuple(float(p.group(2)) for p in parts if p is not None)  # type: ignore[assignment]
        if names_seen is None:
            names_seen = names
        elif names != names_seen:
            return None
        values.append(vals)
    if names_seen is None:
        return None
    return names_seen, np.array(values, dtype=float)


def map_categories(run: CampaignRun) -> list[str]:
    """The map category (a key of MAP_CATEGORIES) of each controller."""
    tested = set(run.tested)
    out = []
    for j, cid in enumerate(run.ids):
        d = run.final.decisions.get(j)
        t = cid in tested
        if d is None:
            if t:
                out.append("tested_undecided")
            elif run.facts.b_model[j] == 0.0:
                out.append("model_unstable")
            else:
                out.append("untested")
        elif d.status == "certified":
            out.append("tested_certified" if t else "certified")
        else:
            out.append("tested_rejected" if t else "rejected")
    return out


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Figure, path: Path) -> bytes:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path.read_bytes()


def _plot_map(run: CampaignRun, names: list[str], theta: FloatArray, path: Path) -> bytes:
    plt = _plt()
    cats = map_categories(run)
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    for key, label, marker, filled in MAP_CATEGORIES:
        sel = [j for j, c in enumerate(cats) if c == key]
        if not sel:
            continue
        pts = theta[sel]
        if marker == "x":
            ax.scatter(pts[:, 0], pts[:, 1], marker="x", c="0.45", s=40,
                       label=f"{label} ({len(sel)})")
        else:
            ax.scatter(pts[:, 0], pts[:, 1], marker=marker, s=70 if filled else 60,
                       facecolors="k" if filled else "none", edgecolors="k", linewidths=1.1,
                       label=f"{label} ({len(sel)})")
    index = {cid: j for j, cid in enumerate(run.ids)}
    for k, cid in enumerate(run.tested):
        ax.annotate(str(k + 1), theta[index[cid]], textcoords="offset points", xytext=(5, 5),
                    fontsize=8, color="tab:blue", fontweight="bold")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    pad_x = 0.08 * (np.ptp(theta[:, 0]) or 1.0)
    pad_y = 0.08 * (np.ptp(theta[:, 1]) or 1.0)
    ax.set_xlim(theta[:, 0].min() - pad_x, theta[:, 0].max() + pad_x)
    ax.set_ylim(theta[:, 1].min() - pad_y, theta[:, 1].max() + 3 * pad_y)
    ax.set_title(f"Certification map, α = {run.alpha:g} ({run.facts.strategy}); "
                 "numbers: test order", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", ncol=2, framealpha=0.9)
    ax.grid(alpha=0.25)
    return _save(fig, path)


def decisions_per_test(run: CampaignRun) -> dict[str, dict[str, int]]:
    """Per test id: how many certified / rejected decisions cite it."""
    out = {t.test_id: {"certified": 0, "rejected": 0} for t in run.facts.tests}
    for d in run.final.decisions.values():
        for tid in d.tests:
            if tid in out:
                out[tid][d.status] += 1
    return out


def _plot_sequence(run: CampaignRun, path: Path) -> bytes:
    plt = _plt()
    tests = list(run.facts.tests)
    counts = decisions_per_test(run)
    k = np.arange(1, len(tests) + 1)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7.0, 5.2), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 2]})
    lo = np.array([t.b_lower for t in tests])
    hi = np.array([t.b_upper for t in tests])
    ax.vlines(k, lo, hi, color="k", linewidth=3)
    ax.plot(k, lo, "k_", ms=10, label="b⁻ … b⁺ (test)")
    pred = [e.get("predicted_b") for e in run.log]
    if len(pred) == len(tests) and all(p is not None for p in pred):
        ax.plot(k, pred, "o", mfc="none", color="tab:blue", label="predicted b (ranking)")
    ax.axhline(run.facts.certify_level, color="tab:green", linestyle="--",
               label=f"certify level {run.facts.certify_level:g}")
    if run.facts.reject_level != run.facts.certify_level:
        ax.axhline(run.facts.reject_level, color="tab:red", linestyle=":",
                   label=f"reject level {run.facts.reject_level:g}")
    ax.set_ylabel("b(P, C) of the tested loop")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"Sequence of tests ({len(tests)})", fontsize=9)
    ax.grid(alpha=0.25)
    cert = np.array([counts[t.test_id]["certified"] for t in tests])
    rej = np.array([counts[t.test_id]["rejected"] for t in tests])
    ax2.bar(k, cert, color="tab:green", label="certified")
    ax2.bar(k, rej, bottom=cert, color="tab:red", label="rejected")
    ax2.set_ylim(0, 1.15 * max(1, int((cert + rej).max(initial=0))))
    ax2.set_ylabel("decisions citing it")
    ax2.set_xlabel("test number")
    ax2.set_xticks(k)
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.25, axis="y")
    return _save(fig, path)


def _freq_grid(run: CampaignRun) -> FloatArray:
    """Log grid over the table's positive frequencies and every test's probe points."""
    w = run.table.omega[run.table.omega > 0]
    lo, hi = float(w.min()), float(w.max())
    for t in run.facts.tests:
        if t.points is not None and t.points.size:
            lo, hi = min(lo, float(t.points.min())), max(hi, float(t.points.max()))
    return np.asarray(np.geomspace(lo, hi, 400), dtype=float)


def _sigma(P: StateSpace, C: StateSpace, w: FloatArray) -> FloatArray:
    with np.errstate(all="ignore"):
        return sigma_max(closed_loop(P, C), w)


def _plot_sigma(run: CampaignRun, tests: list[Any], path: Path) -> bytes:
    plt = _plt()
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    w = _freq_grid(run)
    wmin, wmax = float(w.min()), float(w.max())
    edges = run.facts.band_edges
    truth: StateSpace | None = getattr(run.lab, "truth", None)
    ncols = min(3, len(tests))
    nrows = -(-len(tests) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.3 * ncols, 3.2 * nrows), squeeze=False,
                             layout="constrained")
    for ax in axes.flat[len(tests):]:
        ax.set_visible(False)
    for ax, t in zip(axes.flat, tests, strict=False):
        C = run.controllers[t.controller]
        ax.loglog(w, _sigma(run.plant, C, w), color="tab:blue", label=r"$\bar\sigma(T(\hat P,C))$")
        if truth is not None:
            ax.loglog(w, _sigma(truth, C, w), color="0.5", linestyle="--", linewidth=0.9,
                      label=r"$\bar\sigma(T(P,C))$ (simulated truth)")
        if t.stable and t.band_lower is not None and edges is not None:
            first = True
            for (lo, hi), beta in zip(itertools.pairwise(edges), t.band_lower, strict=False):
                if beta <= 0:
                    continue
                a, b = max(float(lo), wmin), min(float(hi), wmax)
                if a >= b:
                    continue
                ax.fill_between([a, b], [1e-12, 1e-12], [1 / beta, 1 / beta], color="tab:orange",
                                alpha=0.12, linewidth=0)
                ax.hlines(1 / beta, a, b, color="tab:orange", linewidth=1.4,
                          label=r"test: band upper bound $1/\beta_k$" if first else None)
                first = False
        if t.stable and t.points is not None and t.point_upper is not None:
            ok = t.point_upper > 0
            ax.plot(t.points[ok], 1 / t.point_upper[ok], "v", color="tab:red", ms=4,
                    label=r"test: point lower bound $1/b^+(\omega_k)$")
        if run.facts.certify_level > 0:
            ax.axhline(1 / run.facts.certify_level, color="tab:green", linestyle=":",
                       linewidth=1, label=r"$1/\alpha$")
        state = "" if t.stable else " — tested loop UNSTABLE"
        ax.set_title(f"{t.test_id}: b ∈ [{t.b_lower:.4g}, {t.b_upper:.4g}] ({t.kind}){state}",
                     fontsize=7.5)
        ax.set_xlabel("ω (rad/s)", fontsize=8)
        ax.set_ylabel(r"$\bar\sigma(T)$", fontsize=8)
        ax.set_xlim(wmin, wmax)
        ys = np.concatenate([np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()]
                            + [np.array([1.0])])
        top = float(np.max(ys[np.isfinite(ys)]))
        if t.stable and t.band_lower is not None and np.any(t.band_lower > 0):
            top = max(top, float(1 / t.band_lower[t.band_lower > 0].min()))
        ax.set_ylim(0.5, min(max(2 * top, 4.0), 1e6))
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.25, which="both")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=7)
    return _save(fig, path)


def _plot_heatmap(run: CampaignRun, path: Path) -> bytes:
    plt = _plt()
    t = run.table
    n = t.n
    fig, ax = plt.subplots(figsize=(6.6, 5.8))
    im = ax.imshow(t.nugap, vmin=0.0, vmax=1.0, cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="δν (grid lower bound unless exact)")
    ii, jj = np.nonzero(t.exact & ~np.eye(n, dtype=bool))
    ms = max(1.0, 60.0 / n)
    ax.plot(jj, ii, ".", color="white", ms=ms, label=f"exact in table ({ii.size})")
    if run.facts.exact_gaps:
        keys = np.array(list(run.facts.exact_gaps), dtype=int)
        ax.plot(np.r_[keys[:, 1], keys[:, 0]], np.r_[keys[:, 0], keys[:, 1]], "x",
                color="tab:red", ms=ms + 1.5, mew=0.8,
                label=f"exact, computed in campaign ({len(keys)})")
    if n <= 30:
        ax.set_xticks(range(n), run.ids, rotation=90, fontsize=6)
        ax.set_yticks(range(n), run.ids, fontsize=6)
    else:
        ax.set_xlabel("controller # (see table)")
        ax.set_ylabel("controller #")
    ax.set_title(f"ν-gap table of the set ({n} controllers)", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    return _save(fig, path)


def b_bound(run: CampaignRun, j: int, b_lower: float | None) -> str:
    """The bound on b(P, C_j) a decision rests on: "b ≥ x" (certified), "b ≤ y" (rejected)."""
    d = run.final.decisions.get(j)
    if d is None:
        return "—"
    if d.status == "certified":
        return "—" if b_lower is None else f"b ≥ {b_lower:.4g}"
    ev = d.evidence
    asin = np.arcsin
    if "nugap_upper" in ev and "b_upper" in ev:  # Park (2.14)
        up = float(np.sin(min(np.pi / 2, asin(ev["b_upper"]) + asin(ev["nugap_upper"]))))
    elif "b_upper_at_omega" in ev:  # pointwise rejection at ω₀
        up = float(np.sin(min(np.pi / 2, asin(ev["b_upper_at_omega"])
                              + asin(ev["kappa_at_omega"]))))
    elif "b_upper" in ev:  # tested
        up = float(ev["b_upper"])
    else:
        return "b ≤ β"
    return f"b ≤ {up:.4g}"


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "—" if x is None else format(x, spec)


def _scaling_text(run: CampaignRun, campaign: Campaign) -> str:
    s = campaign.scaling
    if isinstance(s, DiagonalScaling):
        how = "diagonal (given)"
    else:
        how = s
    if run.W_i is not None and run.W_o is not None:
        how += (f"; W_i = diag({', '.join(f'{x:.3g}' for x in np.diag(run.W_i))}), "
                f"W_o = diag({', '.join(f'{x:.3g}' for x in np.diag(run.W_o))})")
    return how


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #ccc;padding:2px 6px}
th{background:#f3f3f3}tr.certified td.status{color:#176117}tr.rejected td.status{color:#a11}
tr.undecided td.status{color:#777}img{max-width:100%}figure{margin:1em 0}
figcaption{font-size:.85em;color:#555}.note{color:#555;font-style:italic}
"""


def write_report(run: CampaignRun, campaign: Campaign, out_dir: str | Path, *,
                 infinite: InfiniteResult | None = None) -> Path:
    """Write ``out_dir/report.html`` and its PNGs; return the HTML path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = run.summary()
    esc = html.escape
    figs: dict[str, Figure_] = {}

    def fig(name: str, png: bytes, caption: str) -> None:
        figs[name] = Figure_(name, png, caption)

    params = controller_parameters(campaign, run.ids)
    if params is not None:
        names, theta = params
        fig("map.png", _plot_map(run, names, theta, out / "map.png"),
            "Certification map (Park Fig. 2.6 style): □ untested, ○ certified by inference, "
            "● tested & certified, ▲ tested & rejected, △ rejected by inference, "
            "◆ tested & undecided, × model loop unstable. Blue numbers: test order.")
    tests = list(run.facts.tests)
    if tests:
        fig("tests.png", _plot_sequence(run, out / "tests.png"),
            "Tested loops' b bounds in test order, and the decisions citing each test.")
        per = 12
        for k in range(0, len(tests), per):
            name = f"sigma_{k // per + 1}.png"
            fig(name, _plot_sigma(run, tests[k:k + per], out / name),
                "σ̄(T(P,C)) as bounded by each test (orange: band-wise upper envelope "
                "1/β_k with the allowed region shaded; red ▽: lower bounds 1/b⁺(ω_k) at the "
                "probe frequencies) against σ̄(T(P̂,C)) of the model (blue); dashed grey: "
                "the simulated truth (offline runs only).")
    fig("nugap.png", _plot_heatmap(run, out / "nugap.png"),
        "ν-gap table: white dots mark exact entries of the table, red × exact gaps computed "
        "during the campaign; other entries are grid lower bounds.")
    inf_html = ""
    if infinite is not None:
        from .infinite import plot_cover

        try:
            plot_cover(infinite, str(out / "kcell_cover.png"))
            fig("kcell_cover.png", (out / "kcell_cover.png").read_bytes(),
                "k-cell cover of the infinite set (Park Fig. 2.14 style).")
            inf = infinite.summary()
            inf_html = (f"<p>Infinite set: {inf['tests']} tests; cell area by status: "
                        + ", ".join(f"{esc(k)} {v:.4g}" for k, v in inf["area"].items())
                        + "</p>")
        except ValueError as exc:
            inf_html = f"<p class='note'>No k-cell cover: {esc(str(exc))}.</p>"

    def img(name: str) -> str:
        f = figs[name]
        b64 = base64.b64encode(f.png).decode("ascii")
        return (f"<figure><img alt='{esc(name)}' src='data:image/png;base64,{b64}'>"
                f"<figcaption>{esc(f.caption)} ({esc(name)})</figcaption></figure>")

    n_c, n_r, n_u = len(s["certified"]), len(s["rejected"]), len(s["undecided"])
    title = campaign.name or "ccert campaign"
    rows_summary = [
        ("campaign", esc(title), "name"),
        ("α", f"{run.alpha:g}", "alpha"),
        ("certify level", f"{s['certify_level']:g}", "certify-level"),
        ("reject level", f"{s['reject_level']:g}", "reject-level"),
        ("strategy", esc(str(s["strategy"])), "strategy"),
        ("scaling", esc(_scaling_text(run, campaign)), "scaling"),
        ("statistical bounds allowed", "yes" if campaign.allow_statistical else "no",
         "statistical"),
        ("controllers", str(len(run.ids)), "count-controllers"),
        ("tests used", str(s["tests"]), "count-tests"),
        ("certified", str(n_c), "count-certified"),
        ("rejected", str(n_r), "count-rejected"),
        ("undecided", str(n_u), "count-undecided"),
        ("model loop unstable (never proposed)", str(len(s["model_unstable"])),
         "count-model-unstable"),
    ]
    parts: list[str] = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{esc(title)} — ccert report</title><style>{_CSS}</style></head><body>",
        f"<h1>{esc(title)} — certification report</h1>",
        "<h2 id='summary'>Summary</h2><table>",
        *(f"<tr><th>{k}</th><td id='{i}'>{v}</td></tr>" for k, v, i in rows_summary),
        "</table>",
        "<h2 id='map'>Certification map</h2>",
    ]
    if "map.png" in figs:
        parts.append(img("map.png"))
    else:
        parts.append(f"<p class='note' id='no-map'>{NO_MAP_TEXT}: the controller set has no "
                     "2-parameter structure (no 2-parameter family, and the ids are not of "
                     "the form <code>rho=(a,b)</code> or <code>p=a,q=b</code>).</p>")

    counts = decisions_per_test(run)
    parts.append("<h2 id='tests'>Sequence of tests</h2>")
    if tests:
        parts.append(img("tests.png"))
        parts.append("<table id='test-table'><tr><th>#</th><th>test</th><th>controller</th>"
                     "<th>b⁻</th><th>b⁺</th><th>kind</th><th>stable</th><th>score</th>"
                     "<th>certified citing it</th><th>rejected citing it</th></tr>")
        for k, t in enumerate(tests):
            score = run.log[k].get("score") if k < len(run.log) else None
            c = counts[t.test_id]
            parts.append(
                f"<tr data-test='{esc(t.test_id)}'><td>{k + 1}</td><td>{esc(t.test_id)}</td>"
                f"<td>{esc(run.ids[t.controller])}</td><td>{t.b_lower:.6g}</td>"
                f"<td>{t.b_upper:.6g}</td><td>{esc(t.kind)}</td>"
                f"<td>{'yes' if t.stable else 'NO'}</td><td>{_fmt(score, 'd')}</td>"
                f"<td>{c['certified']}</td><td>{c['rejected']}</td></tr>")
        parts.append("</table>")
        parts.append("<h2 id='sigma'>Tested loops: σ̄(T(P,C)) and σ̄(T(P̂,C))</h2>")
        parts.extend(img(n) for n in figs if n.startswith("sigma_"))
    else:
        parts.append("<p class='note'>No tests were run.</p>")

    parts.append("<h2 id='nugap'>ν-gap table</h2>")
    parts.append(img("nugap.png"))

    if "kcell_cover.png" in figs or inf_html:
        parts.append("<h2 id='kcell'>Infinite set: k-cell cover</h2>")
        parts.append(inf_html)
        if "kcell_cover.png" in figs:
            parts.append(img("kcell_cover.png"))

    parts.append("<h2 id='controllers'>Controllers</h2><table id='controller-table'>"
                 "<tr><th>#</th><th>id</th><th>status</th><th>deciding test(s)</th>"
                 "<th>inequality</th><th>b bound</th><th>bound kind</th>"
                 "<th>b(P̂,C)</th><th>reason if undecided</th></tr>")
    for j, cid in enumerate(run.ids):
        c = s["controllers"][cid]
        st = c["status"]
        parts.append(
            f"<tr class='{st}' data-id='{esc(cid)}' data-status='{st}'><td>{j}</td>"
            f"<td>{esc(cid)}</td><td class='status'>{st}</td>"
            f"<td>{esc(', '.join(c['decided_by'] or [])) or '—'}</td>"
            f"<td>{esc(c['inequality'] or '—')}</td><td>{esc(b_bound(run, j, c['b_lower']))}</td>"
            f"<td>{esc(c['bound'] or '—')}</td><td>{_fmt(c['b_model'])}</td>"
            f"<td>{esc(c['reason'] or '')}</td></tr>")
    parts.append("</table>")
    parts.append("<p class='note'>Files beside this report: "
                 + ", ".join(esc(n) for n in figs) + ".</p></body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
