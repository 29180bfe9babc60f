"""`sooc reproduce {fig1,fig2,fig3,all} --out DIR`: the paper's three examples, figures + summary.json."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from tqdm import tqdm

from ..core import Solver, monte_carlo, solve
from ..core.transcription import KernelCache
from ..models import endpoints as E
from ..models import spider, stiffness1d
from ..models.base import get_model
from ..models.tasks import load_task
from . import figures as F

FIG1_N = 100
SPIDER_SAMPLES, ARM_SAMPLES = 1000, 2000  # the paper's Monte Carlo sizes
FIG2_Q_SOOC = (10.0, 20.0, 40.0, 80.0)
FIG2_Q_LQG = (1.0, 2.0, 4.0, 8.0)
FIG2_G2 = (0.1, 0.2, 0.3, 0.4)
FIG2_G2_FOR_Q_SWEEP = 0.2  # the caption does not give g for panel A
FIG2_Q_FOR_G_SWEEP = 10.0  # nor q for panel B (LQG: 1)


def bimodality_coefficient(x: np.ndarray) -> float:
    """Sarle's bimodality coefficient (g1^2 + 1) / (g2 + 3 (n-1)^2 / ((n-2)(n-3))), sample skewness
    g1 and excess kurtosis g2: 1/3 for a Gaussian, above 5/9 (a uniform's) it suggests two modes."""
    x = np.asarray(x, float)
    n = x.size
    d = x - x.mean()
    m2 = np.mean(d ** 2)
    if n < 4 or m2 <= 0:
        return float("nan")
    g1, g2 = np.mean(d ** 3) / m2 ** 1.5, np.mean(d ** 4) / m2 ** 2 - 3
    return float((g1 ** 2 + 1) / (g2 + 3 * (n - 1) ** 2 / ((n - 2) * (n - 3))))


BIMODAL = 5 / 9  # bimodality coefficient above which one Gaussian is not expected to match


def _final_stats(g: float, side: str, p, mc, samples: int) -> dict:
    """Predicted against Monte Carlo at T: mean and std of x and y with standard errors, the mean's
    error in standard errors, and the bimodality coefficient of each."""
    end = mc.paths[:, -1]
    sd = end.std(0, ddof=1)
    pred_mean, pred_std = p.mean[-1], np.sqrt(np.clip(np.diag(p.cov[-1]), 0, None))
    mean_se = sd / np.sqrt(samples)
    bc = [bimodality_coefficient(end[:, i]) for i in range(2)]
    return {"g": float(g), "target": side,
            "pred_mean_final": pred_mean.tolist(), "mc_mean_final": end.mean(0).tolist(),
            "mc_mean_final_se": mean_se.tolist(),
            "mean_error_in_se": (np.abs(end.mean(0) - pred_mean) / mean_se).tolist(),
            "pred_std_final": pred_std.tolist(), "mc_std_final": sd.tolist(),
            "mc_std_final_se": (sd / np.sqrt(2 * (samples - 1))).tolist(),
            "bimodality_coefficient": bc, "unimodal": [b <= BIMODAL for b in bc]}


PHI_FLOOR = 1e-2  # the spider landscape's colour scale starts here (φ -> 0 off the bridge)


def fig1(out: Path, gs: Sequence[float], samples: int, seed: int, bar) -> dict:
    """Drunken spider: optimal paths to both targets and cost per target against g; predicted
    against Monte Carlo mean and std of the final state for every g and target."""
    costs = {"right": [], "left": []}
    grid = {"right": [], "left": []}
    spread = []  # final x, y: predicted and Monte Carlo (with standard errors), bimodality
    plans, mcs_all = {}, {}
    for g in gs:
        # every printed cost carries its N vs 2N estimate (figure titles, summary.json)
        task = spider.SpiderTask(g=float(g), N=FIG1_N)
        for side in ("right", "left"):
            solver = Solver(spider.problem(task, side))
            p = solver.solve()
            if not p.success:
                raise RuntimeError(f"spider g={g} {side}: {p.status}")
            # N, 2N and 4N: the observed order's extrapolation (N vs 2N alone understates the
            # right target's error, whose plan starts on the step of phi at x = 0)
            grid[side].append(solver.grid_error(p, richardson=True)["cost_abs"])
            costs[side].append(p.cost)
            plans[(g, side)] = (task, p)
            # the simulated SDE is the whole landscape of eq. 18 (phi switches at x = 0), the one
            # the plans' Gaussian expectations are taken over
            mcs_all[(g, side)] = mc = monte_carlo(spider.system(task, side), p, samples=samples, seed=seed)
            spread.append(_final_stats(g, side, p, mc, samples))
            bar.update(1)
    chosen = ["right" if r < l else "left" for r, l in zip(costs["right"], costs["left"])]
    plt = F.pyplot()
    from matplotlib.colors import LogNorm

    shown = [gs[0], gs[-1]]
    colours = {"left": "tab:orange", "right": "tab:blue"}
    fig, axes = plt.subplots(3, 5, figsize=(24, 13))
    for row, g in enumerate(shown):
        mcs = {}
        for col, side in enumerate(("left", "right")):
            task, p = plans[(g, side)]
            ax = axes[row, col]
            X, Y = np.meshgrid(np.linspace(-2.3, 1.3, 300), np.linspace(-0.6, 0.6, 200))
            phi = np.where(X <= 0, task.c, np.exp(-Y ** 2 / (2 * task.sigma ** 2)) / (task.sigma * np.sqrt(2 * np.pi)))
            peak = 1.0 / (task.sigma * np.sqrt(2 * np.pi))  # the bridge's midline (eq. 18 read as a density)
            mesh = ax.pcolormesh(X, Y, np.maximum(phi, PHI_FLOOR), cmap="Blues", shading="auto",
                                 norm=LogNorm(vmin=PHI_FLOOR, vmax=peak))
            fig.colorbar(mesh, ax=ax, label=f"speed factor φ (log scale)\n{task.c:g} for x ≤ 0, bridge peak {peak:.1f}")
            mc = mcs_all[(g, side)]
            mcs[side] = (p, mc)
            for x in mc.paths[:3]:
                ax.plot(x[:, 0], x[:, 1], color="0.4", lw=0.6)
            ax.plot(mc.mean[:, 0], mc.mean[:, 1], "k", lw=1.2, ls="--", label=f"Monte Carlo mean ({samples})")
            ax.plot(p.mean[:, 0], p.mean[:, 1], "k", lw=2.2, label="predicted mean")
            tgt = spider.TARGETS[side]
            ax.plot(*tgt, "r*", ms=12)
            bold = "  (chosen)" if chosen[list(gs).index(g)] == side else ""
            err = grid[side][list(gs).index(g)]
            err_s = f"± {err:.1g}" if err >= 1e-9 else "± <1e-9"
            ax.set_title(f"g = {g:g}, target {side} {tgt}{bold}\ncost {p.cost:.3f} {err_s} (grid: N, 2N, 4N)",
                         fontsize=9)
            ax.set(xlabel="x (dimensionless)", ylabel="y (dimensionless)", xlim=(-2.3, 1.3), ylim=(-0.6, 0.6))
            ax.legend(fontsize=7, loc="upper left")
            bar.update(1)
        for col, (i, name) in zip((2, 3), enumerate(("x", "y"))):
            ax = axes[row, col]
            for side, (p, mc) in mcs.items():
                c = colours[side]
                sd_pred = np.sqrt(np.clip(p.cov[:, i, i], 0, None))
                ax.plot(p.t, p.mean[:, i], color=c, lw=2, label=f"{side}: predicted mean ±1 std")
                ax.fill_between(p.t, p.mean[:, i] - sd_pred, p.mean[:, i] + sd_pred, color=c, alpha=0.2, lw=0)
                sd_mc = np.sqrt(np.clip(mc.cov[:, i, i], 0, None))
                ax.plot(mc.t, mc.mean[:, i], color=c, ls="--", lw=1.2, label=f"{side}: Monte Carlo mean ±1 std")
                ax.plot(mc.t, mc.mean[:, i] - sd_mc, color=c, ls=":", lw=0.8)
                ax.plot(mc.t, mc.mean[:, i] + sd_mc, color=c, ls=":", lw=0.8)
                se = 2 * sd_mc / np.sqrt(samples)  # the Monte Carlo mean's ±2 standard errors
                ax.fill_between(mc.t, mc.mean[:, i] - se, mc.mean[:, i] + se, color=c, alpha=0.5, lw=0,
                                label=f"{side}: Monte Carlo mean ±2 s.e.")
            ax.set(xlabel="t (dimensionless)", ylabel=f"{name} (dimensionless)", title=f"{name}(t), g = {g:g} (Monte Carlo std ± "
                                                  f"{100 / np.sqrt(2 * (samples - 1)):.1f} % s.e.)")
            ax.legend(fontsize=7)
        ax = axes[row, 4]
        for side, (p, _) in mcs.items():
            c = colours[side]
            ax.step(p.t, np.append(p.u[:, 0], p.u[-1, 0]), where="post", color=c, label=f"{side}: u (x speed)")
            ax.step(p.t, np.append(p.u[:, 1], p.u[-1, 1]), where="post", color=c, ls="--", label=f"{side}: v (y speed)")
        ax.set(xlabel="t (dimensionless)", ylabel="control (dimensionless)", title=f"controls, g = {g:g}")
        ax.legend(fontsize=7)
    ax = axes[2, 0]
    ax.plot(gs, costs["right"], "o-", color=colours["right"], label="right (close, over the bridge)")
    ax.plot(gs, costs["left"], "s-", color=colours["left"], label="left (far, around)")
    ax.set(xlabel="noise g (dimensionless)", ylabel="optimal cost (dimensionless)", title="cost per target", yscale="log")
    ax.legend(fontsize=8)
    ax = axes[2, 1]
    for side in ("left", "right"):
        rows = [r for r in spread if r["target"] == side]
        gg = [r["g"] for r in rows]
        ax.plot(gg, [r["pred_std_final"][0] for r in rows], "o-", color=colours[side], label=f"{side}: predicted")
        ax.errorbar(gg, [r["mc_std_final"][0] for r in rows], yerr=[2 * r["mc_std_final_se"][0] for r in rows],
                    fmt="s--", color=colours[side], capsize=3, label=f"{side}: Monte Carlo ±2 s.e.")
    ax.set(xlabel="noise g (dimensionless)", ylabel="std of x(T) (dimensionless)", yscale="log",
           title="final spread of x: one Gaussian against the trials")
    ax.legend(fontsize=7)
    for ax, g in zip(axes[2, 2:4], shown):  # the distributions behind those numbers
        ends = np.concatenate([mcs_all[(g, side)].paths[:, -1, 0] for side in ("left", "right")])
        lo, hi = min(-2.6, float(ends.min())), max(1.6, float(ends.max()))
        for side in ("left", "right"):
            _, p = plans[(g, side)]
            end = mcs_all[(g, side)].paths[:, -1, 0]
            row = next(r for r in spread if r["target"] == side and r["g"] == float(g))
            bc = row["bimodality_coefficient"][0]
            ax.hist(end, bins=80, range=(lo, hi), density=True, color=colours[side], alpha=0.45,
                    label=f"{side}: Monte Carlo (bimodality coefficient {bc:.2f}: "
                          + ("two modes, > 5/9)" if bc > BIMODAL else "one mode, ≤ 5/9)"))
            mu, sd = p.mean[-1, 0], max(float(np.sqrt(max(p.cov[-1, 0, 0], 0.0))), 1e-6)
            xs = np.linspace(mu - 4 * sd, mu + 4 * sd, 200)
            ax.plot(xs, np.exp(-(xs - mu) ** 2 / (2 * sd ** 2)) / (sd * np.sqrt(2 * np.pi)), color=colours[side],
                    lw=1.5, label=f"{side}: predicted N({mu:.2f}, {sd:.3f}²)")
        ax.set(xlabel="x(T) (dimensionless)", ylabel="density (log scale)", yscale="log", ylim=(1e-2, None),
               title=f"x(T), g = {g:g}: trials and the predicted Gaussian")
        ax.legend(fontsize=7)
    ax = axes[2, 4]
    for side, mark in (("left", "s"), ("right", "o")):
        rows = [r for r in spread if r["target"] == side]
        for i, (name, ls) in enumerate((("x", "-"), ("y", ":"))):
            ax.plot([r["g"] for r in rows], [r["mean_error_in_se"][i] for r in rows], marker=mark, ls=ls,
                    color=colours[side], label=f"{side}: {name}(T)")
    ax.axhline(3, color="k", lw=0.8, ls="--", label="3 standard errors")
    ax.set(xlabel="noise g (dimensionless)", ylabel="|Monte Carlo mean − predicted| / s.e.", yscale="symlog",
           title="final mean: Monte Carlo against predicted")
    ax.legend(fontsize=7)
    fig.suptitle(f"Fig. 1: drunken spider (c = 4, σ = 0.01, T = 1, N = {FIG1_N}; every quantity dimensionless, "
                 f"as in the paper); the plans' Gaussian expectations and the Monte Carlo ({samples} samples) "
                 "both take the whole landscape, φ switching at x = 0\n(for x > 0, φ = exp(−y²/2σ²)/(σ√2π): "
                 "eq. 18's printed σ/√2π read as the Gaussian density)")
    fig.tight_layout()
    fig.savefig(out / "fig1.png", dpi=90)
    plt.close(fig)
    return {"g": [float(g) for g in gs], "cost_right": costs["right"], "cost_left": costs["left"],
            "grid_error_right": grid["right"], "grid_error_left": grid["left"],
            "chosen": chosen, "final_spread": spread,
            # the same, keyed "<target> g=<g>": final (x, y) std predicted / Monte Carlo (+ s.e.)
            "pred_std_final": {f"{r['target']} g={r['g']:g}": r["pred_std_final"] for r in spread},
            "mc_std_final": {f"{r['target']} g={r['g']:g}": r["mc_std_final"] for r in spread},
            "mc_std_final_se": {f"{r['target']} g={r['g']:g}": r["mc_std_final_se"] for r in spread},
            "simulated": "the whole landscape of eq. 18 (phi switches at x = 0), as the plans' expectations",
            "bimodal_above": BIMODAL,
            "figure": str(out / "fig1.png")}


def _stiff(cost, q, g2, N=200, T=20.0):
    task = stiffness1d.StiffnessTask(cost=cost, q=q, q_f=q, g=float(np.sqrt(g2)), T=T, N=N, m0=0.0, P0=0.0)
    p = solve(stiffness1d.problem(task))
    if not p.success:
        raise RuntimeError(f"stiffness1d {cost} q={q} g2={g2}: {p.status}")
    return p


def _lqg_monte_carlo(t: np.ndarray, k: np.ndarray, g: float, samples: int, seed: int) -> np.ndarray:
    """Paths (samples, len(t)) of the LQG closed loop dx = k(t) x dt + g dW from x(0) = 0
    (Euler-Maruyama on the grid t, k held on each step)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((samples, len(t)))
    for i in range(len(t) - 1):
        d = t[i + 1] - t[i]
        x[:, i + 1] = x[:, i] + k[i] * x[:, i] * d + g * np.sqrt(d) * rng.standard_normal(samples)
    return x


def fig2(out: Path, bar, samples: int = 1000, seed: int = 0) -> dict:
    """Open-loop stiffness (cost 27) against the LQG gain, for the q = q_f and g^2 sweeps."""
    # cost (24) check against eq. (22)
    t24 = stiffness1d.StiffnessTask()
    p24 = solve(stiffness1d.problem(t24))
    tm = p24.t[:-1] + 0.5 * (p24.t[1] - p24.t[0])
    lqg_err = float(np.max(np.abs(p24.u[:, 0] - stiffness1d.lqg_gain(tm, t24.q, t24.q_f, t24.T))))
    bar.update(1)
    plt = F.pyplot()
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    colors = ("k", "r", "g", "b")
    runs = []
    sweeps = [("q", [(q, FIG2_G2_FOR_Q_SWEEP) for q in FIG2_Q_SOOC], [(q, FIG2_G2_FOR_Q_SWEEP) for q in FIG2_Q_LQG]),
              ("g2", [(FIG2_Q_FOR_G_SWEEP, g2) for g2 in FIG2_G2], [(1.0, g2) for g2 in FIG2_G2])]
    for s, (label, sooc_cases, lqg_cases) in enumerate(sweeps):
        ax_u, ax_x, ax_k, ax_lx = axes[0, 2 * s], axes[1, 2 * s], axes[0, 2 * s + 1], axes[1, 2 * s + 1]
        for c, (q, g2) in zip(colors, sooc_cases):
            p = _stiff("cost27", q, g2)
            runs.append({"q": q, "q_f": q, "g2": g2, "u_mean_abs": float(np.mean(np.abs(p.u))),
                         "cost": p.cost, "sweep": label})
            sd = np.sqrt(np.clip(p.cov[:, 0, 0], 0, None))
            mc = monte_carlo(stiffness1d.system(float(np.sqrt(g2))), p, samples=samples, dt=0.01, seed=seed)
            sd_mc = np.sqrt(np.clip(mc.cov[:, 0, 0], 0, None))
            se = sd_mc / np.sqrt(2 * (samples - 1))  # standard error of a std
            runs[-1].update(std_T_pred=float(sd[-1]), std_T_mc=float(sd_mc[-1]), std_T_mc_se=float(se[-1]))
            ax_u.step(p.t[:-1], p.u[:, 0], where="post", color=c, label=f"q=q_f={q:g}, g²={g2:g}")
            # the mean stays 0 (m0 = 0): the std is what the stiffness shapes
            ax_x.plot(p.t, sd, color=c, label=f"q=q_f={q:g}, g²={g2:g}: predicted")
            every = max(1, mc.t.size // 12)
            ax_x.errorbar(mc.t[::every], sd_mc[::every], yerr=2 * se[::every], fmt="o", ms=3, color=c,
                          capsize=2, label="Monte Carlo ±2 s.e." if c == colors[0] else None)
            bar.update(1)
        for c, (q, g2) in zip(colors, lqg_cases):
            t = np.linspace(0, 20.0, 401)
            k = stiffness1d.lqg_gain(t, q, q, 20.0)
            sd = np.sqrt(stiffness1d.closed_loop_variance(t, k, np.sqrt(g2)))
            xs = _lqg_monte_carlo(t, k, float(np.sqrt(g2)), samples, seed)
            sd_mc = xs.std(0, ddof=1)
            if label == "q" or c == colors[0]:  # (the g² sweep's gains are one curve: eq. 22 has no g)
                ax_k.plot(t, k, color=c, label=f"q=q_f={q:g}, g²={g2:g}" if label == "q" else
                          f"q=q_f={q:g}, every g² ({', '.join(f'{v:g}' for _, v in lqg_cases)})")
            ax_lx.plot(t, sd, color=c, label=f"q=q_f={q:g}, g²={g2:g}: eq. 22")
            every = max(1, t.size // 12)
            ax_lx.errorbar(t[::every], sd_mc[::every], yerr=2 * sd_mc[::every] / np.sqrt(2 * (samples - 1)),
                           fmt="o", ms=3, color=c, capsize=2,
                           label="Monte Carlo ±2 s.e." if c == colors[0] else None)
        if label == "q":
            ax_u.set(title=f"SOOC open-loop u\nq sweep (g² = {FIG2_G2_FOR_Q_SWEEP:g})", xlabel="t (s)", ylabel="u (1/s)")
            ax_k.set(title=f"LQG gain k\nq sweep (g² = {FIG2_G2_FOR_Q_SWEEP:g})", xlabel="t (s)", ylabel="k (1/s)")
        else:
            ax_u.set(title=f"SOOC open-loop u\ng² sweep (q = q_f = {FIG2_Q_FOR_G_SWEEP:g})", xlabel="t (s)", ylabel="u (1/s)")
            ax_k.set(title="LQG gain k\ng² sweep (q = q_f = 1; eq. 22 has no g)", xlabel="t (s)",
                     ylabel="k (1/s)")
        ax_x.set(title=f"SOOC: std of x ({samples} trials)", xlabel="t (s)", ylabel="std of x (dimensionless)")
        ax_lx.set(title=f"LQG: std of x ({samples} trials)", xlabel="t (s)", ylabel="std of x (dimensionless)")
        ax_u.legend(fontsize=7)
        ax_k.legend(fontsize=7)
        ax_x.legend(fontsize=7)
        ax_lx.legend(fontsize=7)
    fig.suptitle("Fig. 2: SOOC (cost 27) vs LQG, P(0) = 0, m(0) = 0, T = 20 s (the paper's), N = 200; "
                 "dx = u x dt + g dW, x dimensionless, u and k in 1/s, g² in 1/s\n(with m0 = P0 = 0 the plan "
                 "depends on q g² and q_f g² only)")
    fig.tight_layout()
    fig.savefig(out / "fig2.png", dpi=100)
    plt.close(fig)
    return {"lqg_max_abs_error": lqg_err, "lqg_check": {"q": t24.q, "q_f": t24.q_f, "g": t24.g,
                                                         "T": t24.T, "N": t24.N},
            "cost27": runs, "figure": str(out / "fig2.png"),
            "notes": f"panel A uses g^2 = {FIG2_G2_FOR_Q_SWEEP}, panel B q = q_f = {FIG2_Q_FOR_G_SWEEP} "
                     "(SOOC) and 1 (LQG); the caption does not give them"}


def fig3(out: Path, qvars: Sequence[float], samples: int, seed: int, bar) -> dict:
    """Arm reaching for each q_var (activations capped at the task file's u_max), then the largest
    q_var uncapped (the paper states no cap): paths with Monte Carlo, speeds, controls, hand
    stiffness. Each run's ``u_max`` is the cap (None: unbounded)."""
    runs, cols = [], []
    cache = KernelCache()  # one compiled structure for every q_var and cap (run-time numbers)
    cases = [(float(qv), {}) for qv in qvars] + [(float(max(qvars)), {"u_max": float("inf")})]
    for qv, extra in cases:
        spec = load_task("arm_reaching.yaml", {"q_var": qv, **extra})
        solver = cache.solver(spec.problem, **spec.solver)
        plan = solver.solve()
        bar.update(1)
        if not plan.success:
            raise RuntimeError(f"arm q_var={qv}: {plan.status}")
        grid = solver.grid_error(plan)
        mc = monte_carlo(spec.problem.system, plan, samples=samples, dt=float(spec.montecarlo.get("dt", 1e-3)),
                         seed=seed, measure_dt_bias=True)  # the step's bias beside the standard errors
        bar.update(1)
        model, arm, target = spec.model_def, spec.context, np.asarray(spec.task.target_hand, float)
        radius = float(spec.montecarlo.get("hit_radius", 0.01))
        cap = float(spec.task.u_max)
        runs.append({
            "q_var": float(qv), "u_max": cap if np.isfinite(cap) else None, "cost": plan.cost,
            "cost_terms": plan.cost_terms, "u_peak": float(np.max(plan.u)),
            "effort": E.effort(plan.u, spec.problem.dt),
            E.key(model, "endpoint_std_pred"): E.predicted_std(model, spec.task, arm, plan.mean[-1], plan.cov[-1]).tolist(),
            **E.endpoint_stats(model, spec.task, arm, mc.paths[:, -1], target, radius),
            "samples": samples, "solve_time_s": plan.solve_time,
            "grid_error_cost_abs": grid["cost_abs"], "grid_error_final_cov_rel": grid.get("final_cov_rel_2N"),
            "mc_dt_bias_final_mean": mc.dt_bias["mean"], "mc_dt_bias_in_se": mc.dt_bias["max_mean_in_se"],
            **_speed_and_variance(arm, plan, mc, seed),
            **E.controls_values(model, spec.task, arm, plan.mean, plan.u),  # co-contraction, hand stiffness
        })
        cols.append((spec, plan, mc, target, radius))
    plt = F.pyplot()
    fig, axes = plt.subplots(5, len(cols), figsize=(6 * len(cols), 21), squeeze=False)
    k_scale = F.stiffness_scale(cols[0][0].context, [(c[1].mean, c[1].u) for c in cols])  # one for all columns
    for j, (spec, plan, mc, target, radius) in enumerate(cols):
        r = runs[j]
        capped = "u ≤ 1" if r["u_max"] == 1.0 else ("u unbounded" if r["u_max"] is None else f"u ≤ {r['u_max']:g}")
        F.hand_paths(axes[0, j], spec.context, plan.mean, plan.cov, mc.paths, target, radius,
                     title=f"q_var = {r['q_var']:g}, {capped}: cost {r['cost']:.3f}, hit rate {r['hit_rate']:.2f} "
                           f"(±{np.sqrt(r['hit_rate'] * (1 - r['hit_rate']) / samples):.2f} s.e.)")
        F.speed_profiles(axes[1, j], spec.context, plan.t, plan.mean, mc.paths, plan.cov)
        F.variances(axes[2, j], plan.t, plan.cov, mc.paths)
        F.controls(axes[3, j], plan.t, plan.u, spec.problem.system.control_names)
        axes[3, j].set_title(f"controls: effort {r['effort']:.2f}, co-contraction {r['cocontraction_index']:.2f}, "
                             f"peak {r['u_peak']:.2f}")
        F.stiffness_ellipses(axes[4, j], spec.context, plan.mean, plan.u, scale=k_scale)
        k_lo, k_hi = r["hand_stiffness_mean_N_per_m"]
        axes[4, j].set_title(f"hand stiffness, mean eigenvalues {k_lo:.0f} / {k_hi:.0f} N/m\n"
                             f"(one scale in every column: 1 mm per {1e-3 / k_scale:.0f} N/m)", fontsize=9)
    fig.suptitle(f"Fig. 3: arm reaching, {samples} open-loop Monte Carlo trials per plan")
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    fig.savefig(out / "fig3.png", dpi=90)
    plt.close(fig)
    return {"runs": runs, "figure": str(out / "fig3.png")}


def _speed_and_variance(arm, plan, mc, seed: int) -> dict:
    """Hand speed at T: E|v| under the predicted Gaussian N(m_T, P_T) (20,000 draws) against the
    Monte Carlo mean of |v| (the speed of the predicted mean is 0 at T: not comparable); and the
    largest relative gap between the Monte Carlo and predicted variances of the joint angles over
    time (where the predicted variance is above 1e-3 of its maximum), with the Monte Carlo
    relative standard error of a variance, sqrt(2 / (n - 1))."""
    rng = np.random.default_rng(seed)
    mT, PT = plan.mean[-1], plan.cov[-1]
    L = np.linalg.cholesky(PT + 1e-15 * np.eye(len(mT)))
    X = mT + rng.standard_normal((20000, len(mT))) @ L.T
    v_pred = np.linalg.norm(arm.hand_velocity_np(X), axis=1).mean()
    v_mc = np.linalg.norm(arm.hand_velocity_np(mc.paths[:, -1]), axis=1).mean()
    pred = plan.cov[:, [0, 1], [0, 1]]
    emp = mc.cov[:, [0, 1], [0, 1]]
    ok = pred > 1e-3 * pred.max()
    rel = np.abs(emp[ok] - pred[ok]) / pred[ok]
    n = mc.paths.shape[0]
    return {"speed_T_pred": float(v_pred), "speed_T_mc": float(v_mc),
            "var_rel_error_max": float(rel.max()) if rel.size else 0.0,
            "var_rel_error_se": float(np.sqrt(2.0 / max(n - 1, 1)))}


def reproduce(which: str, out: str | Path, gs=(0.0, 0.25, 0.5, 0.75, 1.0), qvars=(0.0, 1e4),
              samples: Optional[int] = None, seed: int = 0) -> dict:
    """samples: Monte Carlo size; None: the paper's, 1,000 for the spider and 2,000 for the arm."""
    if which not in ("fig1", "fig2", "fig3", "all"):
        raise ValueError(f"figure must be fig1, fig2, fig3 or all, got {which!r}")
    if samples is not None and samples < 2:
        raise ValueError(f"--samples must be >= 2, got {samples}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo = ["fig1", "fig2", "fig3"] if which == "all" else [which]
    steps = {"fig1": 2 * len(gs) + 4, "fig2": 9, "fig3": 2 * len(qvars) + 2}
    path = out / "summary.json"
    summary = json.loads(path.read_text()) if path.is_file() else {}
    summary["definitions"] = dict(get_model("arm6").definitions)
    with tqdm(total=sum(steps[f] for f in todo), desc="reproduce", unit="step") as bar:
        for f in todo:
            bar.set_postfix_str(f)
            if f == "fig1":
                summary["fig1"] = fig1(out, list(gs), samples or SPIDER_SAMPLES, seed, bar)
            elif f == "fig2":
                summary["fig2"] = fig2(out, bar, samples or SPIDER_SAMPLES, seed)
            else:
                summary["fig3"] = fig3(out, list(qvars), samples or ARM_SAMPLES, seed, bar)
    path.write_text(json.dumps(summary, indent=2))
    return summary
