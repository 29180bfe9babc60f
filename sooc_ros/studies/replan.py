"""The re-planning studies of `sooc replan`: the open-loop plan against re-planning from measured
states (run_comparison), and the same under sensory delay and measurement noise (run_delay_study),
each writing report.json and its figure through analysis/. They run the ROS-free re-planning
service (replanning.ShrinkingHorizon, closed_loop, compare); nothing here is used by the nodes."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..core.errors import SolveError
from ..core.feedback import FeedbackDesigner
from ..core.transcription import KernelCache
from ..models import endpoints as E
from ..models.base import DEFAULT, get_model
from ..planning import PlannerConfig
from ..replanning import ShrinkingHorizon, _check_every, closed_loop, compare

__all__ = ["run_comparison", "run_delay_study", "delay_figure", "paired_std_difference"]


def run_comparison(out, task_file: str = "", qvars: Optional[Sequence[float]] = None, trials: int = 30,
                   every: int = 2, seed: int = 0, measurement_std: float = 0.0,
                   give_up: Optional[float] = PlannerConfig().replan_give_up or None, overrides: Optional[dict] = None,
                   progress: bool = True, filtered: bool = False) -> dict:
    """`sooc replan`: a model's open-loop plan against re-planning from the measured state every
    ``every`` intervals (the same noise; the first alternative of its problems), once per q_var
    of ``qvars`` (None: the task's own); report.json (one row of :func:`compare` per run) and a
    figure per run: the end points' paths in their plane (a model with a 2-D end point: the
    arm's hand) with the hit radius, else the first position over time. filtered: each re-plan
    starts from a Kalman filter's estimate and error covariance (closed_loop's ``estimate``),
    not from the raw measurement. give_up (s): a re-plan not converged after this much wall time
    fails (default: the planner node's); None: no limit, so the results do not depend on the
    machine's load."""
    from pathlib import Path

    from ..analysis import figures as F
    from ..models.tasks import load_task

    task_file = task_file or get_model(DEFAULT).task_file
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    radius = 0.01
    report = {"task_file": task_file, "trials": trials, "every_intervals": every, "seed": seed,
              "measurement_std": measurement_std, "filtered": bool(filtered), "runs": []}
    cols, cache = [], KernelCache()
    for qv in (qvars if qvars else [None]):
        spec = load_task(task_file, {**(overrides or {}), **({} if qv is None else {"q_var": float(qv)})})
        radius = float(spec.montecarlo.get("hit_radius", radius))
        noise = (measurement_std ** 2) * np.eye(spec.problem.system.n)
        ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=noise, cache=cache, give_up=give_up)
        _check_every(ctrl, every)
        plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0)
        if not plan.success:
            raise SolveError(f"the open-loop plan of {spec.model}{'' if qv is None else f' q_var={qv:g}'} "
                             f"failed: {plan.status}")
        build = ctrl.prebuild(every)
        period = every * ctrl.h
        res = closed_loop(ctrl, plan, trials, every, seed=seed, period=period,
                          measurement_noise=noise if measurement_std > 0 else None, estimate=filtered)
        row = {**({} if qv is None else {"q_var": float(qv)}), "prebuild_s": build,
               **compare(ctrl, plan, res, radius)}
        report["model"] = spec.model
        report["runs"].append(row)
        cols.append((spec, ctrl, plan, res, row))
        if progress:
            o, r, rp = row["open_loop"], row["replanned"], row["replan"]
            std = E.key(spec.model_def, "endpoint_std_mc")
            print(f"{spec.model}{'' if qv is None else f' q_var {qv:g}'}: end-point std open loop "
                  f"{np.round(o[std], 5).tolist()} (predicted {np.round(o[E.key(spec.model_def, 'endpoint_std_pred')], 5).tolist()}), "
                  f"re-planned{' from the filter' if filtered else ''} {np.round(r[std], 5).tolist()} "
                  f"{spec.model_def.endpoint_unit}; hit rate "
                  f"{o['hit_rate']:.2f} -> {r['hit_rate']:.2f}; {rp['replans']} re-plans, median "
                  f"{(rp['replan_s'] or {}).get('median', float('nan')) * 1e3:.1f} ms, {rp['deadline_misses']} "
                  f"over the {period * 1e3:.0f} ms period, {rp['failures']} kept the previous commands", flush=True)
    plt = F.pyplot()
    fig, axes = plt.subplots(1, len(cols), figsize=(6 * len(cols), 5.5), squeeze=False)
    for ax, (spec, ctrl, plan, res, row) in zip(axes[0], cols):
        _comparison_axes(ax, spec, ctrl, plan, res, row, radius, every)
    fig.suptitle(f"{report['model']}: open-loop plan against re-planning from the measured state (same noise)")
    return _write(plt, fig, out, "replan.png", report)


def _write(plt, fig, out, name: str, report: dict) -> dict:
    """The study's figure as out/name and its report (with the figure's path) as out/report.json."""
    fig.tight_layout()
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    report["figure"] = str(out / name)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    return report


def _comparison_axes(ax, spec, ctrl, plan, res, row, radius: float, every: int) -> None:
    """One run of run_comparison: both loops' trials, the Monte Carlo std with its standard error."""
    model = spec.model_def
    trials = res.paths_open.shape[0]
    se = 1.0 / np.sqrt(2 * (trials - 1))  # a std's relative standard error
    o, r = row["open_loop"], row["replanned"]
    target = E.endpoints(model, spec.task, spec.context, plan.mean[-1])
    planar = model.endpoint is not None and target.shape[-1] == 2
    for paths, colour, label in ((res.paths_open, "tab:red", "open loop"), (res.paths_replan, "tab:blue", "re-planned")):
        for j, x in enumerate(paths):
            pts = E.endpoints(model, spec.task, spec.context, x) if planar else None
            xs, ys = (pts[:, 0], pts[:, 1]) if planar else (plan.t, x[:, 0])
            ax.plot(xs, ys, color=colour, lw=0.6, alpha=0.5, label=f"{label} ({len(paths)} trials)" if j == 0 else None)
    qv = f"q_var = {row['q_var']:g}: " if "q_var" in row else ""
    if planar:
        unit = model.endpoint_unit or "model units"
        th = np.linspace(0, 2 * np.pi, 60)
        ax.plot(target[0] + radius * np.cos(th), target[1] + radius * np.sin(th), "k", lw=1,
                label=f"hit radius {radius:g} {unit}")
        so, sr = (np.hypot(*o[E.key(model, "endpoint_std_mc")]), np.hypot(*r[E.key(model, "endpoint_std_mc")]))
        ax.set(xlabel=f"end point x ({unit})", ylabel=f"end point y ({unit})")
        ax.axis("equal")
    else:
        so, sr = o["final_std_mc"][0], r["final_std_mc"][0]
        ax.set(xlabel="t (s)", ylabel=f"{row['states'][0]} (model units)")
    ax.set_title(f"{qv}end-point std {so:.3g} ± {so * se:.2g} open loop -> {sr:.3g} ± {sr * se:.2g} "
                 f"re-planned\nevery {every * ctrl.h * 1e3:.0f} ms, {trials} trials", fontsize=9)
    ax.legend(fontsize=7, loc="best")


def paired_std_difference(x: np.ndarray, y: np.ndarray, resamples: int = 2000, seed: int = 0) -> dict:
    """std(x) - std(y) of two end-point samples (S, d) of the same trials (the same noise drove
    both; std: the square root of the summed variances) and its standard error by the paired
    bootstrap: the trials resampled together, so the noise they share cancels from the spread of
    the difference (the independent standard errors' root sum of squares overstates it)."""
    x, y = np.asarray(x, float).reshape(len(x), -1), np.asarray(y, float).reshape(len(y), -1)
    if x.shape != y.shape or x.shape[0] < 2:
        raise ValueError(f"paired samples must have the same shape with >= 2 trials, got {x.shape} and {y.shape}")
    spread = lambda z: np.sqrt(np.sum(z.var(axis=-2, ddof=1), axis=-1))  # noqa: E731
    idx = np.random.default_rng(seed).integers(0, x.shape[0], (int(resamples), x.shape[0]))
    boot = spread(x[idx]) - spread(y[idx])
    d = float(spread(x) - spread(y))
    return {"difference": d, "se": float(boot.std(ddof=1)), "resamples": int(resamples)}


def run_delay_study(out, task_file: str = "", delays: Sequence[float] = (0.0, 0.03, 0.06, 0.09, 0.12, 0.15),
                    measurement_stds: Sequence[float] = (0.0, 0.01), trials: int = 60, every: int = 2,
                    seed: int = 0, delay_out: float = 0.0, give_up: Optional[float] = None,
                    progress: bool = True, filtered: bool = False, seeds: Optional[Sequence[int]] = None) -> dict:
    """`sooc replan --delays`: the paper's case for open-loop impedance against re-planning under
    feedback delay and measurement noise. For each measurement std and each sensory delay (s,
    rounded to whole intervals; the commands take effect ``delay_out`` s after the re-plan), the
    same noise drives (a) the task's open-loop SOOC plan (its variance cost: co-contraction),
    (b) re-planning from the delayed, noisy state without the variance cost (q_var = 0) and (c)
    re-planning with the SOOC cost kept. End-point std and effort of each, with Monte Carlo
    standard errors, and (b) - (a), (c) - (a) with paired-bootstrap standard errors
    (paired_std_difference) into report.json, and delay.png. give_up None: no wall-clock limit on
    a re-plan (it converges or fails on its own), so the figures do not depend on the machine's
    load; a limit makes re-plans the loaded machine could not finish in time fail. filtered: also
    (d) and (e), (b) and (c) re-planning from a Kalman filter's estimate and error covariance
    (closed_loop's estimate) instead of the raw measurement, and (f) (a)'s plan with its LQG gains
    (core.feedback) applied to the filter's estimate (closed_loop's law). Every re-planned variant reports its
    failed re-plans (replans_failed: the trial kept its commands; replans_failed_by_intervals_left: where,
    as the intervals left after the node the re-plan would take effect at). seeds: ``trials`` trials for
    each seed (default: ``seed`` alone); each row's figures pool them, ``paired_per_seed`` holds
    each seed's paired differences and ``seed_dependent`` says, per variant, whether the seeds'
    conclusions (the difference beyond 2 paired s.e. either way, or within) disagree."""
    from pathlib import Path

    from ..analysis import figures as F
    from ..models.tasks import load_task

    task_file = task_file or get_model(DEFAULT).task_file
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = KernelCache()
    base = load_task(task_file)
    qv_sooc = float(getattr(base.task, "q_var", 0.0))
    seeds = [int(v) for v in (seeds if seeds else [seed])]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    report = {"task_file": task_file, "trials": trials, "every_intervals": every, "seed": seeds[0],
              "seeds": seeds, "trials_total": trials * len(seeds),
              "q_var_sooc": qv_sooc, "delay_out_s": delay_out, "rows": [],
              "variants": {"open_loop_sooc": "(a) the task's open-loop plan (variance cost kept)",
                           "replan_no_variance_cost": "(b) re-planning from delayed, noisy states, q_var = 0",
                           "replan_sooc": f"(c) re-planning with the SOOC cost, q_var = {qv_sooc:g}"}}
    if filtered:
        report["variants"].update({
            "replan_filter_no_variance_cost": "(d) as (b), from a Kalman filter's estimate and covariance",
            "replan_filter_sooc": "(e) as (c), from a Kalman filter's estimate and covariance",
            "lqg_filter_sooc": "(f) (a)'s plan with its LQG gains, on the Kalman filter's estimate"})
    replanned = [k for k in report["variants"] if k != "open_loop_sooc"]
    n_runs = len(measurement_stds) * len(delays)
    run_i = 0
    for sm in measurement_stds:
        ctrls, laws = {}, {}  # laws: the feedback law of a variant's plan (variant (f))
        for name, qv in (("replan_no_variance_cost", 0.0), ("replan_sooc", qv_sooc)):
            spec = load_task(task_file, {"q_var": qv})
            noise = (float(sm) ** 2) * np.eye(spec.problem.system.n)
            ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=noise, cache=cache, give_up=give_up)
            _check_every(ctrl, every)
            plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0)
            if not plan.success:
                raise SolveError(f"the open-loop plan of {spec.model} q_var={qv:g} failed: {plan.status}")
            ctrl.prebuild(every)
            ctrls[name] = (spec, ctrl, plan)
        for d in delays:
            run_i += 1
            spec, ctrl, _ = ctrls["replan_sooc"]
            d_in, d_out = int(round(float(d) / ctrl.h)), int(round(float(delay_out) / ctrl.h))
            row = {"measurement_std": float(sm), "delay_s": d_in * ctrl.h, "delay_out_s": d_out * ctrl.h}
            ends_of, eff_of, count_of = {}, {}, {}  # per variant: per seed's end points, efforts, (re-plans, failed)
            runs = [(name, name, False) for name in ctrls]
            if filtered:
                runs += [("replan_filter_no_variance_cost", "replan_no_variance_cost", True),
                         ("replan_filter_sooc", "replan_sooc", True), ("lqg_filter_sooc", "replan_sooc", "law")]
            for name, which, est in runs:
                spec, ctrl, plan = ctrls[which]
                if est == "law" and which not in laws:
                    laws[which] = FeedbackDesigner(ctrl.problem_of(ctrl.task)).law(plan)
                law = laws.get(which) if est == "law" else None
                h = ctrl.h
                for sd in seeds:
                    res = closed_loop(ctrl, plan, trials, every, seed=sd, delay_in=d_in, delay_out=d_out,
                                      measurement_noise=ctrl.measurement_cov if sm > 0 else None,
                                      estimate=est is True, law=law)
                    loops = [(name, res.x_replan, res.u_replan)]
                    if name == "replan_sooc":
                        loops.append(("open_loop_sooc", res.x_open, np.broadcast_to(plan.u, res.u_replan.shape)))
                    for key, xT, U in loops:
                        ends_of.setdefault(key, {})[sd] = E.endpoints(spec.model_def, spec.task, spec.context, xT)
                        eff_of.setdefault(key, {})[sd] = np.array([E.effort(u, h) for u in U])
                        c = count_of.setdefault(key, [0, 0, []])
                        if key != "open_loop_sooc":
                            c[0] += int(res.replan_s.size)
                            c[1] += int(res.failures)
                            c[2].extend(int(v) for v in res.failed_left)
            S = trials * len(seeds)
            for key in ends_of:
                ends = np.concatenate([ends_of[key][sd].reshape(trials, -1) for sd in seeds])
                eff = np.concatenate([eff_of[key][sd] for sd in seeds])
                var = ends.var(0, ddof=1)
                std = float(np.sqrt(np.sum(var)))  # its s.e.: the delta method, Gaussian end points
                row[key] = {"endpoint_std": std,
                            "endpoint_std_se": float(np.sqrt(2 * np.sum(var ** 2) / (S - 1)) / (2 * std))
                            if std > 0 else 0.0,
                            "effort": float(eff.mean()), "effort_se": float(eff.std(ddof=1) / np.sqrt(S)),
                            "replans": count_of[key][0], "replans_failed": count_of[key][1],
                            # where they failed: intervals left -> failed re-plans
                            "replans_failed_by_intervals_left": {
                                str(v): int(n) for v, n in zip(*np.unique(count_of[key][2], return_counts=True))}}

            def pooled(key):
                return np.concatenate([ends_of[key][sd].reshape(trials, -1) for sd in seeds])

            row["paired"] = {f"{x}_minus_open_loop": paired_std_difference(pooled(x), pooled("open_loop_sooc"),
                                                                         seed=seeds[0])
                             for x in replanned}
            if len(seeds) > 1:
                row["paired_per_seed"] = {str(sd): {f"{x}_minus_open_loop": paired_std_difference(
                    ends_of[x][sd], ends_of["open_loop_sooc"][sd], seed=sd) for x in replanned} for sd in seeds}

                def verdict(p):  # -1: re-planning more precise, +1: (a), 0: within 2 paired s.e.
                    return 0 if abs(p["difference"]) <= 2 * p["se"] else int(np.sign(p["difference"]))

                row["seed_dependent"] = {x: len({verdict(row["paired_per_seed"][str(sd)][f"{x}_minus_open_loop"])
                                                 for sd in seeds}) > 1 for x in replanned}
            report["rows"].append(row)
            if progress:
                parts = ", ".join(f"{report['variants'][k][:3]} {row[k]['endpoint_std'] * 1e3:.2f}"
                                  + (f" ({row[k]['replans_failed']} failed)" if row[k]["replans_failed"] else "")
                                  for k in report["variants"])
                print(f"[{run_i}/{n_runs}] measurement std {sm:g}, delay {row['delay_s'] * 1e3:.0f} ms: "
                      f"end-point std {parts} mm", flush=True)
    report["unit"] = base.model_def.endpoint_unit or "model units"
    report["model"] = base.model
    report["interval_s"] = ctrls["replan_sooc"][1].h
    plt = F.pyplot()
    fig = delay_figure(plt, report)
    return _write(plt, fig, out, "delay.png", report)


def delay_figure(plt, report: dict):
    """The delay study's figure from its report (run_delay_study's, or several of the same study
    with their rows joined: one column per measurement std): end-point std, effort, and each
    re-planned variant minus (a) with ±2 paired s.e. (each seed's faint where there are several)."""
    seeds = report.get("seeds", [report.get("seed", 0)])
    trials, every = report["trials"], report["every_intervals"]
    replanned = [k for k in report["variants"] if k != "open_loop_sooc"]
    measurement_stds = sorted({r["measurement_std"] for r in report["rows"]})
    cols = len(measurement_stds)
    fig, axes = plt.subplots(3, cols, figsize=(7.5 * cols, 12), squeeze=False)
    styles = {"open_loop_sooc": ("tab:red", "o"), "replan_no_variance_cost": ("tab:blue", "s"),
              "replan_sooc": ("tab:green", "^"), "replan_filter_no_variance_cost": ("tab:purple", "D"),
              "replan_filter_sooc": ("tab:olive", "v"), "lqg_filter_sooc": ("tab:brown", "P")}
    styles = {k: v for k, v in styles.items() if k in report["variants"]}
    scale = 1e3 if report["unit"] == "m" else 1.0
    unit = "mm" if report["unit"] == "m" else report["unit"]
    for c, sm in enumerate(measurement_stds):
        rows = [r for r in report["rows"] if r["measurement_std"] == float(sm)]
        xs = [r["delay_s"] * 1e3 for r in rows]
        for key, (colour, mark) in styles.items():
            if not all(key in r for r in rows):  # a joined report's column without this variant
                continue
            axes[0, c].errorbar(xs, [r[key]["endpoint_std"] * scale for r in rows],
                                yerr=[2 * r[key]["endpoint_std_se"] * scale for r in rows], color=colour,
                                marker=mark, capsize=3, label=report["variants"][key])
            axes[1, c].errorbar(xs, [r[key]["effort"] for r in rows], yerr=[2 * r[key]["effort_se"] for r in rows],
                                color=colour, marker=mark, capsize=3, label=report["variants"][key])
        axes[0, c].set(xlabel="sensory delay (ms)", ylabel=f"end-point std √(σx² + σy²) ({unit})",
                       title=f"measurement noise std {sm:g} (state units)\nprecision, ±2 s.e.")
        axes[1, c].set(xlabel="sensory delay (ms)", ylabel="effort ∫ uᵀu dt", title="effort, ±2 s.e.")
        for key in replanned:
            if not all(key in r for r in rows):
                continue
            colour, mark = styles[key]
            pd = [r["paired"][f"{key}_minus_open_loop"] for r in rows]
            axes[2, c].errorbar(xs, [p["difference"] * scale for p in pd], yerr=[2 * p["se"] * scale for p in pd],
                                color=colour, marker=mark, capsize=3, label=f"{report['variants'][key][:3]} − (a)")
            if len(seeds) > 1:  # each seed's own, faint and offset: where the pooled verdict rests on one
                for j, sd in enumerate(seeds):
                    ps = [r["paired_per_seed"][str(sd)][f"{key}_minus_open_loop"] for r in rows]
                    off = (j - (len(seeds) - 1) / 2) * 1.5
                    axes[2, c].errorbar([x + off for x in xs], [p["difference"] * scale for p in ps],
                                        yerr=[2 * p["se"] * scale for p in ps], color=colour, marker=mark,
                                        alpha=0.3, ms=3, lw=0.8, ls="none")
        axes[2, c].axhline(0.0, color="tab:red", lw=1)
        axes[2, c].set(xlabel="sensory delay (ms)", ylabel=f"end-point std difference ({unit})",
                       title="minus (a), ±2 paired-bootstrap s.e.\n(> 0: (a) more precise"
                       + ("; faint: each seed)" if len(seeds) > 1 else ")"))
        for ax in axes[:, c]:
            ax.legend(fontsize=7)
    fig.suptitle(f"{report.get('model', '')}: open-loop impedance against re-planning under feedback delay\n"
                 f"({trials} trials each" + (f" for each of seeds {', '.join(map(str, seeds))}" if len(seeds) > 1 else "")
                 + f", the same noise; re-plans every {every * report['interval_s'] * 1e3:.0f} ms)")
    return fig

