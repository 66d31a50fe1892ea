"""Write the bundled example files from the data printed in Park's thesis.

Run ``python examples/generate.py`` to regenerate; the outputs are
committed.  Values are transcribed from ../shared/seeds/003 (Park 2008):
§2.6.1 (2.17)–(2.19), §3.5, Appendix 2.9.1–2.9.2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# Park Appendix 2.9.1: F100 at sea level static, PLA 36°.
F100_A = [[-3.9180e+0, 4.1886e+0, -4.1148e-2, 1.2279e-1],
          [-1.8061e-1, -2.1480e+0, 1.5853e-1, 6.6994e-4],
          [-1.3190e-1, -2.4056e-1, -6.6630e-1, 2.3770e-4],
          [-3.8191e-1, -1.0501e+0, -6.7400e-2, -2.0000e+0]]
F100_B = [[5.1991e-1, 1.1942e+0, 2.1974e-1, -2.4990e-2, -1.7226e-2],
          [3.6266e-1, 1.0836e-1, 7.2562e-3, -1.2133e-2, -7.2114e-3],
          [2.8427e-1, 3.3231e-2, 5.7770e-3, 5.7672e-3, 1.6319e-3],
          [9.3743e-1, 7.3072e-2, 1.7417e-2, 2.0418e-2, 1.0634e-1]]
F100_C = [[2.2043e+1, 0, 0, 0],
          [0, 2.7339e+1, 0, 0],
          [3.7700e+1, 1.0341e+1, -7.6298e-3, -4.3237e-3],
          [8.0543e+0, 3.1436e-1, -6.6634e-2, -3.7135e-2],
          [-2.9070e+0, -7.9884e+0, -5.1265e-1, 2.6855e-3]]
F100_D = [[0, 0, 0, 0, 0],
          [0, 0, 0, 0, 0],
          [1.0036e+0, -8.2350e-1, -1.5200e-1, -5.6233e-2, -5.8600e-2],
          [9.7674e-1, -5.7450e+0, -3.8500e-1, 9.5762e-3, -2.2963e-2],
          [7.1316e+0, 5.5560e-1, 1.32470e-1, 1.5533e-1, 4.8290e-2]]
# Park Appendix 2.9.2
F100_KP = [[-4.3945e-3, 3.9063e-3, 0, 1.1719e-2, 5.8594e-3],
           [1.9531e-3, -2.9297e-3, 0, -1.9531e-3, 9.7656e-3],
           [-2.5391e-2, 1.5625e-2, -6.2500e-2, 6.2500e-2, -9.3750e-2],
           [2.3438e-1, -1.2500e-1, -5.0000e-1, -2.5000e-1, 0],
           [-4.5313e-1, 5.0000e-1, 1.5000e+0, 7.5000e-1, 2.0000e+0]]
F100_KI = [[2.4826e-4, 6.6527e-3, -3.3803e-3, 9.0337e-4, 2.1197e-3],
           [9.2531e-5, -1.5441e-3, 8.1495e-3, -8.8501e-3, 1.2418e-3],
           [2.5726e-2, -2.3225e-2, -5.5274e-2, 4.4241e-2, -3.6174e-3],
           [-2.2895e-2, -4.8496e-1, 4.9878e-1, -7.8880e-2, 1.3700e-1],
           [4.8743e-2, 8.6349e-1, -1.0482e+0, 1.0015e-1, -1.0255e-1]]


def pi_controller(kp: list[list[float]], ki: list[list[float]], name: str) -> dict[str, object]:
    """C(s) = K_P + K_I/s, Park (2.21): x' = e, u = K_I x + K_P e."""
    n = len(kp)
    return {"type": "ss", "name": name, "A": np.zeros((n, n)).tolist(),
            "B": np.eye(n).tolist(), "C": ki, "D": kp, "dt": None}


def park_siso_controller(rho1: float, rho2: float) -> dict[str, object]:
    """C(z) = ρ₁ z / (z + ρ₂), Park (2.17), dt = 1."""
    return {"type": "tf", "num": [rho1, 0.0], "den": [1.0, rho2], "dt": 1.0,
            "name": f"rho=({rho1:g},{rho2:g})"}


def park_siso_grid() -> list[dict[str, object]]:
    """Grid points of Park (2.17) that stabilize P̂ (checked with ccert's exact margin)."""
    from ccert.schemas.io import load_system, parse_system
    from ccert.workers.margin import b_margin

    model = load_system(HERE / "park_siso_plant_model.json")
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


def write(name: str, obj: object) -> None:
    (HERE / name).write_text(json.dumps(obj, indent=1) + "\n")


def main() -> None:
    # Park §2.6.1
    write("park_siso_plant_true.json", {
        "type": "tf", "name": "P(z), Park (2.18)", "dt": 1.0,
        "num": np.polymul([0.1, 0, 0], [1, -0.3]).tolist(),
        "den": np.polymul(np.polymul([1, -0.8], [1, -0.4, 0.85]), [1, -1.2, 0.72]).tolist()})
    write("park_siso_plant_model.json", {
        "type": "tf", "name": "P̂(z), Park (2.19)", "dt": 1.0,
        "num": [0.002985, 0.08012, 0.1259], "den": [1, -1.123, 1.014, -0.394]})
    # Park §2.6.1 publishes no grid: we use ρ₁ ∈ {−0.625, −0.375, …, 2.125} (12 values,
    # avoiding ρ₁ = 0 where every ρ₂ gives C = 0), ρ₂ ∈ {−0.75, −0.5, …, 0.75} (7 values)
    # and keep the 73 points whose loop with P̂ is stable (Park: 74 points).
    siso = park_siso_grid()
    write("park_siso_controllers.json", {"controllers": siso})
    write("park_siso_campaign.json", {
        "name": "Park §2.6.1 SISO example", "plant": json.loads(
            (HERE / "park_siso_plant_model.json").read_text()),
        "controllers": siso, "alpha": 0.0, "strategy": "ccert"})
    # Park §3.5
    write("park_mimo_plant.json", {
        "type": "ss", "name": "P̂, Park §3.5",
        "A": np.diag([-1, -0.5, -3, -5.0]).tolist(),
        "B": [[1, 0], [2, 0], [0, 2], [0, 1]],
        "C": [[1, 0, 1, 0], [0, 1.5, 0, 1]], "D": [[0, 0], [0, 0]], "dt": None})
    write("park_mimo_C0.json", {
        "type": "ss", "name": "C0, Park §3.5", "A": [[-1, 0], [0, -1]],
        "B": [[2, 0], [0, 2]], "C": [[0.5, 0.5], [0.5, 0.5]], "D": [[0, 0], [0, 0]],
        "dt": None})
    write("park_mimo_C1.json", {
        "type": "ss", "name": "C1, Park §3.5", "A": [[-1, 0], [0, -1]],
        "B": [[1, 0], [0, 1]], "C": [[0, 1], [1, 0]], "D": [[0.5, 0], [0, 0.25]],
        "dt": None})
    # Park §2.3-style WNC counterexample (κ small, unstable-pole counts differ)
    write("wnc_fail_C0.json", {"type": "tf", "name": "(s-1)/((s-2)(s-3))",
                               "num": [1, -1], "den": [1, -5, 6], "dt": None})
    write("wnc_fail_C1.json", {"type": "tf", "name": "-1.22/(s+7.32)",
                               "num": [-1.22], "den": [1, 7.32], "dt": None})
    # F100, Park Appendix 2.9
    write("f100_plant.json", {"type": "ss", "name": "F100 SLS PLA 36 (Park App. 2.9.1)",
                              "A": F100_A, "B": F100_B, "C": F100_C, "D": F100_D,
                              "dt": None})
    write("f100_controller_nominal.json",
          pi_controller(F100_KP, F100_KI, "F100 nominal PI (Park App. 2.9.2)"))
    write("f100_controllers.json", {"controllers": f100_family()})
    # Park §2.6.2: a 2nd-order model by balanced truncation of the full model
    import control

    full = control.ss(np.array(F100_A), np.array(F100_B), np.array(F100_C), np.array(F100_D))
    red = control.balred(full, 2, method="truncate")
    model = {"type": "ss", "name": "F100 2-state model (balanced truncation)",
             "A": np.asarray(red.A).tolist(), "B": np.asarray(red.B).tolist(),
             "C": np.asarray(red.C).tolist(), "D": np.asarray(red.D).tolist(), "dt": None}
    write("f100_plant_model_2state.json", model)
    write("f100_campaign.json", {
        "name": "F100 §2.6.2: 81 PI controllers, ±30 % on K_P(1,1) and K_I(2,2)",
        "plant": model,
        "controllers": {"family": "pi", "kp": F100_KP, "ki": F100_KI, "vary": [
            {"gain": "kp", "entry": [0, 0], "span": 0.3, "points": 9},
            {"gain": "ki", "entry": [1, 1], "span": 0.3, "points": 9}]},
        "alpha": 0.0, "strategy": "ccert", "scaling": "diagonal"})


if __name__ == "__main__":
    main()
