"""The figures of a sweep (`sooc sweep`): the studies' trade-offs where the grid has their field."""
from __future__ import annotations

import math
from pathlib import Path


def _save(plt, fig, ax, path: Path) -> Path:
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def draw_figures(rows: list, sweep, out: Path) -> list:
    """The studies' figures where the grid has their field: effort-variance Pareto front over
    q_var, end-point std against T, the spider's cost of both targets against g."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    ok = [r for r in rows if r.get("success")]
    arm = bool(ok) and "endpoint_std_pred_x_m" in ok[0]

    def spread(r, kind):  # the arm's end-point std (mm), else the final state's total std
        if arm:
            x, y = r.get(f"endpoint_std_{kind}_x_m"), r.get(f"endpoint_std_{kind}_y_m")
            return None if x is None else math.hypot(x, y) * 1e3
        v = r.get(f"final_var_{kind}")
        return None if v is None else math.sqrt(max(v, 0.0))

    spread_label = "end-point std √(σx² + σy²) (mm)" if arm else "final std √tr P(T) (state units)"

    def mc_bars(ax, xs, pts, labelled=True, **kw):  # Monte Carlo points with ±1 standard error of a std
        n = max(sweep.samples, 2)
        mc = [spread(r, "mc") for r in pts]
        ax.errorbar(xs, mc, yerr=[m / math.sqrt(2 * (n - 1)) for m in mc], fmt="s", ms=3,
                    capsize=2, label=f"Monte Carlo ({n} samples, ±1 s.e.)" if labelled else None, **kw)
    if "q_var" in sweep.axes and ok and "cost.variance" in ok[0]:
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        pts = sorted(ok, key=lambda r: r["q_var"])
        var = [spread(r, "pred") for r in pts]
        eff = [r["effort"] for r in pts]
        ax.plot(eff, var, "o-", label="predicted")
        if all(spread(r, "mc") is not None for r in pts):
            mc_bars(ax, eff, pts)  # standard error of a std from n samples: std / sqrt(2 (n - 1))
        for r, e, v in zip(pts, eff, var):
            ax.annotate(f"{r['q_var']:.0e}", (e, v), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("effort ∫ uᵀu dt (control² s)")
        ax.set_ylabel(spread_label)
        ax.set_title("effort–variance trade-off over q_var")
        figs.append(_save(plt, fig, ax, out / "pareto_qvar.png"))
    if "T" in sweep.axes and ok:
        fig, ax = plt.subplots(figsize=(6.5, 4.6))
        # one line per value of the grid's other axes (e.g. the noise model and q_var)
        others = [a for a in sweep.axes if a != "T" and len({repr(r.get(a)) for r in ok}) > 1]
        groups: dict = {}
        for r in ok:
            groups.setdefault(tuple(r.get(a) for a in others), []).append(r)
        if any(len(g) < 2 for g in groups.values()):  # not a product grid: one line
            others, groups = [], {(): ok}
        for i, (key, rows_) in enumerate(sorted(groups.items(), key=lambda kv: str(kv[0]))):
            pts = sorted(rows_, key=lambda r: r["T"])
            name = ", ".join(f"{a} = {v:g}" if isinstance(v, (int, float)) else f"{a} = {v}"
                             for a, v in zip(others, key))
            colour = f"C{i % 10}"
            ax.plot([r["T"] for r in pts], [spread(r, "pred") for r in pts], "o-", color=colour,
                    label=f"{name}: predicted" if name else "predicted")
            if all(spread(r, "mc") is not None for r in pts):
                mc_bars(ax, [r["T"] for r in pts], pts, labelled=i == 0, color=colour)
        ax.set_xlabel("movement time T (s)")
        ax.set_ylabel(spread_label)
        ax.set_title("precision against movement time")
        figs.append(_save(plt, fig, ax, out / "std_vs_T.png"))
    if "g" in sweep.axes and any(r.get("label") in ("left", "right") for r in rows):
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        for side in ("right", "left"):
            pts = sorted([r for r in ok if r.get("label") == side], key=lambda r: r["g"])
            ax.plot([r["g"] for r in pts], [r["cost"] for r in pts], "o-", ms=3, label=f"{side} target")
        right = {r["g"]: r["cost"] for r in ok if r.get("label") == "right"}
        left = {r["g"]: r["cost"] for r in ok if r.get("label") == "left"}
        gs = [g for g in sorted(right) if g in left]
        d = [right[g] - left[g] for g in gs]
        for (g0, d0), (g1, d1) in zip(zip(gs, d), zip(gs[1:], d[1:])):
            if d0 <= 0 < d1:  # the costs cross between g0 and g1: linear interpolation
                gx = g0 + (g1 - g0) * (-d0) / (d1 - d0)
                ax.axvline(gx, color="k", ls="--", lw=0.8,
                           label=f"switch to the left target at g ≈ {gx:.3f}")
                break
        ax.set_xlabel("noise magnitude g")
        ax.set_ylabel("optimal cost")
        ax.set_title("spider: cost of each target against the noise")
        figs.append(_save(plt, fig, ax, out / "spider_cost_vs_g.png"))
    return figs
