"""Write the bundled example files from the data printed in Park's thesis.

Run ``python examples/generate.py`` to regenerate; the outputs are
committed.  Values are transcribed from Park's thesis (2008; docs/design.md §0):
§2.6.1 (2.17)–(2.19), §2.7.2, §3.5, Appendix 2.9.1–2.9.2, and from
Regan's thesis (2022): Table 2.2 and Table 4.2 (§2.4, §4.5).

``main(out)`` writes into another directory (tests/test_examples.py regenerates
into a temporary one and compares); ``f100_scaling`` skips the ~30 s diagonal
scaling optimization by passing the weights.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent

# Park Appendix 2.9.1: F100 at sea level static, PLA 36°.
F100_A = [
    [-3.9180e0, 4.1886e0, -4.1148e-2, 1.2279e-1],
    [-1.8061e-1, -2.1480e0, 1.5853e-1, 6.6994e-4],
    [-1.3190e-1, -2.4056e-1, -6.6630e-1, 2.3770e-4],
    [-3.8191e-1, -1.0501e0, -6.7400e-2, -2.0000e0],
]
F100_B = [
    [5.1991e-1, 1.1942e0, 2.1974e-1, -2.4990e-2, -1.7226e-2],
    [3.6266e-1, 1.0836e-1, 7.2562e-3, -1.2133e-2, -7.2114e-3],
    [2.8427e-1, 3.3231e-2, 5.7770e-3, 5.7672e-3, 1.6319e-3],
    [9.3743e-1, 7.3072e-2, 1.7417e-2, 2.0418e-2, 1.0634e-1],
]
F100_C = [
    [2.2043e1, 0, 0, 0],
    [0, 2.7339e1, 0, 0],
    [3.7700e1, 1.0341e1, -7.6298e-3, -4.3237e-3],
    [8.0543e0, 3.1436e-1, -6.6634e-2, -3.7135e-2],
    [-2.9070e0, -7.9884e0, -5.1265e-1, 2.6855e-3],
]
F100_D = [
    [0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0],
    [1.0036e0, -8.2350e-1, -1.5200e-1, -5.6233e-2, -5.8600e-2],
    [9.7674e-1, -5.7450e0, -3.8500e-1, 9.5762e-3, -2.2963e-2],
    [7.1316e0, 5.5560e-1, 1.32470e-1, 1.5533e-1, 4.8290e-2],
]
# Park Appendix 2.9.2
F100_KP = [
    [-4.3945e-3, 3.9063e-3, 0, 1.1719e-2, 5.8594e-3],
    [1.9531e-3, -2.9297e-3, 0, -1.9531e-3, 9.7656e-3],
    [-2.5391e-2, 1.5625e-2, -6.2500e-2, 6.2500e-2, -9.3750e-2],
    [2.3438e-1, -1.2500e-1, -5.0000e-1, -2.5000e-1, 0],
    [-4.5313e-1, 5.0000e-1, 1.5000e0, 7.5000e-1, 2.0000e0],
]
F100_KI = [
    [2.4826e-4, 6.6527e-3, -3.3803e-3, 9.0337e-4, 2.1197e-3],
    [9.2531e-5, -1.5441e-3, 8.1495e-3, -8.8501e-3, 1.2418e-3],
    [2.5726e-2, -2.3225e-2, -5.5274e-2, 4.4241e-2, -3.6174e-3],
    [-2.2895e-2, -4.8496e-1, 4.9878e-1, -7.8880e-2, 1.3700e-1],
    [4.8743e-2, 8.6349e-1, -1.0482e0, 1.0015e-1, -1.0255e-1],
]


def pi_controller(kp: list[list[float]], ki: list[list[float]], name: str) -> dict[str, object]:
    """C(s) = K_P + K_I/s, Park (2.21): x' = e, u = K_I x + K_P e."""
    n = len(kp)
    return {
        "type": "ss",
        "name": name,
        "A": np.zeros((n, n)).tolist(),
        "B": np.eye(n).tolist(),
        "C": ki,
        "D": kp,
        "dt": None,
    }


def park_siso_controller(rho1: float, rho2: float) -> dict[str, object]:
    """C(z) = ρ₁ z / (z + ρ₂), Park (2.17), dt = 1."""
    return {
        "type": "tf",
        "num": [rho1, 0.0],
        "den": [1.0, rho2],
        "dt": 1.0,
        "name": f"rho=({rho1:g},{rho2:g})",
    }


def park_siso_grid(out: Path = HERE) -> list[dict[str, object]]:
    """Grid points of Park (2.17) that stabilize P̂ (checked with ccert's exact margin)."""
    from ccert.schemas.documents import load_system, parse_system
    from ccert.workers.margin import b_margin

    model = load_system(out / "park_siso_plant_model.json")
    out = []
    for r1 in np.round(np.arange(-0.625, 2.2, 0.25), 4):
        for r2 in np.round(np.arange(-0.75, 0.76, 0.25), 4):
            sysd = park_siso_controller(float(r1), float(r2))
            if b_margin(model, parse_system(sysd)).stable:
                out.append({"id": f"rho=({r1:g},{r2:g})", "system": sysd})
    return out


def f100_family(span: float = 0.3, points: int = 9) -> list[dict[str, object]]:
    """Park §2.6.2: ±30 % on K_P(1,1) and K_I(2,2), a 9×9 grid (81 controllers)."""
    out = []
    for a in np.linspace(1 - span, 1 + span, points):
        for c in np.linspace(1 - span, 1 + span, points):
            kp = np.array(F100_KP)
            ki = np.array(F100_KI)
            kp[0, 0] *= a
            ki[1, 1] *= c
            cid = f"kp11x{a:.3f}_ki22x{c:.3f}"
            out.append({"id": cid, "system": pi_controller(kp.tolist(), ki.tolist(), cid)})
    return out


OUT = HERE


def write(name: str, obj: object) -> None:
    (OUT / name).write_text(json.dumps(obj, indent=1) + "\n")


def write_yaml(name: str, obj: object, header: str) -> None:
    """YAML with a comment header (what the file is, its sources and assumptions)."""
    lines = "".join(f"# {x}".rstrip() + "\n" for x in header.strip().splitlines())
    obj = json.loads(json.dumps(obj, default=float))  # plain floats (no numpy scalars)
    body = yaml.safe_dump(
        obj, sort_keys=False, default_flow_style=None, allow_unicode=True, width=100
    )
    (OUT / name).write_text(lines + body)


def main(out: Path = HERE, *, f100_scaling: tuple[list[float], list[float]] | None = None) -> None:
    global OUT
    OUT = Path(out)
    OUT.mkdir(parents=True, exist_ok=True)
    # Park §2.6.1
    write(
        "park_siso_plant_true.json",
        {
            "type": "tf",
            "name": "P(z), Park (2.18)",
            "dt": 1.0,
            "num": np.polymul([0.1, 0, 0], [1, -0.3]).tolist(),
            "den": np.polymul(np.polymul([1, -0.8], [1, -0.4, 0.85]), [1, -1.2, 0.72]).tolist(),
        },
    )
    write(
        "park_siso_plant_model.json",
        {
            "type": "tf",
            "name": "P̂(z), Park (2.19)",
            "dt": 1.0,
            "num": [0.002985, 0.08012, 0.1259],
            "den": [1, -1.123, 1.014, -0.394],
        },
    )
    # Park §2.6.1 publishes no grid: we use ρ₁ ∈ {−0.625, −0.375, …, 2.125} (12 values,
    # avoiding ρ₁ = 0 where every ρ₂ gives C = 0), ρ₂ ∈ {−0.75, −0.5, …, 0.75} (7 values)
    # and keep the 73 points whose loop with P̂ is stable (Park: 74 points).
    siso = park_siso_grid(OUT)
    write("park_siso_controllers.json", {"controllers": siso})
    write(
        "park_siso_campaign.json",
        {
            "name": "Park §2.6.1 SISO example",
            "plant": json.loads((OUT / "park_siso_plant_model.json").read_text()),
            "controllers": siso,
            "alpha": 0.0,
            "strategy": "ccert",
        },
    )
    # Park §3.5
    write(
        "park_mimo_plant.json",
        {
            "type": "ss",
            "name": "P̂, Park §3.5",
            "A": np.diag([-1, -0.5, -3, -5.0]).tolist(),
            "B": [[1, 0], [2, 0], [0, 2], [0, 1]],
            "C": [[1, 0, 1, 0], [0, 1.5, 0, 1]],
            "D": [[0, 0], [0, 0]],
            "dt": None,
        },
    )
    write(
        "park_mimo_C0.json",
        {
            "type": "ss",
            "name": "C0, Park §3.5",
            "A": [[-1, 0], [0, -1]],
            "B": [[2, 0], [0, 2]],
            "C": [[0.5, 0.5], [0.5, 0.5]],
            "D": [[0, 0], [0, 0]],
            "dt": None,
        },
    )
    write(
        "park_mimo_C1.json",
        {
            "type": "ss",
            "name": "C1, Park §3.5",
            "A": [[-1, 0], [0, -1]],
            "B": [[1, 0], [0, 1]],
            "C": [[0, 1], [1, 0]],
            "D": [[0.5, 0], [0, 0.25]],
            "dt": None,
        },
    )
    # Park §2.3-style WNC counterexample (κ small, unstable-pole counts differ)
    write(
        "wnc_fail_C0.json",
        {"type": "tf", "name": "(s-1)/((s-2)(s-3))", "num": [1, -1], "den": [1, -5, 6], "dt": None},
    )
    write(
        "wnc_fail_C1.json",
        {"type": "tf", "name": "-1.22/(s+7.32)", "num": [-1.22], "den": [1, 7.32], "dt": None},
    )
    # F100, Park Appendix 2.9
    write(
        "f100_plant.json",
        {
            "type": "ss",
            "name": "F100 SLS PLA 36 (Park App. 2.9.1)",
            "A": F100_A,
            "B": F100_B,
            "C": F100_C,
            "D": F100_D,
            "dt": None,
        },
    )
    write(
        "f100_controller_nominal.json",
        pi_controller(F100_KP, F100_KI, "F100 nominal PI (Park App. 2.9.2)"),
    )
    write("f100_controllers.json", {"controllers": f100_family()})
    # Park §2.6.2: a 2nd-order model by balanced truncation of the full model
    import control

    full = control.ss(np.array(F100_A), np.array(F100_B), np.array(F100_C), np.array(F100_D))
    red = control.balred(full, 2, method="truncate")
    model = {
        "type": "ss",
        "name": "F100 2-state model (balanced truncation)",
        "A": np.asarray(red.A).tolist(),
        "B": np.asarray(red.B).tolist(),
        "C": np.asarray(red.C).tolist(),
        "D": np.asarray(red.D).tolist(),
        "dt": None,
    }
    write("f100_plant_model_2state.json", model)
    write(
        "f100_campaign.json",
        {
            "name": "F100 §2.6.2: 81 PI controllers, ±30 % on K_P(1,1) and K_I(2,2)",
            "plant": model,
            "controllers": {
                "family": "pi",
                "kp": F100_KP,
                "ki": F100_KI,
                "vary": [
                    {"gain": "kp", "entry": [0, 0], "span": 0.3, "points": 9},
                    {"gain": "ki", "entry": [1, 1], "span": 0.3, "points": 9},
                ],
            },
            "alpha": 0.0,
            "strategy": "ccert",
            "scaling": "diagonal",
        },
    )
    f100_yaml(model, f100_scaling)
    park_infinite()
    regan_2x2()
    regan_2x2_sampled()
    park_siso_record()


# --------------------------------------------------------------------------- F100 (YAML)


def f100_yaml(model: dict[str, Any], scaling: tuple[list[float], list[float]] | None) -> None:
    """examples/f100.yaml: Park's 81 F100 controllers at α = 0.02 with the scaling fixed.

    The campaign format holds systems, not file references, so the 2-state model is
    embedded (it is f100_plant_model_2state.json); the truth (the full 4-state model,
    f100_plant.json) is f100.truth.yaml beside it, where ``ccert demo --campaign`` finds
    it.  The constant diagonal scaling is the one ``scaling: diagonal`` optimizes on the
    model (as f100_campaign.json asks), computed once here and stored, as a site would;
    this saves the coordinator's precompute about 30 s.
    """
    from ccert.schemas.documents import parse_campaign
    from ccert.workers.runtime.jobs import resolve_scaling

    family = {
        "family": "pi",
        "kp": F100_KP,
        "ki": F100_KI,
        "vary": [
            {"gain": "kp", "entry": [0, 0], "span": 0.3, "points": 9},
            {"gain": "ki", "entry": [1, 1], "span": 0.3, "points": 9},
        ],
    }
    spec: dict[str, Any] = {
        "name": "F100 (Park §2.6.2, App. 2.9): 81 PI controllers, ±30 % on K_P(1,1) and "
        "K_I(2,2), 2-state model, fixed diagonal scaling, α = 0.02",
        "plant": model,
        "controllers": family,
        "alpha": 0.02,
        "strategy": "ccert",
    }
    if scaling is None:
        c = parse_campaign({**spec, "scaling": "diagonal"}, "f100")
        ctrls = [e.system.to_state_space() for e in c.controller_set().controllers]
        W_i, W_o, _how = resolve_scaling(c, c.plant.to_state_space(), ctrls)  # type: ignore[union-attr]
        assert W_i is not None and W_o is not None
        scaling = ([float(x) for x in np.diag(W_i)], [float(x) for x in np.diag(W_o)])
    spec["scaling"] = {"W_i": list(scaling[0]), "W_o": list(scaling[1])}
    write_yaml(
        "f100.yaml",
        spec,
        """
F100 engine campaign, campaign/1 (Park 2008 §2.6.2, Appendix 2.9.1-2.9.2).
Plant model P̂: the 2-state balanced truncation of the full model (= f100_plant_model_2state.json).
Controllers: C(s) = K_P + K_I/s, Park's gains with K_P(1,1) and K_I(2,2) varied by ±30 % on a
9 x 9 grid (81 controllers, ids kp11x…,ki22x…).
Truth for simulated tests: f100.truth.yaml (the full 4-state model, = f100_plant.json);
`ccert demo --campaign examples/f100.yaml` finds it beside this file.
Scaling: the constant diagonal W_i, W_o that `scaling: diagonal` optimizes on the model,
computed once by examples/generate.py and fixed here (saves ~30 s of precompute).
α = 0.02: Park's α = 0.2 results are out of reach with the published data (docs/design.md §5); with
this scaling the truth margins are ≈ 0.04.
Generated by examples/generate.py; do not edit by hand.""",
    )
    write_yaml(
        "f100.truth.yaml",
        json.loads((OUT / "f100_plant.json").read_text()),
        """
The truth plant of examples/f100.yaml: the full F100 model, SLS PLA 36° (Park App. 2.9.1).
Generated by examples/generate.py (= f100_plant.json).""",
    )


# --------------------------------------------------------------------------- Park §2.7.2


PARK_INFINITE_BOX = [(-0.5, 0.25), (-0.25, 0.5)]
PARK_INFINITE_CELL = 0.25


def park_infinite() -> None:
    """examples/park_infinite.yaml: Park's continuously parametrized set, k-cell mode."""
    box, cell = PARK_INFINITE_BOX, PARK_INFINITE_CELL
    centres = [[float(x) for x in np.arange(lo + cell / 2, hi, cell)] for lo, hi in box]
    model = json.loads((OUT / "park_siso_plant_model.json").read_text())
    doc = {
        "format": "kcell-campaign/1",
        "campaign": {
            "name": "Park §2.7.2: C = ρ₁z/(z + ρ₂) on a parameter box, k-cells",
            "plant": model,
            "controllers": {
                "family": "tf",
                "num": ["rho1", 0.0],
                "den": [1.0, "rho2"],
                "dt": 1.0,
                "grid": {"rho1": centres[0], "rho2": centres[1]},
            },
            "alpha": 0.3,
            "strategy": "park",
        },
        "kcell": {"box": [list(b) for b in box], "cell": cell, "min_radius": 0.03, "max_tests": 40},
    }
    write_yaml(
        "park_infinite.yaml",
        doc,
        """
Park 2008 §2.7.2: the infinite set C(ρ) = ρ₁z/(z + ρ₂), ρ in a box, certified by k-cells at
α = 0.3 (kcell-campaign/1, see schemas/kcell.py).  Plant model P̂ and truth P as §2.6.1.
Park gives no box: this one has 0.25-cells centred at Park's first two test points
(−0.125, 0.125) and (−0.125, 0.375); cells with radius < 0.03 are excluded (Park).
campaign.controllers.grid holds the initial cell centres: the finite set a coordinator runs
(`ccert demo --campaign examples/park_infinite.yaml`); the k-cell mode certifies the box:
  ccert report examples/park_infinite.yaml \\
      --simulate-truth examples/park_siso_plant_true.json --out DIR
Truth: park_infinite.truth.yaml (= park_siso_plant_true.json).
Generated by examples/generate.py; do not edit by hand.""",
    )
    write_yaml(
        "park_infinite.truth.yaml",
        json.loads((OUT / "park_siso_plant_true.json").read_text()),
        """
The truth plant of examples/park_infinite.yaml: Park (2.18), as park_siso_plant_true.json.
Generated by examples/generate.py.""",
    )


# --------------------------------------------------------------------------- Regan §4.5

# Regan 2022, Table 2.2: G_{j→i}(s) = k ω² / (s² + 2ζω s + ω²), ω = 2π f: (k, f [Hz], ζ)
# of the element from input j to output i; z = G u (Eq. 2.34).
REGAN_G = {
    (0, 0): (1.0, 3.0, 0.2),
    (0, 1): (0.5, 5.0, 0.3),
    (1, 0): (0.25, 4.0, 0.1),
    (1, 1): (1.0, 6.0, 0.4),
}
# Table 4.2: K_ij(s) = k_ij / (τ s + 1), τ = 0.053 s; u = K e, e = r − z (negative feedback)
REGAN_K = {(0, 0): 0.75, (0, 1): 0.25, (1, 0): 0.25, (1, 1): 0.5}
REGAN_TAU = 0.053
# Assumptions (Regan gives one plant and one controller, no model error and no set):
REGAN_MODEL_FREQ = 1.03  # P̂: every natural frequency 3 % high …
REGAN_MODEL_DAMP = 1.15  # … and every damping ratio 15 % high
REGAN_SPAN, REGAN_POINTS = 0.25, 7  # k11, k22 varied by ±25 % on a 7 × 7 grid
REGAN_ALPHA = 0.15


def regan_plant(freq: float = 1.0, damp: float = 1.0) -> dict[str, Any]:
    """The 2×2 plant as one 8-state ss (one 2nd-order block per element)."""
    A = np.zeros((8, 8))
    B = np.zeros((8, 2))
    C = np.zeros((2, 8))
    for n, ((i, j), (k, f, z)) in enumerate(sorted(REGAN_G.items())):
        w = 2 * np.pi * f * freq
        s = slice(2 * n, 2 * n + 2)
        A[s, s] = [[0.0, 1.0], [-w * w, -2 * z * damp * w]]
        B[2 * n + 1, j] = k * w * w
        C[i, 2 * n] = 1.0
    return {
        "type": "ss",
        "A": A.tolist(),
        "B": B.tolist(),
        "C": C.tolist(),
        "D": np.zeros((2, 2)).tolist(),
        "dt": None,
    }


def regan_controller(k: dict[tuple[int, int], float], name: str) -> dict[str, Any]:
    """K(s) = [k_ij/(τs + 1)]: x' = (−x + e)/τ (2 states), u = [k_ij] x."""
    Km = [[k[(0, 0)], k[(0, 1)]], [k[(1, 0)], k[(1, 1)]]]
    return {
        "type": "ss",
        "name": name,
        "A": (-np.eye(2) / REGAN_TAU).tolist(),
        "B": (np.eye(2) / REGAN_TAU).tolist(),
        "C": Km,
        "D": np.zeros((2, 2)).tolist(),
        "dt": None,
    }


def regan_2x2() -> None:
    from ccert.schemas.documents import parse_system
    from ccert.workers.lti import freqresp

    truth = {**regan_plant(), "name": "Regan 2022 Table 2.2 plant G(s)"}
    model = {
        **regan_plant(REGAN_MODEL_FREQ, REGAN_MODEL_DAMP),
        "name": f"P̂: Regan's G with natural frequencies x{REGAN_MODEL_FREQ:g}, damping "
        f"ratios x{REGAN_MODEL_DAMP:g} (assumed model error)",
    }
    # check against Regan §4.5: κ_NS = σ_min(I + L_i) = 0.37 at 3.45 Hz with L_i = K G
    P, K = parse_system(truth), parse_system(regan_controller(REGAN_K, "K"))
    w = 2 * np.pi * np.linspace(0.05, 10.0, 4000)
    L = np.einsum("kij,kjl->kil", freqresp(K, w), freqresp(P, w))
    kns = np.array([np.linalg.svd(np.eye(2) + x, compute_uv=False).min() for x in L])
    kmin, fmin = float(kns.min()), float(w[np.argmin(kns)] / (2 * np.pi))
    assert abs(kmin - 0.37) < 0.01 and abs(fmin - 3.45) < 0.05, (kmin, fmin)
    ctrls = []
    for a in np.linspace(1 - REGAN_SPAN, 1 + REGAN_SPAN, REGAN_POINTS):
        for c in np.linspace(1 - REGAN_SPAN, 1 + REGAN_SPAN, REGAN_POINTS):
            k = {**REGAN_K, (0, 0): float(REGAN_K[(0, 0)] * a), (1, 1): float(REGAN_K[(1, 1)] * c)}
            cid = f"k11={k[(0, 0)]:.4g},k22={k[(1, 1)]:.4g}"
            ctrls.append({"id": cid, "system": regan_controller(k, cid)})
    assumed = f"""
Assumed (Regan gives one plant and one controller, no model error and no controller set):
- the truth P is Regan's plant (Table 2.2, z = G u, G_{{j→i}} = k ω²/(s² + 2ζωs + ω²),
  ω = 2π f): G11 (k 1, 3 Hz, ζ 0.2), G12 = G_{{2→1}} (k 0.5, 5 Hz, ζ 0.3),
  G21 = G_{{1→2}} (k 0.25, 4 Hz, ζ 0.1), G22 (k 1, 6 Hz, ζ 0.4); the disturbance N is left out;
- the model P̂ is the same structure with every natural frequency x{REGAN_MODEL_FREQ:g} and
  every damping ratio x{REGAN_MODEL_DAMP:g};
- the controllers are Regan's K_ij = k_ij/(0.053 s + 1) (Table 4.2; u = K e, e = r − z, i.e.
  ccert's u = −C y) with k11 = 0.75 and k22 = 0.5 each varied by ±{100 * REGAN_SPAN:g} % on a
  {REGAN_POINTS} x {REGAN_POINTS} grid, k12 = k21 = 0.25 fixed;
- α = {REGAN_ALPHA:g}: the truth margins b(P, C) of this set are about 0.11-0.22.
Check (examples/generate.py): with the nominal K, min σ_min(I + K G) = {kmin:.3f} at
{fmin:.2f} Hz; Regan §4.5 reports κ_NS = 0.37 at 3.45 Hz."""
    write_yaml(
        "regan_2x2.truth.yaml",
        truth,
        """
Regan 2022 §2.4 / §4.5: the 2×2 plant G(s) of Table 2.2 (8 states, continuous time), the truth
of examples/regan_2x2.yaml.  Generated by examples/generate.py.""",
    )
    write_yaml(
        "regan_2x2_model.yaml",
        model,
        """
The plant model P̂ of examples/regan_2x2.yaml (an assumed model error, see there).
Generated by examples/generate.py.""",
    )
    write_yaml(
        "regan_2x2_controllers.yaml",
        {"controllers": ctrls},
        f"""
Controller set of examples/regan_2x2.yaml: Regan's K (Table 4.2) with k11, k22 varied.
{assumed}
Generated by examples/generate.py.""",
    )
    write_yaml(
        "regan_2x2.yaml",
        {
            "name": "Regan §4.5 closed-loop 2×2: 49 controllers, k11 and k22 ±25 %, α = 0.15",
            "plant": model,
            "controllers": ctrls,
            "alpha": REGAN_ALPHA,
            "strategy": "ccert",
        },
        f"""
Regan 2022 §4.5 closed-loop 2×2 example as a ccert campaign (campaign/1).  The campaign
format holds systems, not file references: the model (= regan_2x2_model.yaml) and the
controllers (= regan_2x2_controllers.yaml) are embedded; the truth is regan_2x2.truth.yaml,
where `ccert demo --campaign examples/regan_2x2.yaml` finds it.
{assumed}
Generated by examples/generate.py; do not edit by hand.""",
    )


REGAN_DT = 0.01  # s: the lab's sample time for the sampled Regan campaign


def regan_2x2_sampled() -> None:
    """The Regan campaign as the lab's sampled loop: `ccert discretize` at dt = 0.01 s."""
    for src, dst in (
        ("regan_2x2.yaml", "regan_2x2_sampled.json"),
        ("regan_2x2.truth.yaml", "regan_2x2_sampled.truth.json"),
    ):
        _cli("discretize", str(OUT / src), "--dt", str(REGAN_DT), "-o", str(OUT / dst), "--json")


# --------------------------------------------------------------------------- a test record


RECORD_CONTROLLER = (-0.125, 0.5)  # Park §2.6.1 grid point, the first test of the demo


def _cli(*argv: str) -> None:
    from ccert.cli import main as ccert_main

    with contextlib.redirect_stdout(io.StringIO()):
        code = ccert_main(list(argv))
    if code != 0:
        raise RuntimeError(f"ccert {' '.join(argv)} failed ({code})")


def park_siso_record() -> None:
    """A test-record/1 (NPZ) of one simulated closed-loop test, made by the CLI:

    ccert excite --plant park_siso_plant_model.json --controller park_siso_record_controller.json
        --samples 256 --periods 2 --out park_siso_record_design.json
    ccert simulate --plant park_siso_plant_true.json --controller park_siso_record_controller.json
        --design park_siso_record_design.json --noise 0.001 --noise-kind uniform --seed 0
        --out park_siso_record.npz

    and the priors a test team states for it (park_siso_record_priors.json, the README tour's
    upload): the envelope from the model with safety 3, at rest before the experiment, and
    |v(t)| ≤ 0.001 on every measured channel (the uniform noise of the simulation).
    """
    r1, r2 = RECORD_CONTROLLER
    ctrl = park_siso_controller(r1, r2)
    write("park_siso_record_controller.json", ctrl)
    with tempfile.TemporaryDirectory() as tmp:
        design = Path(tmp) / "design.json"
        _cli(
            "excite",
            "--plant",
            str(OUT / "park_siso_plant_model.json"),
            "--controller",
            str(OUT / "park_siso_record_controller.json"),
            "--samples",
            "256",
            "--periods",
            "2",
            "--out",
            str(design),
            "--json",
        )
        (OUT / "park_siso_record_design.json").write_text(design.read_text())
        _cli(
            "simulate",
            "--plant",
            str(OUT / "park_siso_plant_true.json"),
            "--controller",
            str(OUT / "park_siso_record_controller.json"),
            "--design",
            str(design),
            "--noise",
            "0.001",
            "--noise-kind",
            "uniform",
            "--seed",
            "0",
            "--controller-id",
            str(ctrl["name"]),
            "--out",
            str(OUT / "park_siso_record.npz"),
            "--json",
        )
    write(
        "park_siso_record_priors.json",
        {"from_model_safety": 3.0, "u_bar": 0.0, "noise_amplitude": 0.001},
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
