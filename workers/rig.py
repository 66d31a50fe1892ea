"""A simulated closed-loop test rig (docs/estimation.md).

Given a truth plant P and a controller C (u = −C y + d, docs/design.md §1) and an
excitation design, it runs every experiment of the design and returns what
a lab would record: the injected signals w = [r; d], the measured plant
outputs y and plant inputs u (z = [y; u], the signals T(P, C) maps to).

Continuous-time loops are discretized *exactly*: the injected signals are
held constant over a sample (a DAC), so the sampled closed loop is the
zero-order-hold discretization of the continuous T(P, C) at the sample time.
:func:`true_loop` returns that same discrete T, and checks must use it
(Regan's pitfall: a coarse ZOH of the plant alone adds delay).  With
actuator saturation the loop is nonlinear; it is then simulated with a
fine internal step (P and C each discretized by ZOH at dt/substeps).

Pure functions; randomness only through the numpy Generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .excitation import ExcitationDesign, signals
from .lti import FloatArray, StateSpace
from .margin import closed_loop


def zoh(G: StateSpace, dt: float) -> StateSpace:
    """Exact zero-order-hold discretization of a continuous system (matrix exponential).

    Parameters
    ----------
    G : StateSpace
        A continuous-time system G = (A, B, C, D).
    dt : float
        The sample time.

    Returns
    -------
    StateSpace
        (e^{A dt}, ∫₀^dt e^{Aτ} dτ B, C, D) with sample time ``dt``.

    Raises
    ------
    ValueError
        If G is already discrete.
    """
    if G.dt is not None:
        raise ValueError("zoh: system is already discrete")
    n, m = G.n_states, G.n_inputs
    if n == 0:
        return StateSpace(G.A, G.B, G.C, G.D, dt, G.name)
    M = np.zeros((n + m, n + m))
    M[:n, :n] = G.A * dt
    M[:n, n:] = G.B * dt
    E = sla.expm(M)
    return StateSpace(E[:n, :n].copy(), E[:n, n:].copy(), G.C, G.D, dt, G.name)


def true_loop(P: StateSpace, C: StateSpace, dt: float | None = None) -> StateSpace:
    """The discrete T(P, C) that the rig simulates (no saturation).

    Discrete P, C: their closed loop (dt must match).  Continuous: the ZOH
    discretization of the continuous closed loop at ``dt``.

    Parameters
    ----------
    P : StateSpace
        The truth plant P, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base.
    dt : float or None, optional
        The design's sample time; needed for a continuous loop, checked against a discrete
        one (default ``None``).

    Returns
    -------
    StateSpace
        The discrete T(P, C) from w = [r; d] to z = [y; u].

    Raises
    ------
    ValueError
        If the loop is continuous and ``dt`` is missing, or discrete with another sample time.
    IncompatibleSystemsError
        As :func:`~ccert.workers.margin.closed_loop`.
    """
    T = closed_loop(P, C)
    if T.dt is None:
        if dt is None:
            raise ValueError("continuous loop: a sample time dt is needed")
        return zoh(T, dt)
    if dt is not None and abs(dt - T.dt) > 1e-12 * T.dt:
        raise ValueError(f"discrete loop has dt={T.dt:g}, design has dt={dt:g}")
    return T


@dataclass(frozen=True)
class RigOutput:
    """One simulated test: arrays of shape (n_experiments, K·N, channels)."""

    injected: FloatArray  # w = [r; d]
    measured: FloatArray  # z = [y; u] with measurement noise
    noise: FloatArray  # the noise that was added to z
    dt: float
    n_outputs: int  # p (plant outputs); z = [y (p); u (m)]
    saturated_fraction: float
    initial: str


def _noise(
    rng: np.random.Generator,
    shape: tuple[int, int, int],
    level: FloatArray,
    kind: str,
    color: float,
) -> FloatArray:
    """Measurement noise: 'gaussian' (std = level) or 'uniform' (|v| ≤ level), AR(1) colored.

    Coloring v[t] = c v[t−1] + (1 − |c|) e[t] keeps uniform noise within ±level.
    """
    if kind == "gaussian":
        e = rng.standard_normal(shape)
    elif kind == "uniform":
        e = rng.uniform(-1.0, 1.0, shape)
    else:
        raise ValueError(f"noise kind must be gaussian or uniform, got {kind!r}")
    if color:
        if not -1 < color < 1:
            raise ValueError("noise color must be in (−1, 1)")
        from scipy.signal import lfilter

        gain = 1 - abs(color) if kind == "uniform" else np.sqrt(1 - color**2)
        e = lfilter([gain], [1.0, -color], e, axis=1)
    return np.asarray(e * level[None, None, :], dtype=float)


def _simulate_linear(T: StateSpace, w: FloatArray, x0: FloatArray) -> FloatArray:
    """z[t] = C x + D w, x[t+1] = A x + B w for all experiments at once (exact recursion)."""
    n_exp, L, _ = w.shape
    A, B, Cm, D = T.A, T.B, T.C, T.D
    n = A.shape[0]
    X = np.empty((L, n_exp, n))
    x = x0.copy()
    Bw = w @ B.T  # (n_exp, L, n)
    for t in range(L):
        X[t] = x
        x = x @ A.T + Bw[:, t, :]
    z = np.einsum("ten,pn->etp", X, Cm) + w @ D.T
    return np.asarray(z, dtype=float)


def simulate(
    P: StateSpace,
    C: StateSpace,
    design: ExcitationDesign,
    *,
    rng: np.random.Generator,
    noise: float | list[float] = 0.0,
    noise_kind: str = "gaussian",
    noise_color: float = 0.0,
    initial: str = "rest",
    u_bar: float = 0.0,
    n_history: int = 200,
    saturation: float | None = None,
    substeps: int = 8,
) -> RigOutput:
    """Run the design on the loop (P, C); return injected and measured signals.

    ``initial``: "rest" (zero state at t = −N_r), "consecutive" (experiments
    run back to back, each starts where the previous ended: Park §4.5.3), or
    "random" (the loop was driven for ``n_history`` samples before −N_r by an
    input diag(s̃(τ))·Q with |s̃_j| ≤ u_bar, the form Park's ū assumes).
    ``noise``: level per measured channel (std or bound, see ``noise_kind``).
    ``saturation``: symmetric limit on the plant input u (then nonlinear).

    Parameters
    ----------
    P : StateSpace
        The truth plant P, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base.
    design : ExcitationDesign
        The excitation, with p + m input channels.
    rng : numpy.random.Generator
        The only source of randomness (noise and the "random" initial state).
    noise : float or list of float, optional
        Noise level, one for all or one per measured channel (default 0, no noise).
    noise_kind : str, optional
        "gaussian" (``noise`` is the std, the default) or "uniform" (``noise`` bounds |v|).
    noise_color : float, optional
        AR(1) coefficient c in (−1, 1) of the noise (default 0, white).
    initial : str, optional
        "rest" (the default), "consecutive" or "random", as above.
    u_bar : float, optional
        ū, the bound of the random pre-history input (default 0).
    n_history : int, optional
        Length of the random pre-history in samples (default 200).
    saturation : float or None, optional
        Symmetric limit on u, or ``None`` (the default, linear loop).
    substeps : int, optional
        Internal steps per sample for a continuous saturated loop (default 8).

    Returns
    -------
    RigOutput
        The injected w and measured z (with noise), each (n_experiments, K·N, p + m), the
        noise added, and the fraction of saturated samples.

    Raises
    ------
    ValueError
        If the design does not have p + m channels, ``initial`` or the noise kind or color
        is not valid, or a saturated loop has a plant that is not strictly proper.
    """
    p, m = P.n_outputs, P.n_inputs
    if design.n_inputs != p + m:
        raise ValueError(f"design has {design.n_inputs} input channels, T(P,C) needs {p + m}")
    dt = design.dt
    w_full = signals(design, include_pre=True)
    n_exp, _, nw = w_full.shape
    npre = design.n_pre
    level = np.broadcast_to(np.asarray(noise, dtype=float), (p + m,)).astype(float)
    sat_frac = 0.0
    if saturation is None:
        T = true_loop(P, C, dt)
        x0 = np.zeros((n_exp, T.n_states))
        if initial == "random" and u_bar > 0:
            s = rng.uniform(-u_bar, u_bar, (n_exp, n_history, nw))
            hist = s * design.Q.T[:, None, :]
            x0 = _final_state(T, hist, x0)
        if initial == "consecutive":
            z_list = []
            x = np.zeros((1, T.n_states))
            for i in range(n_exp):
                wi = w_full[i : i + 1]
                zi = _simulate_linear(T, wi, x)
                x = _final_state(T, wi, x)
                z_list.append(zi)
            z = np.concatenate(z_list, axis=0)
        elif initial in ("rest", "random"):
            z = _simulate_linear(T, w_full, x0)
        else:
            raise ValueError(f"initial must be rest, consecutive or random, got {initial!r}")
    else:
        z, sat_frac = _simulate_saturated(P, C, w_full, dt, saturation, substeps)
    z = z[:, npre:, :]
    w = w_full[:, npre:, :]
    v = (
        _noise(rng, z.shape, level, noise_kind, noise_color)
        if np.any(level > 0)
        else np.zeros_like(z)
    )
    return RigOutput(w, z + v, v, dt, p, sat_frac, initial)


def _final_state(T: StateSpace, w: FloatArray, x0: FloatArray) -> FloatArray:
    x = x0.copy()
    Bw = w @ T.B.T
    for t in range(w.shape[1]):
        x = x @ T.A.T + Bw[:, t, :]
    return np.asarray(x, dtype=float)


def _simulate_saturated(
    P: StateSpace, C: StateSpace, w: FloatArray, dt: float, limit: float, substeps: int
) -> tuple[FloatArray, float]:
    """Nonlinear loop u = sat(−C y + d); continuous parts at a fine internal step."""
    p, m = P.n_outputs, P.n_inputs
    if P.dt is None:
        h = dt / substeps
        Pd, Cd = zoh(P, h), zoh(C, h)
        nsub = substeps
    else:
        Pd, Cd, nsub = P, C, 1
    if np.any(Pd.D != 0):
        raise ValueError("saturation simulation needs a strictly proper plant")
    n_exp, L, _ = w.shape
    xp = np.zeros((n_exp, Pd.n_states))
    xc = np.zeros((n_exp, Cd.n_states))
    z = np.empty((n_exp, L, p + m))
    n_sat = 0
    for t in range(L):
        r, d = w[:, t, :p], w[:, t, p:]
        for k in range(nsub):
            y = xp @ Pd.C.T
            e = r - y
            uc = xc @ Cd.C.T + e @ Cd.D.T
            u_lin = uc + d  # u = C(r − y) + d, docs/design.md §1
            u = np.clip(u_lin, -limit, limit)
            if k == 0:
                z[:, t, :p] = y
                z[:, t, p:] = u
                n_sat += int(np.sum(np.abs(u_lin) > limit))
            xp = xp @ Pd.A.T + u @ Pd.B.T
            xc = xc @ Cd.A.T + e @ Cd.B.T
    return z, n_sat / float(n_exp * L * m)
