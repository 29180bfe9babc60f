"""Re-planning from measured states (ROS-free, sooc_ros/replanning.py): the warm start of a
shifted horizon is a KKT point of the shifted problem when nothing was disturbed, and re-planning
shrinks the Monte Carlo end-point spread below the open-loop plan's."""
from __future__ import annotations

import time

import numpy as np
import pytest

from sooc_ros.models import arm6
from sooc_ros.models.tasks import load_arm
from sooc_ros.replanning import ShrinkingHorizon, applicable, closed_loop, compare

ARM = load_arm("arm6.yaml")


def _ctrl(q_var=0.0, N=30):
    task = arm6.ReachingTask(q_var=q_var, N=N, T=0.6)
    m0 = np.concatenate([ARM.inverse_kinematics(task.start_hand), [0.0, 0.0]])
    return ShrinkingHorizon.for_model(arm6.MODEL, task, ARM), m0


def test_undisturbed_replan_keeps_the_plan():
    """From the predicted state itself (no noise, P0 = 0 as planned) the re-plan of the remaining
    horizon is the rest of the plan (Bellman), found by Newton from the shifted warm start."""
    ctrl, m0 = _ctrl(q_var=0.0)
    plan = ctrl.plan(m0)
    k = 10
    new = ctrl.replan(plan.mean[k], plan, k)
    assert new.success and new.meta["method"] == "newton" and new.iterations <= 3
    assert np.allclose(new.u, plan.u[k:], atol=1e-6)
    assert np.allclose(new.mean, plan.mean[k:], atol=1e-8)


def test_replanning_shrinks_the_end_point_spread():
    ctrl, m0 = _ctrl(q_var=0.0)
    plan = ctrl.plan(m0)
    res = closed_loop(ctrl, plan, trials=30, every=3, seed=7)
    cmp = compare(ctrl, plan, res)
    o, r = cmp["open_loop"], cmp["replanned"]
    assert res.failures == 0 and cmp["replan"]["replans"] == 30 * 9
    # the same noise: re-planning from the true state leaves a fraction of the open-loop spread
    assert np.all(np.asarray(r["endpoint_std_mc_m"]) < 0.25 * np.asarray(o["endpoint_std_mc_m"]))
    assert r["hit_rate"] >= o["hit_rate"] and r["endpoint_mean_error_m"] < 1e-3
    # the open-loop Monte Carlo matches its own prediction (50 % band at 30 trials)
    assert np.allclose(o["endpoint_std_mc_m"], o["endpoint_std_pred_m"], rtol=0.5)


def test_replanning_against_a_deadline():
    """With a re-plan deadline (time_limit) every re-plan still applies: converged, an iterate
    close to a solution at the deadline (inside the bounds: Newton's within its active-set check
    residuals, the interior-point one with max |c| <= DEADLINE_PRIMAL), or a converged plan late;
    and re-planning still shrinks the spread."""
    from sooc_ros.core.methods import DEADLINE_PRIMAL
    from sooc_ros.replanning import applicable

    ctrl, m0 = _ctrl(q_var=1e4)
    ctrl.time_limit = 0.003  # short: re-plans stop at it (25 of 72 here), or go on to convergence late
    plan = ctrl.plan(m0)
    seen = []
    replan = ctrl.replan

    def record(x, previous, elapsed, P0=None):
        new = replan(x, previous, elapsed, P0=P0)
        seen.append(new)
        return new
    ctrl.replan = record
    res = closed_loop(ctrl, plan, trials=8, every=3, seed=3)
    assert res.failures == 0 and all(applicable(p) for p in seen)
    early = [p for p in seen if not p.success]
    late = [p for p in seen if p.meta.get("past_deadline")]
    assert res.deadline_iterates == len(early) and len(early) + len(late) >= 1
    for p in early:
        assert p.meta["deadline_iterate"] and p.status == "Maximum_WallTime_Exceeded"
        assert np.all(p.u >= ctrl.task.u_min - 1e-12) and np.all(p.u <= ctrl.task.u_max + 1e-12)
        if p.meta["method"] == "newton":
            assert p.meta["replan"]["primal_inf"] <= 1e-4
        else:
            assert p.meta["method"] == "riccati_ipm_warm" and p.meta["ipm"]["primal_inf"] <= DEADLINE_PRIMAL
    assert all(p.success for p in late)
    cmp = compare(ctrl, plan, res)
    assert np.all(np.asarray(cmp["replanned"]["endpoint_std_mc_m"]) < np.asarray(cmp["open_loop"]["endpoint_std_mc_m"]))


def test_a_replan_that_cannot_converge_gives_up():
    """From the start posture with two intervals (20 ms) left the target cannot be reached: with
    give_up the re-plan returns a failed plan (not applicable: the trial keeps its commands) by
    the limit instead of running every fallback (Ipopt then proves infeasibility, ~200 ms); a
    solvable re-plan under the same limit still converges."""
    from sooc_ros.replanning import applicable

    ctrl, m0 = _ctrl(q_var=0.0)
    ctrl.give_up = 0.05
    ctrl.soft_terminal = 0  # the hard terminal constraint in every re-plan
    plan = ctrl.plan(m0)
    N = plan.N
    ctrl.solver(2)  # the 2-interval NLP assembled before the clock runs
    new = ctrl.replan(m0, plan, N - 2)
    assert not new.success and not applicable(new) and new.status.startswith("gave up after")
    # the limit is checked between iterations and methods: one of each may overrun it
    assert new.meta["gave_up_s"] <= ctrl.give_up + 0.1
    ok = ctrl.replan(plan.mean[10], plan, 10)
    assert ok.success and np.allclose(ok.u, plan.u[10:], atol=1e-6)


def test_the_last_replans_soften_the_terminal_constraint_and_none_fails():
    """soft_terminal (default 4): re-plans with that few intervals left plan with the target as a
    penalty. From the start posture with two intervals left (unreachable: the hard re-plan fails,
    above) the re-plan converges, and its plan's residual (hand - target, joint velocities, by
    the planner's own moment dynamics: ctrl.predict) is smaller than that of the commands the
    trial would keep. In a loop from noisy
    measurements (the delay study's failures) no re-plan fails, where the hard ones do."""
    from sooc_ros.core.problem import PENALTY

    ctrl, m0 = _ctrl(q_var=0.0)
    plan = ctrl.plan(m0)
    N = plan.N
    assert PENALTY in ctrl.solver(2).problem.cost_terms("terminal")
    assert PENALTY not in ctrl.solver(5).problem.cost_terms("terminal")
    new = ctrl.replan(m0, plan, N - 2)
    assert new.success and applicable(new)

    def residual(u):  # the target constraint's: hand - target, joint velocities
        x, P = m0, np.zeros((4, 4))
        for uk in u:
            x, P = ctrl.predict(x, uk, P)
        return np.concatenate([np.array(ARM.hand(x[:2])).ravel() - ctrl.task.target_hand, x[2:4]])
    assert np.allclose(new.mean[0], m0)
    np.testing.assert_allclose(residual(new.u)[:2], np.array(ARM.hand(new.mean[-1, :2])).ravel() - ctrl.task.target_hand,
                               rtol=1e-6)
    # the penalty's optimum beats the commands the trial would keep (1e8 times the residual
    # against an effort of at most 6 muscles x 2 intervals)
    assert np.linalg.norm(residual(new.u)) < np.linalg.norm(residual(plan.u[N - 2:])) - 1e-3

    noise = 0.01 ** 2 * np.eye(4)
    counts = []
    # the hard re-plans that cannot converge are cut off at 50 ms (a slower machine only fails
    # more of them); the soft ones have no wall-clock limit, so that none fails for want of time
    # on a loaded machine
    for soft, give_up in ((0, 0.05), (4, None)):
        c = ShrinkingHorizon.for_model(arm6.MODEL, ctrl.task, ARM, measurement_cov=noise, give_up=give_up,
                                       soft_terminal=soft)
        res = closed_loop(c, plan, trials=6, every=2, seed=5, measurement_noise=noise)
        counts.append(res.failures)
    assert counts[0] > 0 and counts[1] == 0


def test_lookahead_replans_from_the_predicted_state():
    """TrialReplanner(lookahead=1): the reply is the control the trial applies now, then the
    re-plan from the state predicted one interval on; the prediction's mean is the noise-free
    plant's (Euler-Maruyama with zero noise, an independent integration) and, from the plan's
    own state and covariance, the plan's next node (Bellman: the re-plan is the rest of the plan)."""
    from sooc_ros.core.montecarlo import Stepper
    from sooc_ros.replanning import TrialReplanner

    ctrl, m0 = _ctrl(q_var=0.0)
    plan = ctrl.plan(m0)
    k = 10
    # the moment dynamics' mean from a point state is the deterministic plant's (to the step error)
    m1, P1 = ctrl.predict(plan.mean[k], plan.u[k], np.zeros((4, 4)))
    em = Stepper(ctrl.system)
    steps = 2000
    x, _ = em.interval(plan.mean[k][None, :], plan.u[k], k * ctrl.h, ctrl.h / steps,
                       np.zeros((1, steps, ctrl.system.k)))
    assert np.allclose(m1, x[0], rtol=0, atol=2e-5 * (1 + np.abs(x[0])).max())
    assert np.allclose(P1, P1.T) and np.linalg.eigvalsh(P1).min() >= -1e-15 and np.trace(P1) > 0
    # from the plan's own moments the prediction is the plan's next node
    mk, Pk = ctrl.predict(plan.mean[k], plan.u[k], plan.cov[k])
    assert np.allclose(mk, plan.mean[k + 1], atol=1e-7) and np.allclose(Pk, plan.cov[k + 1], atol=1e-9)
    tr = TrialReplanner(ctrl, lookahead=1)
    tr.add_plan(0, plan)
    ctrl.measurement_cov = plan.cov[k]
    new = tr.replan(0, "trial_0", k, plan.mean[k])
    assert new.success and new.meta["start_node"] == k + 1
    assert np.allclose(new.meta["bridge_u"], plan.u[k:k + 1])
    assert np.allclose(new.u, plan.u[k + 1:], atol=1e-6)


def _perturbed_states(plan, nodes, seed, scale):
    """States near the plan's mean at those nodes: the plan's own spread times scale (a trial's
    measured state under q_var 1e4 is about one standard deviation off)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in nodes:
        sd = np.sqrt(np.clip(np.diag(plan.cov[k]), 0, None)) + 1e-3
        out.append((k, plan.mean[k] + scale * sd * rng.standard_normal(sd.size)))
    return out


def test_first_replans_warm_start_from_the_reference():
    """TrialReplanner: a trial's first re-plan asks for the reference re-plan at its node (the
    published plan re-planned from its own mean with the measurement's covariance); prepare()
    makes it once; later trials' first re-plans warm-start from it and reach the same optimum as
    from the published plan, in fewer Newton steps (q_var 1e4: the re-plans co-contract less than
    the plan). An evicted plan takes its references with it."""
    from sooc_ros.replanning import TrialReplanner

    ctrl, m0 = _ctrl(q_var=1e4)
    plan = ctrl.plan(m0, P0=np.diag([1e-4, 1e-4, 0.0, 0.0]))
    tr = TrialReplanner(ctrl, lookahead=1, keep=2)
    tr.add_plan(0, plan)
    k = 2
    (_, x0), (_, x1) = _perturbed_states(plan, [k, k], seed=5, scale=1.0)
    first = tr.replan(0, "trial_0", k, x0)
    assert first.success and first.meta["warm_start"] == "published"
    assert tr.prepare() and tr._references[(0, k)] is not None
    tr.prepare()  # (trial_0's next re-plan predicted: test_the_next_replan_warm_starts_from_its_prediction)
    assert not tr.prepare()
    cold = TrialReplanner(ctrl, lookahead=1)
    cold.add_plan(0, plan)
    a, b = tr.replan(0, "trial_1", k, x1), cold.replan(0, "trial_1", k, x1)
    assert a.meta["warm_start"] == "reference" and b.meta["warm_start"] == "published"
    assert a.success and b.success and a.meta["start_node"] == b.meta["start_node"] == k + 1
    assert np.allclose(a.u, b.u, atol=1e-6) and abs(a.cost - b.cost) <= 1e-9 * abs(b.cost)
    assert a.iterations < b.iterations
    # the trial's next re-plan warm-starts from its own first one (nothing predicted meanwhile)
    assert tr.replan(0, "trial_1", k + 2, plan.mean[k + 2]).meta["warm_start"] == "trial"
    # a new plan's reference at the node where its trials' first re-plans came is made at once
    tr.add_plan(1, plan)
    assert tr.first_node == k and tr.prepare() and (1, k) in tr._references
    assert tr.first_warm_start(1, k) is not None
    tr.add_plan(2, plan)  # keep=2: plan 0 and its reference go
    assert all(key[0] != 0 for key in tr._references)


def test_the_next_replan_warm_starts_from_its_prediction():
    """TrialReplanner.prepare, between re-plans: the trial's next measured state (as far on as
    this one from the one before) re-planned in advance from its newest re-plan's own mean. The
    re-plan of the measured state then starts from that prediction and reaches the optimum it
    reaches from the trial's re-plan (hold nothing: Newton converges to one KKT point here), in
    fewer Newton steps; a prediction past its time budget is not made, and one made for another
    node or from an older re-plan of the trial is not used."""
    from sooc_ros.replanning import TrialReplanner

    ctrl, m0 = _ctrl(q_var=1e4)
    plan = ctrl.plan(m0, P0=np.diag([1e-4, 1e-4, 0.0, 0.0]))
    states = _perturbed_states(plan, [2, 4, 6, 8], seed=6, scale=1.0)
    fast, plain = TrialReplanner(ctrl, lookahead=1, predict=True), TrialReplanner(ctrl, lookahead=1)
    for tr in (fast, plain):
        tr.add_plan(0, plan)
    steps = {"fast": 0, "plain": 0}
    for k, x in states:
        a, b = fast.replan(0, "trial_0", k, x), plain.replan(0, "trial_0", k, x)
        assert a.success and b.success and a.meta["start_node"] == b.meta["start_node"] == k + 1
        assert a.meta["warm_start"] == ("predicted" if k > 2 else "published") and b.meta["warm_start"] != "predicted"
        assert np.allclose(a.u, b.u, atol=1e-5) and abs(a.cost - b.cost) <= 1e-8 * abs(b.cost)
        if k > 2:
            steps["fast"] += a.iterations
            steps["plain"] += b.iterations
        while fast.prepare():  # the reference, then the prediction for node k + 2
            pass
        assert fast._next is not None and fast._next[2] == k + 3
    assert steps["fast"] < steps["plain"]
    # no time left before the next state is due: nothing is predicted
    late = TrialReplanner(ctrl, lookahead=1, predict=True)
    late.add_plan(0, plan)
    late.replan(0, "trial_0", 2, states[0][1], measured_at=time.monotonic() - 1.0)
    assert late.prepare() and (0, 2) in late._references  # a reference has no time budget
    assert not late.prepare() and late._next is None
    # predict=False (TrialReplanner's default; the planner's replan_predict false): references only
    off = TrialReplanner(ctrl, lookahead=1)
    off.add_plan(0, plan)
    off.replan(0, "trial_0", 2, states[0][1])
    assert off.prepare() and not off.prepare() and off._next is None
    assert off.replan(0, "trial_0", 4, states[1][1]).meta["warm_start"] == "trial"
    # a prediction for another node is not used
    fast._next = (fast._next[0], fast._next[1], 99, fast._next[3])
    assert fast.replan(0, "trial_0", 10, plan.mean[10]).meta["warm_start"] == "trial"


def test_a_prediction_stops_at_an_interrupt_and_its_iterate_is_a_warm_start():
    """ShrinkingHorizon.newton_iterate: Newton alone, stopped between steps when interrupt says
    so (a measured state has come): one step before convergence its iterate comes back (not
    converged, a deadline iterate) and a re-plan warm-started from it reaches the converged
    optimum in fewer steps than from the trial's plan; stopped after the first step it is the
    iterate or nothing, never another method's plan."""
    ctrl, m0 = _ctrl(q_var=1e4)
    plan = ctrl.plan(m0, P0=np.diag([1e-4, 1e-4, 0.0, 0.0]))
    (k, x), = _perturbed_states(plan, [4], seed=8, scale=1.0)
    full = ctrl.newton_iterate(x, plan, k)
    ref = ctrl.replan(x, plan, k)
    assert full.success and full.meta["method"] == "newton" and full.iterations >= 3
    assert np.allclose(full.u, ref.u, atol=1e-6)

    def after(n):
        calls = []

        def interrupt():
            calls.append(1)
            return len(calls) >= n
        return interrupt, calls

    stop, calls = after(full.iterations - 1)
    part = ctrl.newton_iterate(x, plan, k, interrupt=stop)
    assert len(calls) == full.iterations - 1
    assert part is not None and not part.success and part.meta["deadline_iterate"]
    assert part.iterations == full.iterations - 1
    from_part = ctrl.replan(x, part, 0)
    assert from_part.success and np.allclose(from_part.u, ref.u, atol=1e-6)
    assert from_part.iterations < ref.iterations
    stop, calls = after(1)
    early = ctrl.newton_iterate(x, plan, k, interrupt=stop)
    assert len(calls) == 1
    assert early is None or (early.meta["method"] == "newton" and early.iterations == 1)


def test_predictions_yield_to_interrupts_and_are_made_only_where_they_save_steps():
    """TrialReplanner.prepare(interrupt): the prediction stops when interrupt says a state has
    come; an interrupted (unconverged) prediction keeps predictions on for the trial. A trial
    whose re-plan from its own plan took at most PREDICT_ABOVE Newton steps gets none (q_var 0:
    a prediction saves nothing there), one that took more gets one."""
    from sooc_ros.replanning import TrialReplanner

    ctrl, m0 = _ctrl(q_var=1e4)
    plan = ctrl.plan(m0, P0=np.diag([1e-4, 1e-4, 0.0, 0.0]))
    states = _perturbed_states(plan, [2, 4], seed=6, scale=1.0)
    tr = TrialReplanner(ctrl, lookahead=1, predict=True)
    tr.add_plan(0, plan)
    tr.replan(0, "trial_0", *states[0])
    assert tr.prepare()  # the reference at node 2
    calls = []
    assert tr.prepare(interrupt=lambda: calls.append(1) or True)
    assert len(calls) == 1  # stopped after its first step
    assert tr._steps[(0, "trial_0")] > tr.PREDICT_ABOVE
    # q_var 0, unperturbed: a re-plan from the trial's plan takes 1 step, nothing is predicted
    ctrl0, m00 = _ctrl(q_var=0.0)
    plan0 = ctrl0.plan(m00)
    easy = TrialReplanner(ctrl0, lookahead=1, predict=True)
    easy.add_plan(0, plan0)
    easy.replan(0, "trial_0", 2, plan0.mean[2])
    assert easy.prepare() and easy.prepare()  # the reference; the prediction for node 4 (1 step)
    assert easy._steps[(0, "trial_0")] <= easy.PREDICT_ABOVE
    assert easy.replan(0, "trial_0", 4, plan0.mean[4]).meta["warm_start"] == "predicted"
    assert not easy.prepare() and easy._next is None
    easy_r = easy.replan(0, "trial_0", 6, plan0.mean[6])
    assert easy_r.meta["warm_start"] == "trial" and easy_r.iterations <= easy.PREDICT_ABOVE
    assert not easy.prepare()
    # a state three standard deviations off takes more steps: the next re-plan is predicted
    (k, x), = _perturbed_states(plan0, [8], seed=9, scale=3.0)
    hard = easy.replan(0, "trial_0", k, x)
    assert hard.meta["warm_start"] == "trial" and hard.iterations > easy.PREDICT_ABOVE
    assert easy.prepare() and easy._next is not None and easy._next[2] == k + 3


def _antagonist_spec(N: int = 40):
    """The example plug-in's task (examples/sooc_antagonist) without installing it."""
    import sys
    from pathlib import Path

    from sooc_ros.models.base import get_model
    from sooc_ros.models.tasks import load_yaml, task_spec

    root = Path(__file__).resolve().parents[1] / "examples" / "sooc_antagonist"
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    path = root / "sooc_antagonist" / "antagonist.yaml"
    cfg = dict(load_yaml(path), model="sooc_antagonist:MODEL")
    return task_spec(get_model("sooc_antagonist:MODEL"), cfg, path, {"N": N})


def test_any_model_replans_the_antagonist_and_shrinks_its_spread():
    """ShrinkingHorizon.for_model on the example plug-in (bounded activations, terminal
    equalities), ROS-free: re-planned from the true state every 2 intervals, the final joint
    angle's Monte Carlo variance is below the open loop's under the same noise by more than the
    F test's 1 % level (20 trials each: ratio < 0.34)."""
    from sooc_ros.replanning import ShrinkingHorizon, closed_loop

    spec = _antagonist_spec()
    ctrl = ShrinkingHorizon.for_model(spec.model_def, spec.task, spec.context, spec.problem.propagation,
                                      options={**spec.solver, "ipopt": {"nlp_scaling_method": "none"}},
                                      give_up=0.05)
    plan = ctrl.plan(spec.problem.m0, spec.problem.P0)
    assert plan.success
    res = closed_loop(ctrl, plan, trials=20, every=2, seed=0)
    cmp = compare(ctrl, plan, res)
    assert cmp["states"] == ["q", "q_dot"]
    o, r = cmp["open_loop"]["final_std_mc"][0], cmp["replanned"]["final_std_mc"][0]
    assert (r / o) ** 2 < 0.34, (o, r)
    assert cmp["replan"]["methods"].get("newton", 0) > cmp["replan"]["replans"] / 2
    # the open loop's prediction holds (linear SDE: exact moments), within 3 standard errors of a std
    pred = cmp["open_loop"]["final_std_pred"][0]
    assert abs(o - pred) < 3 * pred / np.sqrt(2 * 19)


def test_any_model_replans_stiffness1d_from_the_cli(tmp_path):
    """`sooc replan --task stiffness1d.yaml`: every re-plan converges by Newton and applies. Its
    control is a gain on the state (dx = u x dt + g dW), so under cost 24 the re-planned optimum
    is the open-loop one (the LQG gain of eq. 22 does not depend on the state): the final std is
    the same, a check that re-planning changes nothing it should not."""
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "replan", "--task", "stiffness1d.yaml",
                        "--trials", "6", "--every", "4", "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["model"] == "stiffness1d" and (tmp_path / "replan.png").is_file()
    (rep,) = rep["runs"]  # one run: the task's own q_var
    assert rep["replan"]["failures"] == 0 and set(rep["replan"]["methods"]) == {"newton"}
    assert rep["replan"]["replans"] == 6 * len(range(4, 200 - 2 + 1, 4))
    o, rr = rep["open_loop"]["final_std_mc"][0], rep["replanned"]["final_std_mc"][0]
    assert abs(rr - o) < 1e-3 * o


def test_sooc_replan_filter_without_delays_replans_from_the_estimate(tmp_path):
    """`sooc replan --filter --measurement-std 0.01` (no --delays): the same trials and noise as
    without --filter, each re-plan from the Kalman filter's estimate. With measurement noise as
    large as the process noise the filtered loop ends more precisely than the raw one (the delay
    study's 0 ms row: about a third of the raw spread), and every re-plan applies (--give-up 0:
    a re-plan is not cut off at the planner's wall-clock limit, which a loaded machine misses)."""
    import json
    import subprocess
    import sys

    runs = {}
    for name, extra in (("raw", []), ("filtered", ["--filter"])):
        out = tmp_path / name
        r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "replan", "--trials", "12", "--seed", "4",
                            "--measurement-std", "0.01", "--give-up", "0", "--out", str(out), *extra],
                           capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[name] = json.loads((out / "report.json").read_text())
    assert runs["filtered"]["filtered"] is True and runs["raw"]["filtered"] is False
    (raw,), (filt,) = runs["raw"]["runs"], runs["filtered"]["runs"]
    assert filt["replan"]["give_up_s"] is None and raw["replan"]["give_up_s"] is None
    assert filt["replan"]["failures"] == 0 and filt["replan"]["replans"] == raw["replan"]["replans"]
    # the open loops saw the same noise
    assert filt["open_loop"]["endpoint_std_mc_m"] == raw["open_loop"]["endpoint_std_mc_m"]
    std = {k: np.linalg.norm(v["replanned"]["endpoint_std_mc_m"]) for k, v in (("raw", raw), ("filtered", filt))}
    assert std["filtered"] < 0.6 * std["raw"], std


def test_reply_controls_and_deadline_of():
    """What the planner node publishes for a re-plan comes from the re-planner: the lookahead's
    bridge controls, then the re-plan's, the last repeated; and the limit a deadline iterate
    stopped at (the soft deadline, or the give-up limit once past it)."""
    from types import SimpleNamespace

    from sooc_ros.core import Plan
    from sooc_ros.replanning import TrialReplanner

    u = np.arange(6.0).reshape(3, 2)
    plan = Plan(t=np.arange(4) * 0.01, u=u, mean=np.zeros((4, 2)), cov=np.zeros((4, 2, 2)), cost=0.0,
                cost_terms={}, success=False, status="x", iterations=1, solve_time=0.0,
                meta={"bridge_u": np.full((1, 2), -1.0)})
    rows = TrialReplanner.reply_controls(plan)
    assert rows.shape == (5, 2) and np.all(rows[0] == -1) and np.array_equal(rows[1:4], u) and np.array_equal(rows[4], u[-1])
    rp = TrialReplanner.__new__(TrialReplanner)
    rp.ctrl = SimpleNamespace(time_limit=0.015, give_up=0.05)
    assert rp.deadline_of(plan) == 0.015
    plan.meta["past_deadline"] = True
    assert rp.deadline_of(plan) == 0.05
    rp.ctrl = SimpleNamespace(time_limit=None, give_up=None)
    assert rp.deadline_of(plan) == 0.0


def test_a_delayed_replan_predicts_the_measured_state_through_the_applied_commands():
    """A re-plan at node k measures the state of node k - 5 and its commands take effect at k + 2:
    it predicts from the trial's own state at k - 5 through exactly the commands the trial applies
    on [k - 5, k + 2) (those already applied and those still to come), starts the re-plan at k + 2
    with the predicted mean and covariance, and the trial switches to it there."""
    ctrl, m0 = _ctrl(q_var=0.0)
    plan = ctrl.plan(m0)
    calls, replans = [], []
    predict, replan = ctrl.predict, ctrl.replan

    def spy_predict(x, u, P0=None):
        out = predict(x, u, P0)
        calls.append((np.array(x), np.array(u), out))
        return out

    def spy_replan(x, previous, elapsed, P0=None, give_up=None):
        new = replan(x, previous, elapsed, P0=P0, give_up=give_up)
        replans.append((np.array(x), P0, len(calls), new))
        return new
    ctrl.predict, ctrl.replan = spy_predict, spy_replan
    res = closed_loop(ctrl, plan, trials=1, every=3, seed=1, delay_in=5, delay_out=2)
    assert res.failures == 0 and len(replans) == res.replan_s.size > 0
    done = 0
    for i, (x, P0, upto, new) in enumerate(replans):
        k = 6 + 3 * i  # the first node k >= 5 with k % every == 0
        mine = calls[done:upto]
        done = upto
        assert len(mine) == 7
        np.testing.assert_array_equal(mine[0][0], res.paths_replan[0, k - 5])  # the measured state
        for step, (_, u, _) in enumerate(mine):
            np.testing.assert_array_equal(u, res.u_replan[0, k - 5 + step])
        np.testing.assert_array_equal(x, mine[-1][2][0])
        np.testing.assert_array_equal(P0, mine[-1][2][1])
        np.testing.assert_allclose(res.u_replan[0, k + 2], new.u[0])  # it applies from k + 2


def test_under_feedback_delay_co_contraction_returns_and_replanning_loses_its_edge(tmp_path):
    """The delay study (sooc replan --delays), 40 trials, no measurement noise: at zero delay
    re-planning without the variance cost (b) ends more precisely than the open-loop SOOC plan (a)
    by more than 3 standard errors; at 150 ms its spread has grown by more than 3 standard errors
    and it is no longer more precise than (a) beyond 2 paired s.e., while re-planning with the
    SOOC cost (c) still is; (c) spends more effort at 150 ms than at 0 (co-contraction comes back)
    by more than 3 standard errors. No re-plan fails (the last ones plan with a soft target)."""
    from sooc_ros.studies.replan import run_delay_study

    rep = run_delay_study(tmp_path, delays=(0.0, 0.15), measurement_stds=(0.0,), trials=40, progress=False)
    r0, r1 = rep["rows"]
    a, b, c = "open_loop_sooc", "replan_no_variance_cost", "replan_sooc"

    def gap(x, y, key):  # x - y in standard errors of the difference
        se = np.hypot(x[key + "_se"], y[key + "_se"])
        return (x[key] - y[key]) / se

    assert gap(r0[a], r0[b], "endpoint_std") > 3
    pb, pc = (r1["paired"][f"{x}_minus_open_loop"] for x in (b, c))
    assert gap(r1[b], r0[b], "endpoint_std") > 3 and pb["difference"] > -2 * pb["se"]
    assert pc["difference"] < -2 * pc["se"]
    assert gap(r1[c], r0[c], "effort") > 3
    assert all(r[x]["replans_failed"] == 0 for r in (r0, r1) for x in (b, c))
    # the paired differences: the same trials' std, their bootstrap s.e. below the independent one
    assert np.isclose(pb["difference"], r1[b]["endpoint_std"] - r1[a]["endpoint_std"], rtol=1e-12, atol=0)
    assert 0 < pb["se"] < np.hypot(r1[a]["endpoint_std_se"], r1[b]["endpoint_std_se"])
    assert (tmp_path / "delay.png").stat().st_size > 10_000


def test_the_delay_study_pools_seeds_and_keeps_each_seeds_verdict(tmp_path):
    """run_delay_study(seeds=...): each seed's paired differences are those of a study of that
    seed alone (the same trials, the same bootstrap), the pooled row counts every seed's re-plans
    and failures, and seed_dependent is true exactly where the seeds' verdicts (beyond 2 paired
    s.e. either way, or within) differ; the failed re-plans are counted by the intervals left."""
    from sooc_ros.studies.replan import run_delay_study

    kw = dict(delays=(0.15,), measurement_stds=(0.01,), trials=6, progress=False)
    both = run_delay_study(tmp_path / "both", seeds=(3, 4), **kw)
    one = run_delay_study(tmp_path / "one", seed=4, **kw)
    assert both["seeds"] == [3, 4] and both["trials_total"] == 12 and "paired_per_seed" not in one["rows"][0]
    rb, ro = both["rows"][0], one["rows"][0]
    assert rb["paired_per_seed"]["4"] == ro["paired"]
    for key in ("replan_sooc", "replan_no_variance_cost"):
        assert rb[key]["replans"] == 2 * ro[key]["replans"]
        assert rb[key]["replans_failed"] >= ro[key]["replans_failed"]
        # where they failed: every failure counted once, at a re-plan node (every 2 intervals,
        # at least the planner's 2 intervals before the end)
        left = rb[key]["replans_failed_by_intervals_left"]
        assert sum(left.values()) == rb[key]["replans_failed"]
        assert all(int(v) >= 2 and int(v) % 2 == 0 for v in left)

    def verdict(p):
        return 0 if abs(p["difference"]) <= 2 * p["se"] else np.sign(p["difference"])

    for x, dep in rb["seed_dependent"].items():
        assert dep == (len({verdict(rb["paired_per_seed"][sd][f"{x}_minus_open_loop"]) for sd in ("3", "4")}) > 1)
    with pytest.raises(ValueError, match="distinct"):
        run_delay_study(tmp_path / "dup", seeds=(3, 3), **kw)


def test_the_paired_bootstrap_of_a_std_difference():
    """paired_std_difference: for independent Gaussian samples its standard error is the two
    spreads' (the delta method: sqrt(2 sum sigma_j^4 / (S - 1)) / (2 spread) each, root sum of
    squares) to the bootstrap's 10 %; for a sample and the same sample plus small noise it is far
    below that."""
    from sooc_ros.studies.replan import paired_std_difference

    rng = np.random.default_rng(11)
    S = 400
    x, y = rng.normal(0, 2.0, (S, 2)), rng.normal(0, 1.0, (S, 2))
    out = paired_std_difference(x, y, seed=1)
    spread = lambda z: np.sqrt(z.var(0, ddof=1).sum())  # noqa: E731
    assert np.isclose(out["difference"], spread(x) - spread(y), rtol=1e-12)
    se = lambda sigma: np.sqrt(2 * 2 * sigma ** 4 / (S - 1)) / (2 * np.sqrt(2) * sigma)  # noqa: E731
    independent = np.hypot(se(2.0), se(1.0))
    assert abs(out["se"] / independent - 1) < 0.1, (out["se"], independent)
    close = paired_std_difference(x + rng.normal(0, 0.01, x.shape), x, seed=1)
    assert close["se"] < 0.05 * np.sqrt(2) * se(2.0)
    with pytest.raises(ValueError, match="same shape"):
        paired_std_difference(x, y[:10])


def test_the_simulators_delayed_loop_with_the_trial_replanner_is_the_ros_free_loop():
    """The simulator's closed loop with a sensory delay D, a command delay D_out and measurement
    noise, answered by the planner node's TrialReplanner with lookahead D + D_out, ends where the
    ROS-free closed_loop(delay_in=D, delay_out=D_out) ends for the same seed: the same delayed,
    noisy measured states, the same predictions through the commands applied across the delays
    (the lookahead longer than the period), the replies taking effect where both assume."""
    from sooc_ros.replanning import TrialReplanner
    from sooc_ros.simulation import PlantSimulator, SimulatorConfig

    ctrl, m0 = _ctrl(q_var=0.0)  # N = 30, h = 20 ms
    D, D_out, every, trials, seed = 3, 1, 2, 3, 5
    ctrl.measurement_cov = 1e-4 * np.eye(4)
    plan = ctrl.plan(m0, P0=np.diag([1e-4, 1e-4, 0.0, 0.0]))
    assert plan.success
    ref = closed_loop(ctrl, plan, trials=trials, every=every, seed=seed, delay_in=D, delay_out=D_out,
                      measurement_noise=ctrl.measurement_cov)
    assert ref.failures == 0 and ref.replan_s.size > 0
    sim = PlantSimulator(SimulatorConfig(trials=trials, closed_loop=True, seed=seed, dt=1e-3,
                                         replan_period=every * ctrl.h, sensory_delay=D * ctrl.h,
                                         command_delay=D_out * ctrl.h, measurement_covariance=(1e-4,),
                                         task={"N": 30, "q_var": 0.0}))
    tr = TrialReplanner(ctrl, lookahead=D + D_out)
    tr.add_plan(0, plan)
    asked, replies = [], {}

    def send(i, j, y):
        asked.append((i, j))
        new = tr.replan(0, f"trial_{i}", j, y)
        replies[(i, j)] = TrialReplanner.reply_controls(new) if applicable(new) else np.zeros((0, 6))

    out = sim.run_closed_loop((0, 0), plan, send, lambda i, j, timeout: replies[(i, j)], lambda i: {})
    per_trial = [j for i, j in asked if i == 0]
    # measured at nodes 2, 4, ... of the trial, each D intervals old, none replied to with < 2 left
    assert per_trial == [k - D for k in range(every, 30 - D_out - 1, every) if k - D >= 0]
    assert len(asked) == ref.replan_s.size and out.summary["replans_applied"] == len(asked)
    assert out.summary["sensory_delay_s"] == D * ctrl.h and out.summary["command_delay_s"] == D_out * ctrl.h
    np.testing.assert_allclose(out.mc.paths[:, -1], ref.x_replan, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out.open_loop_paths[:, -1], ref.x_open, rtol=0, atol=1e-12)
