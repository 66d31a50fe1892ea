"""A running test (workers/live_test.py): its bound at every completed period is the batch
path's on the same samples, the growth rule stops an unstable loop within 2 periods, and a
deterministic bound that reaches the target stops it as decided."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ccert.schemas.documents import load_system
from ccert.workers.error_bounds import priors_from_model
from ccert.workers.excitation import standard_design, zippered_design
from ccert.workers.live_test import (
    LiveTest,
    cut_end,
    predict_full_length,
    record_cut,
    stop_rule,
    useless_rule,
)
from ccert.workers.lti import freqresp, ss
from ccert.workers.margin import b_margin
from ccert.workers.margin_from_data import estimate_margin
from ccert.workers.rig import simulate, true_loop

EX = Path(__file__).resolve().parents[2] / "examples"
P = load_system(EX / "park_siso_plant_true.json")


def park_controller(r1: float, r2: float):  # type: ignore[no-untyped-def]
    """C(z) = ρ1 z/(z + ρ2), Park (2.17), dt = 1."""
    return ss([[-r2]], [[1.0]], [[-r1 * r2]], [[r1]], 1.0)


def design(periods: int = 4):  # type: ignore[no-untyped-def]
    return zippered_design(dt=1.0, n_inputs=2, n_period=128, periods=periods, n_pre=128)


def feed(test: LiveTest, w: np.ndarray, z: np.ndarray, block: int) -> list:  # type: ignore[type-arg]
    out = []
    for k0 in range(0, w.shape[0], block):
        out.extend(test.add(w[k0 : k0 + block], z[k0 : k0 + block]))
    return out


def test_every_completed_period_gives_the_batch_bound_on_its_samples() -> None:
    C = park_controller(0.2, 0.2)
    d = design(4)
    rec = simulate(P, C, d, rng=np.random.default_rng(3), noise=0.002, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0), safety=2.0, u_max=5.0, u_bar=0.0, noise_bound=0.002
    )
    live = LiveTest(d, n_outputs=1, priors=pr)
    bounds = feed(live, rec.injected[0], rec.measured[0], block=37)  # not period-aligned
    assert [b.periods for b in bounds] == [1, 2, 3, 4]
    batch = estimate_margin(rec.injected, rec.measured, d, n_outputs=1, priors=pr, kappa=False)
    last = bounds[-1].estimate
    assert last is not None and last.bound.kind == "deterministic"
    assert last.bound.b_lower == batch.bound.b_lower and last.bound.b_upper == batch.bound.b_upper
    b_true = b_margin(P, C).b
    for b in bounds:  # every period's deterministic bound holds on the truth
        assert b.estimate is not None
        assert b.estimate.bound.b_lower <= b_true <= b.estimate.bound.b_upper
    st = live.status()
    assert st.samples == d.n_record and st.periods == 4 and st.statistical is not None
    upper = live.margin_upper_estimate(st)
    assert upper is not None and upper == pytest.approx(b_true, rel=0.2) and upper >= 0.9 * b_true


def test_an_unstable_loop_is_stopped_by_the_growth_rule_within_two_periods() -> None:
    C = park_controller(3.0, 0.2)  # destabilizes Park's plant
    assert not b_margin(P, C).stable
    d = design(6)
    rec = simulate(P, C, d, rng=np.random.default_rng(0))
    live = LiveTest(d, n_outputs=1, priors=None)
    stopped = None
    for k0 in range(0, d.n_record, 16):
        live.add(rec.injected[0, k0 : k0 + 16], rec.measured[0, k0 : k0 + 16])
        decision = stop_rule(live, live.status())
        if decision.stop:
            stopped = (live.samples, decision)
            break
    assert stopped is not None
    samples, decision = stopped
    assert decision.rule == "unsafe" and "output growth" in decision.reason
    assert samples <= 2 * d.n_period


def test_a_bound_that_reaches_the_target_stops_the_test_as_decided() -> None:
    """The rule stops at the first completed period whose deterministic b⁻ reaches the
    target (here half the full record's b⁻: a zippered design at N = 128 is limited by the
    between-bin interpolation, so its bound is low but valid)."""
    C = park_controller(0.2, 0.2)
    d = design(6)
    rec = simulate(P, C, d, rng=np.random.default_rng(5), noise=0.001, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0), safety=2.0, u_max=5.0, u_bar=0.0, noise_bound=0.001
    )
    full = estimate_margin(rec.injected, rec.measured, d, n_outputs=1, priors=pr, kappa=False)
    assert full.bound.kind == "deterministic" and full.bound.b_lower > 0
    target = 0.5 * full.bound.b_lower
    live = LiveTest(d, n_outputs=1, priors=pr)
    decisions = []
    for k in range(d.periods):
        sl = slice(k * d.n_period, (k + 1) * d.n_period)
        live.add(rec.injected[0, sl], rec.measured[0, sl])
        decisions.append(stop_rule(live, live.status(), certify_at=target))
    first = next(k for k, dec in enumerate(decisions) if dec.stop)
    lows = [b.estimate.bound.b_lower for b in live.bounds if b.estimate is not None]
    assert first == next(k for k, b in enumerate(lows) if b >= target)
    assert decisions[first].rule == "decided" and "deterministic b⁻" in decisions[first].reason
    assert first < d.periods - 1  # before the planned end
    assert all(not dec.stop for dec in decisions[:first])
    # an unreachable target never stops it; a floor above the margin does, as unsafe
    b_true = b_margin(P, C).b
    assert not stop_rule(live, live.status(), certify_at=0.99).stop
    unsafe = stop_rule(live, live.status(), margin_floor=min(1.0, 1.5 * b_true))
    assert unsafe.rule == "unsafe" and "floor" in unsafe.reason
    assert not stop_rule(live, live.status(), margin_floor=0.5 * b_true).stop


def test_a_standard_design_streamed_experiment_after_experiment_gives_the_batch_bounds() -> None:
    """Park's standard design (two experiments, Q Hadamard): the samples of experiment 1,
    then of experiment 2, in blocks that straddle the boundary; a bound at every completed
    period of the second, equal to the batch path's on the record cut there."""
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=4, n_pre=128)
    assert d.n_experiments == 2
    rec = simulate(P, C, d, rng=np.random.default_rng(2), noise=1e-4, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0),
        safety=3.0,
        u_max=1.0,
        u_bar=0.0,
        noise_bound=None,
        noise_amplitude=1e-4,
    )
    live = LiveTest(d, n_outputs=1, priors=pr)
    w = rec.injected.reshape(-1, 2)  # experiment 1, then experiment 2
    z = rec.measured.reshape(-1, 2)
    got = feed(live, w[: d.n_record + 50], z[: d.n_record + 50], 37)
    assert got == [] and live.status().bound is None  # nothing before experiment 2 ends a period
    got += feed(live, w[d.n_record + 50 :], z[d.n_record + 50 :], 37)
    assert [b.periods for b in got] == [1, 2, 3, 4] and live.samples == 2 * d.n_record
    for b in got:
        k = b.periods
        cut = (rec.injected[:, : k * 128], rec.measured[:, : k * 128])
        ref = estimate_margin(
            *cut, replace(d, periods=k), n_outputs=1, priors=live.priors_for(k), kappa=False
        )
        assert b.estimate is not None and b.estimate.bound.kind == "deterministic"
        assert b.estimate.bound.b_lower == ref.bound.b_lower
        assert b.estimate.bound.b_upper == ref.bound.b_upper
        np.testing.assert_array_equal(live.record(k)[0], cut[0])
    b_true = b_margin(P, C).b
    assert 0 < got[-1].estimate.bound.b_lower <= b_true <= got[-1].estimate.bound.b_upper  # type: ignore[union-attr]
    assert live.status().statistical is None  # no recursive estimate across experiments
    assert not stop_rule(live, live.status()).stop


def test_designs_that_cannot_be_estimated_live_are_refused() -> None:
    two = standard_design(dt=1.0, n_inputs=2, n_period=64, periods=2, n_pre=64, max_bins=10)
    with pytest.raises(ValueError, match="singular"):
        LiveTest(replace(two, Q=np.ones((2, 2))), n_outputs=1, priors=None)
    d = design(2)
    live = LiveTest(d, n_outputs=1, priors=None)
    with pytest.raises(ValueError, match="shape"):
        live.add(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="records 256 samples"):
        live.add(np.zeros((300, 2)), np.zeros((300, 2)))


PHAT = load_system(EX / "park_siso_plant_model.json")
PARK_C = ss([[-0.5]], [[1.0]], [[0.125 * 0.5]], [[-0.125]], 1.0)  # rho=(-0.125,0.5)


def standard_run(noise: float, *, seed: int = 3, priors_loop=None):  # type: ignore[no-untyped-def]
    """Park's standard design (N = 128, K = 4) on the rig with |v| ≤ noise, priors from the
    model loop (or ``priors_loop``), fed period by period; the live test and its bounds."""
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=4, n_pre=128)
    rec = simulate(P, PARK_C, d, rng=np.random.default_rng(seed), noise=noise, noise_kind="uniform")
    loop = priors_loop if priors_loop is not None else true_loop(PHAT, PARK_C, 1.0)
    pr = priors_from_model(
        loop, safety=3.0, u_max=1.0, u_bar=0.0, noise_bound=None, noise_amplitude=noise
    )
    live = LiveTest(d, n_outputs=1, priors=pr)
    bounds = feed(live, rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2), 128)
    assert [b.periods for b in bounds] == [1, 2, 3, 4]
    return live, bounds


@pytest.mark.parametrize("noise", [1e-4, 1e-2, 3e-2])
def test_the_full_length_prediction_from_one_period_is_close_to_the_full_record_s_bound(
    noise: float,
) -> None:
    """The bound predicted for K = 4 periods after the first one (the estimate so far with a
    4-period record's error terms) is the 4-period record's bound to a few per cent, at
    three noise levels; from the last period it is that period's bound exactly."""
    live, bounds = standard_run(noise)
    full = bounds[-1].estimate
    assert full is not None
    pred = predict_full_length(live, bounds[0])
    assert pred is not None and pred.periods == 4
    assert pred.b_lower == pytest.approx(full.bound.b_lower, rel=0.05)
    assert pred.b_upper == pytest.approx(full.bound.b_upper, rel=0.05)
    assert pred.b_lower < full.bound.b_lower + 0.02  # not wildly optimistic either
    last = predict_full_length(live, bounds[-1])
    assert last is not None
    assert last.b_lower == pytest.approx(full.bound.b_lower, rel=1e-12)
    assert last.b_upper == pytest.approx(full.bound.b_upper, rel=1e-12)
    assert predict_full_length(live, replace(bounds[0], estimate=None)) is None


def test_a_noise_limited_test_is_stopped_as_useless_and_told_what_noise_would_certify() -> None:
    """|v| ≤ 0.03: after one period the 4-period record is predicted to stay under
    a_c = 0.3 (and b⁺ = 1 rejects nothing), so the rule says useless and names the noise
    amplitude that would certify.  The full record indeed gives b⁻ ≤ a_c; a rerun at 0.9×
    the advised amplitude certifies; at |v| ≤ 0.01 the rule never says useless."""
    live, bounds = standard_run(3e-2)
    rule = useless_rule(live, bounds[0], certify_level=0.3, reject_level=0.3)
    assert rule is not None and rule.stop and rule.rule == "useless"
    full = bounds[-1].estimate
    assert full is not None and full.bound.b_lower <= 0.3 and full.bound.b_upper >= 0.3
    m = re.search(r"a noise amplitude under ([0-9.e-]+) \(now 0\.03\)", rule.reason)
    assert m is not None, rule.reason
    advised = float(m.group(1))
    assert 0.01 < advised < 0.03
    _, quieter = standard_run(0.9 * advised)
    assert quieter[-1].estimate is not None and quieter[-1].estimate.bound.b_lower > 0.3
    assert useless_rule(live, bounds[-1], certify_level=0.3, reject_level=0.3) is None  # over
    ok, ok_bounds = standard_run(1e-2)
    assert all(useless_rule(ok, b, certify_level=0.3, reject_level=0.3) is None for b in ok_bounds)


def test_useless_says_when_no_noise_level_would_certify() -> None:
    """Priors from the slower true loop (ρ̃ ≈ 0.975): the transient and interpolation terms
    alone keep b⁻ ≈ 0.01, so no quieter rig helps; and a level over the estimate's own
    margin (a_c = 0.9 > b ≈ 0.84) cannot be reached by any test of this loop."""
    live, bounds = standard_run(1e-4, priors_loop=true_loop(P, PARK_C, 1.0))
    rule = useless_rule(live, bounds[0], certify_level=0.3, reject_level=0.3)
    assert rule is not None and "even without noise" in rule.reason
    assert bounds[-1].estimate is not None and bounds[-1].estimate.bound.b_lower <= 0.3
    good, good_bounds = standard_run(1e-4)
    over = useless_rule(good, good_bounds[0], certify_level=0.9, reject_level=0.5)
    assert over is not None and "no test of this loop" in over.reason
    # with a_r = 0.9 the same test may reject (predicted b⁺ ≈ 0.87 < 0.9): not useless
    assert useless_rule(good, good_bounds[0], certify_level=0.9, reject_level=0.9) is None
    assert b_margin(P, PARK_C).b < 0.9


def test_a_stable_loop_s_multisine_envelope_never_looks_like_growth() -> None:
    """Every stable loop of Park's set on the standard design (N = 256, two periods): the
    phase-aligned ratio stays under the growth limit and the first-period ratio under its
    own, at every sample count a lab could stop at (quarters of a part period reach 2.4×
    here, which is why the live rule is phase-aligned)."""
    import json
    import warnings

    from ccert.schemas.documents import parse_campaign
    from ccert.workers.live_test import (
        EARLY_GROWTH_RATIO,
        first_period_growth,
        periodic_growth,
    )
    from ccert.workers.margin_from_data import GROWTH_RATIO

    camp = parse_campaign(json.loads((EX / "park_siso_campaign.json").read_text()), "c")
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=2, n_pre=256)
    worst_periodic = worst_early = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pole-zero cancellations of the static gains
        loops = [e.system.to_state_space() for e in camp.controller_set().controllers]
    stable = [C for C in loops if b_margin(P, C).stable]
    assert len(stable) > 40
    for C in stable:
        rec = simulate(P, C, d, rng=np.random.default_rng(1), noise=1e-4, noise_kind="uniform")
        for z in rec.measured:
            for n in range(8, z.shape[0] + 1, 8):
                worst_periodic = max(worst_periodic, periodic_growth(z[:n], 256))
                worst_early = max(worst_early, first_period_growth(z[:n], 256))
    assert worst_periodic < GROWTH_RATIO and worst_early < EARLY_GROWTH_RATIO
    assert worst_early > 1.5  # the envelope is uneven: a quarter-based rule would misfire


def test_record_cut_keeps_the_latest_whole_periods_of_enough_experiments() -> None:
    d = standard_design(dt=1.0, n_inputs=4, n_period=8, periods=3, n_pre=8)  # E = 4, K·N = 24
    # every experiment needed (Park (4.18)): periods of the last experiment only
    assert record_cut(d, 4, 0) == (0, 0)
    assert record_cut(d, 4, 3 * 24 + 7) == (0, 0)
    assert record_cut(d, 4, 3 * 24 + 8) == (4, 1)
    assert record_cut(d, 4, 4 * 24) == (4, 3)
    assert record_cut(d, 4, 10**6) == (4, 3)
    # through the controller, m = 2: from experiment 2's first period on
    assert record_cut(d, 2, 24 + 7) == (0, 0)
    assert record_cut(d, 2, 24 + 8) == (2, 1)
    assert record_cut(d, 2, 2 * 24 + 5) == (2, 3)  # experiment 3 has no whole period yet
    assert record_cut(d, 2, 2 * 24 + 17) == (3, 2)
    for e, k in ((2, 1), (3, 2), (4, 3)):
        assert record_cut(d, 2, cut_end(d, e, k)) == (e, k)


def test_through_the_controller_bounds_come_from_experiment_m_on() -> None:
    """Park's SISO loop (m = 1 of p + m = 2 inputs): estimated through C, the first period of
    experiment 1 already bounds b(P, C) about as well as the whole record; every cut's
    bound equals the batch path's on the record of the first e experiments cut at k
    periods, and holds."""
    C = park_controller(0.2, 0.2)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=4, n_pre=512)
    rec = simulate(P, C, d, rng=np.random.default_rng(2), noise=1e-4, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0, noise_amplitude=1e-4
    )
    Cb = freqresp(C, d.omega(np.asarray(d.bins[0])))
    live = LiveTest(d, n_outputs=1, priors=pr, controller_bins=Cb)
    assert live.needed == 1
    got = feed(live, rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2), 37)
    assert [(b.experiments, b.periods) for b in got] == [
        (e, k) for e in (1, 2) for k in (1, 2, 3, 4)
    ]
    b_true = b_margin(P, C).b
    for b in got:
        e, k = b.experiments, b.periods
        assert b.end == cut_end(d, e, k)
        ref = estimate_margin(
            rec.injected[:e, : k * 128],
            rec.measured[:e, : k * 128],
            live.cut_design(e, k),
            n_outputs=1,
            priors=live.priors_for(k, e),
            kappa=False,
            controller_bins=Cb,
        )
        assert b.estimate is not None and b.estimate.etfe.through_controller == (e == 1)
        assert b.estimate.bound.b_lower == ref.bound.b_lower
        assert b.estimate.bound.b_lower <= b_true <= b.estimate.bound.b_upper
    first, whole = (b.estimate.bound.b_lower for b in (got[0], got[-1]) if b.estimate)
    assert first >= 0.99 * whole  # 1 of 8 periods (here the interpolation term dominates)
    assert "of 1 experiments" in got[0].where() and got[-1].where() == "4 periods"


def test_a_controller_whose_first_experiments_cannot_separate_the_inputs_is_refused() -> None:
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=1, n_pre=128)
    nb = len(d.bins[0])
    with pytest.raises(ValueError, match=r"\(bins, m, p\)"):
        LiveTest(d, n_outputs=1, priors=None, controller_bins=np.zeros((nb, 2, 1)))
    # Q's first column is [1, 1]: C = −1 cancels the injection, v = C·r + d = 0
    with pytest.raises(ValueError, match="do not separate"):
        LiveTest(d, n_outputs=1, priors=None, controller_bins=-np.ones((nb, 1, 1)))


def test_the_statistical_bound_of_a_cut_estimates_v_bar_from_the_data_at_the_look_level() -> None:
    """A standard design (4 looks: the periods of its second experiment): each look is at
    1 − 0.05/4 (Bonferroni over the looks); the statistical bound of a one-period cut is
    None (no noise-only bins), of a longer cut the batch estimate with V̄ from the data,
    tighter than the amplitude prior's deterministic bound and still bracketing b."""
    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=4, n_pre=256)
    rec = simulate(P, C, d, rng=np.random.default_rng(4), noise=0.02, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0, noise_amplitude=0.02
    )
    live = LiveTest(d, n_outputs=1, priors=pr)
    got = feed(live, rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2), 64)
    assert len(live.cuts) == 4 and live.look_confidence(0.95) == pytest.approx(1 - 0.05 / 4)
    c = live.look_confidence(0.95)
    assert live.statistical_bound(got[0], c) is None
    b_true = b_margin(P, C).b
    for b in got[1:]:
        st = live.statistical_bound(b, c)
        assert st is not None and st.bound.kind == "statistical" and st.bound.confidence == c
        k = b.periods
        ref = estimate_margin(
            rec.injected[:, : k * 256],
            rec.measured[:, : k * 256],
            replace(d, periods=k),
            n_outputs=1,
            priors=replace(pr, noise_bound=None, noise_amplitude=None),
            confidence=c,
            kappa=False,
        )
        assert (st.bound.b_lower, st.bound.b_upper) == (ref.bound.b_lower, ref.bound.b_upper)
        det = b.estimate.bound  # type: ignore[union-attr]
        assert st.bound.b_lower > det.b_lower and st.bound.b_upper <= det.b_upper
        assert st.bound.b_lower <= b_true <= st.bound.b_upper


def test_a_stream_whose_v_bar_comes_from_the_data_has_statistical_bounds_at_the_look_level() -> (
    None
):
    """Priors without a noise bound and ``confidence`` 0.95: every cut's bound is the
    statistical bound of that cut at 1 − 0.05/L (the same numbers as
    :meth:`LiveTest.statistical_bound` of a stream with a noise prior), none at one period
    (no noise-only bins, the reason says so).  A confidence without such priors, or such
    priors without a confidence, is refused."""
    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=3, n_pre=256)
    rec = simulate(P, C, d, rng=np.random.default_rng(5), noise=0.02, noise_kind="uniform")
    pr = priors_from_model(
        true_loop(P, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0, noise_amplitude=0.02
    )
    from_data = replace(pr, noise_bound=None, noise_amplitude=None)
    w, z = rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2)
    own = LiveTest(d, n_outputs=1, priors=from_data, confidence=0.95)
    ref = LiveTest(d, n_outputs=1, priors=pr)
    got, det = feed(own, w, z, 96), feed(ref, w, z, 96)
    c = own.look_confidence()
    assert c == ref.look_confidence(0.95) == pytest.approx(1 - 0.05 / 3)
    assert got[0].estimate is None and "null bins" in str(got[0].error)
    for b, b_ref in zip(got[1:], det[1:], strict=True):
        st = ref.statistical_bound(b_ref, c)
        assert b.estimate is not None and st is not None
        assert (b.estimate.bound.kind, b.estimate.bound.confidence) == ("statistical", c)
        assert (b.estimate.bound.b_lower, b.estimate.bound.b_upper) == (
            st.bound.b_lower,
            st.bound.b_upper,
        )
    with pytest.raises(ValueError, match="confidence"):
        LiveTest(d, n_outputs=1, priors=pr, confidence=0.95)
    with pytest.raises(ValueError, match="confidence"):
        LiveTest(d, n_outputs=1, priors=from_data)
    with pytest.raises(ValueError, match="deterministic"):
        ref.look_confidence()


def test_where_statistical_bounds_are_allowed_useless_needs_the_statistical_prediction_too() -> (
    None
):
    """|v| ≤ 0.06 on Park's standard design (N = 128, K = 4) at a_c = 0.2: the deterministic
    prediction says useless, the statistical one (the cut's V̄ from the data with the full
    length's error terms) says a whole record certifies, so with statistical bounds allowed
    the test goes on, and the statistical bound of the whole record does certify.  At
    |v| ≤ 0.5 both predictions settle nothing: useless either way.  Before a cut has a
    statistical bound (one period, no null bins) nothing is called useless."""
    from ccert.workers.live_test import predict_full_length_statistical

    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=4, n_pre=128)
    model = load_system(EX / "park_siso_plant_model.json")
    outcomes = {}
    for v in (0.06, 0.5):
        rec = simulate(P, C, d, rng=np.random.default_rng(5), noise=v, noise_kind="uniform")
        pr = priors_from_model(
            true_loop(model, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0, noise_amplitude=v
        )
        live = LiveTest(d, n_outputs=1, priors=pr)
        got = feed(live, rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2), 64)
        c = live.look_confidence(0.95)
        kw = {"certify_level": 0.2, "reject_level": 0.0}
        first, second = got[0], got[1]
        assert useless_rule(live, first, **kw) is not None  # deterministic: useless at once
        assert useless_rule(live, first, **kw, statistical_confidence=c) is None
        det = useless_rule(live, second, **kw)
        stat = useless_rule(live, second, **kw, statistical_confidence=c)
        pred = predict_full_length_statistical(live, second, c)
        assert det is not None and pred is not None
        outcomes[v] = (stat is None, pred.b_lower, live.statistical_bound(got[-1], c))
    goes_on, b_pred, whole = outcomes[0.06]
    assert goes_on and b_pred > 0.2
    assert whole is not None and whole.bound.b_lower > 0.2  # and it does certify
    goes_on, b_pred, _ = outcomes[0.5]
    assert not goes_on and b_pred <= 0.2


def test_a_stream_whose_v_bar_comes_from_the_data_is_useless_on_its_own_prediction() -> None:
    """The records above with priors whose V̄ comes from the data (confidence 0.95): no
    bound (so nothing to predict) at one period; from the second cut the whole record is
    predicted with that cut's V̄ — at |v| ≤ 0.06 it certifies (the test goes on, and the
    whole record's bound does certify), at |v| ≤ 0.5 it settles nothing: useless, with
    the V̄ that would certify.  The prediction equals the statistical one of the same cut
    on a stream with a noise prior."""
    from ccert.workers.live_test import predict_full_length, predict_full_length_statistical

    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=128, periods=4, n_pre=128)
    model = load_system(EX / "park_siso_plant_model.json")
    kw = {"certify_level": 0.2, "reject_level": 0.0}
    for v, useless in ((0.06, False), (0.5, True)):
        rec = simulate(P, C, d, rng=np.random.default_rng(5), noise=v, noise_kind="uniform")
        pr = priors_from_model(
            true_loop(model, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0, noise_amplitude=v
        )
        from_data = replace(pr, noise_bound=None, noise_amplitude=None)
        w, z = rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2)
        live = LiveTest(d, n_outputs=1, priors=from_data, confidence=0.95)
        ref = LiveTest(d, n_outputs=1, priors=pr)
        got, det = feed(live, w, z, 64), feed(ref, w, z, 64)
        assert got[0].estimate is None and useless_rule(live, got[0], **kw) is None
        pred = predict_full_length(live, got[1])
        twin = predict_full_length_statistical(ref, det[1], live.look_confidence())
        assert pred is not None and twin is not None
        assert (pred.b_lower, pred.b_upper) == pytest.approx((twin.b_lower, twin.b_upper))
        rule = useless_rule(live, got[1], **kw)
        assert (rule is not None) == useless, (v, pred)
        if rule is not None:
            assert rule.rule == "useless" and "V̄" in rule.reason and "smaller" in rule.reason
        else:
            whole = got[-1].estimate
            assert whole is not None and whole.bound.b_lower > 0.2


@pytest.mark.slow
@pytest.mark.parametrize("color", [0.0, 0.8])
def test_a_statistical_stream_s_looks_all_hold_at_the_stated_rate(color: float) -> None:
    """The claim behind a statistical stop: with V̄ from the data at 1 − 0.05/L at each of
    the stream's L looks, *every* look's V̄ bounds the noise its cut realized in ≥ 95 % of
    streams (± 3σ of sampling error), so whichever look a stop picks, its fact holds at
    0.95 (Bonferroni over the looks).  Park's loop, standard design (L = 4 looks), white
    and AR(1) 0.8 noise, 200 seeded streams each."""
    from ccert.service.rig_lab import realized_noise_bound

    C = park_controller(-0.125, 0.5)
    d = standard_design(dt=1.0, n_inputs=2, n_period=256, periods=4, n_pre=256)
    pr = priors_from_model(true_loop(P, C, 1.0), safety=3.0, u_max=1.0, u_bar=0.0)
    from_data = replace(pr, noise_bound=None, noise_amplitude=None)
    n, confidence, failed = 200, 0.95, 0
    for seed in range(n):
        rec = simulate(P, C, d, rng=np.random.default_rng(seed), noise=0.02, noise_color=color)
        live = LiveTest(d, n_outputs=1, priors=from_data, confidence=confidence)
        assert len(live.cuts) == 4
        bounds = feed(live, rec.injected.reshape(-1, 2), rec.measured.reshape(-1, 2), 256)
        any_miss = False
        for b in bounds:
            if b.estimate is None:  # one period of the last experiment: no noise-only bins
                continue
            V = float(b.estimate.bound.details["noise_bound"])
            k = b.periods
            realized = realized_noise_bound(rec.noise[:, : k * 256], live.cut_design(2, k))
            any_miss |= realized > V
        failed += any_miss
    assert failed <= n * (1 - confidence) + 3 * math.sqrt(n * confidence * (1 - confidence)), failed
