"""What test length to run for a proposed controller (``GET /next``'s ``test_design``).

The planner (:mod:`ccert.workers.experiment_planner`) predicts the deterministic b⁻ of a
standard design from the campaign's priors; ``next`` proposes the shortest design whose
predicted b⁻ reaches 95 % of b(P̂, C) and says whether that is enough to certify the tested
controller at the campaign's level.  It needs an envelope (M̃, ρ̃ or from_model_safety) and
a noise amplitude in the campaign's priors, and a discrete campaign; otherwise ``next``
says what is missing.  A prediction guides the test team; only the record's bound decides.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .campaigns.prepared import Prepared


def proposal_design(p: Prepared, index: int) -> dict[str, Any]:
    """The recommended test length for proposing controller ``index`` (``GET /next``).

    The experiment planner's prediction of the deterministic b⁻ from the campaign's priors
    (``ccert excite --plan``), or why there is none.

    Parameters
    ----------
    p : Prepared
        The ready campaign's prepared facts.
    index : int
        The proposed controller's index.

    Returns
    -------
    dict
        ``{"available": True, ...the planned design...}`` or ``{"available": False,
        "reason": ...}``.
    """
    from ccert.workers.error_bounds import priors_from_model
    from ccert.workers.experiment_planner import PlanPriors, plan_test
    from ccert.workers.margin import diag_scaling, scale_plant
    from ccert.workers.rig import true_loop

    spec = p.spec
    pr = spec.priors
    model = spec.plant.to_state_space()
    if model.dt is None:
        return {
            "available": False,
            "reason": "continuous-time campaign: discretize it at "
            "the test's sample time (ccert discretize) to plan tests from data",
        }
    if (
        pr is None
        or pr.noise_amplitude is None
        or (pr.from_model_safety is None and (pr.M is None or pr.rho is None))
    ):
        return {
            "available": False,
            "reason": "give the campaign's priors an envelope (M and "
            "rho, or from_model_safety) and noise_amplitude to get a recommended test "
            "length (ccert excite --plan)",
        }
    W_i, W_o = diag_scaling(p.W_i), diag_scaling(p.W_o)
    b = float(p.b_model[index])
    if b <= 0:
        return {"available": False, "reason": "the model loop is unstable"}
    u_max = pr.u_max or 1.0
    u_bar = pr.u_bar or 0.0
    try:
        if pr.M is not None and pr.rho is not None:
            M, rho = pr.M, pr.rho
        else:
            assert pr.from_model_safety is not None
            T = true_loop(scale_plant(model, W_i, W_o), p.controllers[index], model.dt)
            env = priors_from_model(T, safety=pr.from_model_safety, u_max=u_max, u_bar=u_bar)
            M, rho = env.M, env.rho
        n_ch = model.n_outputs + model.n_inputs
        plan = plan_test(PlanPriors(M, rho, u_bar, pr.noise_amplitude, n_ch), b, amplitude=u_max)
    except ValueError as exc:
        return {"available": False, "reason": f"no plan: {exc}"}
    c = plan.best
    return {
        "available": True,
        "kind": "prediction",
        "target": plan.target,
        "reached": plan.reached,
        "n_period": c.n_period,
        "n_pre": c.n_pre,
        "periods": c.periods,
        "amplitude": c.amplitude,
        "samples": c.samples,
        "predicted_b_lower": c.b_lower,
        "certifies_at_level": bool(c.b_lower >= spec.certify_level),
        "command": f"ccert excite --plan --noise-amplitude {pr.noise_amplitude:g} "
        f"--amplitude {u_max:g} (or --samples {c.n_period} --pre {c.n_pre} "
        f"--periods {c.periods})",
    }
