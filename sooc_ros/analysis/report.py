"""`sooc analyze BAG --out DIR`: each plan against its simulated trials: numbers, figures, report."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.montecarlo import compare, sample_statistics
from ..models import endpoints as E
from ..models.base import DEFAULT, get_model
from ..models.tasks import load_task
from . import figures as F
from .bagdata import RecordedPlan, read_bag_contents

REPORT_KEYS = ("stamp", "solve_time_s", "trials", "endpoint_std_pred_m", "endpoint_std_mc_m",
               "endpoint_mean_error_m", "hit_rate", "hit_radius_m", "cocontraction_index")


class Analysed:
    """The model a bag's plans were planned with (the default model, its task file, the model's
    file keys such as model_parameters over the file's): its end point and controls report give
    the numbers (models.endpoints), its context (the arm) draws the figures."""

    def __init__(self, files: Optional[dict] = None) -> None:
        model = get_model(DEFAULT)
        spec = load_task(model.task_file) if not files else _with_files(model, files)
        self.model, self.task, self.context = model, spec.task, spec.context

    def key(self, name: str) -> str:
        return E.key(self.model, name)

    def endpoint(self, x) -> np.ndarray:
        return E.endpoints(self.model, self.task, self.context, x)

    def stats(self, x_T, target, radius: float) -> dict:
        return E.endpoint_stats(self.model, self.task, self.context, x_T, target, radius)


def _with_files(model, files: dict):
    from ..models.tasks import model_task_file, task_spec

    cfg, path = model_task_file(model)
    return task_spec(model, {**cfg, **files}, path)


def plan_metrics(a: Analysed, p: RecordedPlan, hit_radius: float) -> dict:
    """Monte Carlo vs prediction for one recorded plan (the model's end point: the arm's hand, m)."""
    out = {"stamp": f"{p.stamp[0]}.{p.stamp[1]:09d}",
           "solve_time_s": p.status.get("solve_time_s"), "cost": p.status.get("cost"),
           "iterations": p.status.get("iterations"), "trials": len(p.trials),
           "N": int(p.u.shape[0]), "T_s": float(p.t[-1]),
           "effort": E.effort(p.u, float(p.t[1] - p.t[0])), a.key("hit_radius"): hit_radius}
    if p.mean is not None:
        out.update(E.controls_values(a.model, a.task, a.context, p.mean, p.u))
    if p.mean is not None and p.cov is not None:
        out[a.key("endpoint_std_pred")] = E.predicted_std(a.model, a.task, a.context, p.mean[-1], p.cov[-1]).tolist()
        target = np.asarray(p.status.get(a.key("target")) or a.endpoint(p.mean[-1]), float)
        out[a.key("target")] = target.tolist()
    if len(p.trials) >= 2 and p.mean is not None and p.cov is not None:
        paths = p.paths
        mean, cov = sample_statistics(paths)
        me, rel, final = compare(p.mean, p.cov, mean, cov)
        out.update({**a.stats(paths[:, -1], target, hit_radius),
                    "mean_error": me, "cov_rel_error_max": rel, "cov_rel_error_final": final})
    if p.summary.get("closed_loop") is True:
        out["replanning"] = replanning_metrics(a, p, out, hit_radius)
    return out


def replanning_metrics(a: Analysed, p: RecordedPlan, m: dict, hit_radius: float) -> dict:
    """A closed-loop batch side by side: the open-loop plan (predicted, and its trials under the
    same noise) against the trials re-planned from measured states; re-plan delays and misses."""
    s = p.summary
    std, pred = a.key("endpoint_std_mc"), a.key("endpoint_std_pred")
    target = np.asarray(m.get(a.key("target")) or a.endpoint(p.mean[-1]), float)
    controls = [k for k in E.controls_values(a.model, a.task, a.context, p.mean, p.u)] if p.mean is not None else []
    ol = {pred: m.get(pred), "effort": m["effort"], **{k: m.get(k) for k in controls}}
    if len(p.open_loop_trials) >= 2:
        ends = np.stack([p.open_loop_trials[i] for i in sorted(p.open_loop_trials)])[:, -1]
        st = a.stats(ends, target, hit_radius)
        ol.update({std: st[std], "hit_rate": st["hit_rate"], "trials": len(p.open_loop_trials)})
    rp = {std: m.get(std), "hit_rate": m.get("hit_rate"), "trials": len(p.trials),
          "effort": s.get("effort_replanned"), **{k: s.get(f"{k}_replanned") for k in controls}}
    keys = ("replans", "replans_applied", "replans_failed", "replies_missing", "deadline_misses",
            "replan_delay_s", "replan_period_s", "simulator_stalls", "deadline_misses_in_stalls")
    return {"open_loop": ol, "replanned": rp,
            "replan": {**{k: s.get(k) for k in keys}, "replans_at_deadline": p.replans_at_deadline}}


def in_stalls(replan: dict) -> str:
    """' (K during N simulator stalls)' where the simulator looked for stalls, else ''."""
    st = replan.get("simulator_stalls")
    if not isinstance(st, dict) or "count" not in st:
        return ""
    return (f" ({replan.get('deadline_misses_in_stalls')} during {st['count']} simulator stalls, "
            f"{st['total_s'] * 1e3:.0f} ms)")


def replan_figure(a: Analysed, p: RecordedPlan, metrics: dict, path: Path) -> Path:
    """End-point paths (the arm's hand) of the open-loop trials and of the re-planned ones (same
    noise), the target."""
    plt = F.pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    r = metrics["replanning"]
    for trials, colour, label in ((p.open_loop_trials, "tab:red", "open loop"), (p.trials, "tab:blue", "re-planned")):
        for j, i in enumerate(sorted(trials)[:F.MAX_DRAWN]):
            h = a.endpoint(trials[i])
            ax.plot(h[:, 0], h[:, 1], color=colour, lw=0.6, alpha=0.5,
                    label=f"{label} ({len(trials)} trials)" if j == 0 else None)
    tgt, rad = metrics.get("target_m"), metrics["hit_radius_m"]
    if tgt is not None:
        th = np.linspace(0, 2 * np.pi, 60)
        ax.plot(tgt[0] + rad * np.cos(th), tgt[1] + rad * np.sin(th), "k", lw=1, label=f"target ({rad * 1e3:.0f} mm)")
    std = lambda v: f"{np.hypot(*v) * 1e3:.2f} mm" if v else "n/a"  # noqa: E731
    d = r["replan"].get("replan_delay_s") or {}
    ax.set(xlabel="x (m)", ylabel="y (m)")
    ax.set_title((
        f"plan {metrics['stamp']}\nend-point std (|x, y|) {std(r['open_loop'].get('endpoint_std_mc_m'))} open loop, "
        f"{std(r['replanned'].get('endpoint_std_mc_m'))} re-planned\nre-plan delay median "
        f"{(d.get('median') or float('nan')) * 1e3:.1f} ms, max {(d.get('max') or float('nan')) * 1e3:.1f} ms, "
        f"{r['replan'].get('deadline_misses')} of {r['replan'].get('replans')} deadlines missed"
        f"{in_stalls(r['replan'])}, "
        f"{r['replan'].get('replans_at_deadline')} stopped at the deadline"), fontsize=9)
    ax.axis("equal")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plan_figure(a: Analysed, p: RecordedPlan, metrics: dict, path: Path) -> Path:
    """The plan against its trials: the drawings of analysis.figures, given the model's context
    (the arm: hand paths, speed, stiffness ellipses)."""
    arm = a.context
    plt = F.pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    paths = p.paths if p.trials else None
    F.hand_paths(axes[0, 0], arm, p.mean, p.cov, paths, metrics.get("target_m"), metrics["hit_radius_m"])
    F.speed_profiles(axes[0, 1], arm, p.t, p.mean, paths, p.cov)
    F.controls(axes[1, 0], p.t, p.u, p.muscle_names)
    F.variances(axes[1, 1], p.t, p.cov, paths)
    if p.mean is not None:
        F.stiffness_ellipses(axes[0, 2], arm, p.mean, p.u)
        F.stiffness_over_time(axes[1, 2], arm, p.t, p.mean, p.u)
    else:
        axes[0, 2].axis("off")
        axes[1, 2].axis("off")
    std = metrics.get("endpoint_std_mc_m")
    fig.suptitle(f"plan {metrics['stamp']}: {metrics['trials']} trials"
                 + (f", hit rate {metrics['hit_rate']:.2f}, end std MC {np.round(np.array(std) * 1e3, 1)} mm, "
                    f"pred {np.round(np.array(metrics['endpoint_std_pred_m']) * 1e3, 1)} mm" if std else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def analyze(bag: str | Path, out: str | Path, model_parameters: str = "",
            hit_radius: Optional[float] = None, figures: bool = True,
            max_figures: Optional[int] = None, progress: bool = False) -> dict:
    """Metrics of every plan into report.json and report.md first, then one figure per plan (at
    most max_figures) with a progress bar, then the report again with the figures' paths.
    A plan whose metrics or figure fail is reported with its error; the rest goes on."""
    bag, out = Path(bag), Path(out)
    if not bag.exists():
        raise ValueError(f"bag {str(bag)!r} not found")
    if max_figures is not None and max_figures < 0:
        raise ValueError(f"--max-figures must be >= 0, got {max_figures}")
    out.mkdir(parents=True, exist_ok=True)
    a = Analysed({"model_parameters": model_parameters} if model_parameters else None)
    contents = read_bag_contents(bag)
    rows = []
    for p in contents.plans:
        r = hit_radius if hit_radius is not None else float(p.summary.get("hit_radius_m", 0.01) or 0.01)
        try:
            m = plan_metrics(a, p, r)
        except Exception as exc:  # noqa: BLE001 - one odd plan must not cost the report
            m = {"stamp": f"{p.stamp[0]}.{p.stamp[1]:09d}", "trials": len(p.trials),
                 "error": f"{type(exc).__name__}: {exc}"[:300]}
        m.update(namespace=p.namespace or "/", plan=p.label)
        rows.append(m)
    report = {"bag": str(bag), "plans": rows, "reused_stamps": contents.reused_stamps,
              "skipped_messages": contents.skipped_count, "skipped": contents.skipped,
              "definitions": {**a.model.definitions,
                              "cov_rel_error_max": "max over t of ||P_mc - P||_F / ||P||_F",
                              "deadline miss": "a re-plan whose reply came later than the re-planning "
                                               "period after its measured state",
                              "stopped at the deadline": "a re-plan that had not converged at the "
                                                         "planner's replan_time_limit and was published "
                                                         "as its interior-point iterate (inside the "
                                                         "control bounds; a real-time iteration)"}}
    _write(out, report)  # the numbers are there before any figure is drawn
    todo = [] if not figures else list(zip(contents.plans, rows))[:max_figures]
    if todo:
        bar = _progress(len(todo), progress)
        for p, m in todo:
            if "error" not in m:
                name = "plan_" + p.label.replace(":", "_").replace("#", "_").replace(".", "_") + ".png"
                try:
                    m["figure"] = str(plan_figure(a, p, m, out / name))
                    if "replanning" in m:
                        m["replan_figure"] = str(replan_figure(a, p, m, out / ("replan_" + name)))
                except Exception as exc:  # noqa: BLE001
                    m["figure_error"] = f"{type(exc).__name__}: {exc}"[:300]
            bar.update(1)
        bar.close()
        _write(out, report)
    return report


def _progress(total: int, show: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="figures", unit="plan", disable=not show)


def _write(out: Path, report: dict) -> None:
    for name, text in (("report.json", json.dumps(report, indent=2)), ("report.md", markdown(report))):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)  # a reader never sees half a report


def _fmt(v, scale=1.0, nd=2):
    if v is None:
        return "-"
    if isinstance(v, (list, tuple)):
        return " / ".join(f"{x * scale:.{nd}f}" for x in v)
    return f"{v * scale:.{nd}f}" if isinstance(v, (int, float)) else str(v)


def markdown(report: dict) -> str:
    lines = [f"# SOOC analysis of `{report['bag']}`", "",
             "| plan stamp | solve (s) | trials | end std pred (mm, x/y) | end std MC (mm, x/y) | "
             "end mean error (mm) | hit rate | co-contraction |", "|---|---|---|---|---|---|---|---|"]
    for r in report["plans"]:
        lines.append(f"| {r.get('plan', r['stamp'])} | {_fmt(r.get('solve_time_s'), nd=3)} | {r['trials']} | "
                     f"{_fmt(r.get('endpoint_std_pred_m'), 1e3, 1)} | {_fmt(r.get('endpoint_std_mc_m'), 1e3, 1)} | "
                     f"{_fmt(r.get('endpoint_mean_error_m'), 1e3, 1)} | {_fmt(r.get('hit_rate'))} | "
                     f"{_fmt(r.get('cocontraction_index'), nd=3)} |")
    cl = [r for r in report["plans"] if r.get("replanning")]
    if cl:
        lines += ["", "## Re-planned from measured states (closed-loop batches, same noise)", "",
                  "| plan | loop | end std MC (mm, x/y) | end std pred (mm) | hit rate | effort | "
                  "co-contraction | hand stiffness (N/m, min/max) | re-plan delay median/max (ms) | "
                  "deadline misses | stopped at the deadline |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in cl:
            q = r["replanning"]
            d = q["replan"].get("replan_delay_s") or {}
            for name in ("open_loop", "replanned"):
                x = q[name]
                extra = (f"{_fmt(d.get('median'), 1e3, 1)} / {_fmt(d.get('max'), 1e3, 1)} | "
                         f"{q['replan'].get('deadline_misses')} of {q['replan'].get('replans')}"
                         f"{in_stalls(q['replan'])} | "
                         f"{q['replan'].get('replans_at_deadline')}"
                         if name == "replanned" else " | | ")
                lines.append(f"| {r.get('plan', r['stamp'])} | {name.replace('_', ' ')} | "
                             f"{_fmt(x.get('endpoint_std_mc_m'), 1e3, 2)} | {_fmt(x.get('endpoint_std_pred_m'), 1e3, 2)} | "
                             f"{_fmt(x.get('hit_rate'))} | {_fmt(x.get('effort'), nd=3)} | "
                             f"{_fmt(x.get('cocontraction_index'), nd=3)} | {_fmt(x.get('hand_stiffness_mean_N_per_m'), nd=0)} | {extra} |")
    for r in report["plans"]:
        if r.get("error"):
            lines.append(f"\nPlan {r.get('plan', r['stamp'])} could not be analysed: {r['error']}")
    if report.get("reused_stamps"):
        lines.append("\nRe-used stamps (each occurrence is its own plan, numbered #k): "
                     + ", ".join(f"{u['namespace']} {u['stamp']} x{u['plans']}" for u in report["reused_stamps"]))
    if report.get("skipped_messages"):
        lines.append(f"\n{report['skipped_messages']} messages could not be read and were left out "
                     "(report.json `skipped` lists the first of them).")
    lines += ["", "Definitions:"] + [f"- **{k}**: {v}" for k, v in report["definitions"].items()]
    for r in report["plans"]:
        if r.get("figure"):
            lines.append(f"\n![plan {r['stamp']}]({Path(r['figure']).name})")
        if r.get("replan_figure"):
            lines.append(f"\n![re-planned {r['stamp']}]({Path(r['replan_figure']).name})")
    return "\n".join(lines) + "\n"
