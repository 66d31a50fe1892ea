"""A continuous-time campaign as the sampled loop a lab test measures (ZOH at the test's dt).

Test data describe the sampled loop: the rig (or a real lab) holds the injected signals
over each sample, and a digital controller runs at the sample time.  For test data and
model-side numbers to describe one and the same loop, the whole campaign is discretized at
the test's sample time dt: the plant model P̂ by zero-order hold (exact for a DAC-driven
plant sampled at dt), and every controller by zero-order hold too, i.e. the controllers as
they run in the lab's sample loop.  Margins b(P̂_d, C_d), ν-gaps and the data's bounds are
then all on the discrete loop T(P_d, C_d), and a certificate of the discretized campaign
says so (its name and ``sampled`` field).  The truth plant of a simulation is discretized
the same way (``ccert discretize P.json --dt DT``).

The sampled loop differs from the continuous one (the hold adds about dt/2 of delay);
whether its margin is the one to certify is the test team's call, and the certificate
states which loop it is about.
"""

from __future__ import annotations

import math
from typing import Any

from ccert.schemas.campaign import Campaign
from ccert.schemas.lti import from_state_space
from ccert.workers.lti import StateSpace
from ccert.workers.rig import zoh


def check_sample_time(dt: float) -> float:
    """A positive, finite sample time, or ValueError naming ``--dt``.

    Parameters
    ----------
    dt : float
        The sample time in seconds.

    Returns
    -------
    float
        ``dt`` as a float.
    """
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"--dt must be a positive sample time in seconds, got {dt!r}")
    return float(dt)


def discretize_system(G: StateSpace, dt: float) -> StateSpace:
    """ZOH of a continuous system at dt; a discrete one must already have that dt.

    Parameters
    ----------
    G : StateSpace
        The system.
    dt : float
        The sample time in seconds.

    Returns
    -------
    StateSpace
        The zero-order-hold discretization (or ``G`` itself if already at ``dt``).

    Raises
    ------
    ValueError
        A bad ``dt``, or ``G`` discrete with another sample time.
    """
    dt = check_sample_time(dt)
    if G.dt is not None:
        if abs(G.dt - dt) > 1e-12 * dt:
            raise ValueError(f"the system is already discrete with dt = {G.dt:g}, not {dt:g}")
        return G
    return zoh(G, dt)


def discretize_campaign(campaign: Campaign, dt: float) -> Campaign:
    """The campaign with P̂ and every controller discretized by ZOH at dt (module docstring).

    Parameters
    ----------
    campaign : Campaign
        A continuous-time campaign.
    dt : float
        The test's sample time in seconds.

    Returns
    -------
    Campaign
        The sampled campaign (its ``sampled`` field records the source and dt).

    Raises
    ------
    ValueError
        A bad ``dt`` or an already discrete campaign.
    """
    dt = check_sample_time(dt)
    plant = campaign.plant.to_state_space()
    if plant.dt is not None:
        raise ValueError(f"the campaign is already discrete (dt = {plant.dt:g})")
    entries = []
    for e in campaign.controller_set().controllers:
        C = discretize_system(e.system.to_state_space(), dt)
        entries.append({"id": e.id, "system": from_state_space(C).model_dump(mode="json")})
    spec: dict[str, Any] = campaign.model_dump(mode="json", exclude_none=True)
    spec["plant"] = from_state_space(zoh(plant, dt)).model_dump(mode="json")
    spec["controllers"] = entries
    name = campaign.name or "campaign"
    spec["name"] = f"{name} — sampled at dt = {dt:g} s (ZOH of P̂ and every controller)"
    spec["sampled"] = {
        "dt": dt,
        "method": "zoh",
        "loop": "T(P_d, C_d): plant and controllers ZOH-discretized at dt",
    }
    return Campaign.model_validate(spec)
