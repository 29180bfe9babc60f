"""Drawing helpers shared by `sooc analyze` and `sooc reproduce` (matplotlib, Agg)."""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..core.montecarlo import sample_statistics
from ..models import arm6


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ellipse(ax, center, cov, color, nsig: float = 2.0, lw: float = 0.8) -> None:
    from ..scene import ellipse_points

    pts = ellipse_points(center, cov, nsig, 60)
    ax.plot(pts[:, 0], pts[:, 1], color=color, lw=lw)


def hand_paths(ax, arm: arm6.Arm6, mean: Optional[np.ndarray], cov: Optional[np.ndarray],
               paths: Optional[np.ndarray], target=None, radius: float = 0.01, title: str = "") -> None:
    """Trials (grey), their mean (black), predicted mean (red) with 2-sigma ellipses, target (blue)."""
    if paths is not None and len(paths):
        for x in paths:
            h = arm.hand_np(x[:, :2])
            ax.plot(h[:, 0], h[:, 1], color="0.6", lw=0.4, alpha=0.5)
        hm = arm.hand_np(sample_statistics(paths)[0][:, :2])
        ax.plot(hm[:, 0], hm[:, 1], "k", lw=2, label="Monte Carlo mean")
    if mean is not None:
        hp = arm.hand_np(mean[:, :2])
        ax.plot(hp[:, 0], hp[:, 1], "r", lw=1.5, label="predicted mean")
        if cov is not None:
            K = len(mean)
            for k in sorted(set(range(0, K, max(1, K // 10))) | {K - 1}):
                ellipse(ax, hp[k], arm.hand_covariance(mean[k, :2], cov[k][:2, :2]), "r")
    if target is not None:
        th = np.linspace(0, 2 * np.pi, 60)
        ax.plot(target[0] + radius * np.cos(th), target[1] + radius * np.sin(th), "b", lw=1.5,
                label=f"target ({radius * 1e3:.0f} mm)")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=title or "hand paths (2-sigma ellipses)")
    ax.axis("equal")
    ax.legend(fontsize=7, loc="lower right")


def speed_profiles(ax, arm: arm6.Arm6, t: np.ndarray, mean: Optional[np.ndarray],
                   paths: Optional[np.ndarray]) -> None:
    if paths is not None and len(paths):
        speeds = np.array([np.linalg.norm(arm.hand_velocity_np(x), axis=1) for x in paths])
        for s in speeds:
            ax.plot(t, s, color="0.6", lw=0.4, alpha=0.5)
        ax.plot(t, speeds.mean(0), "k", lw=2, label="Monte Carlo mean")
    if mean is not None:
        ax.plot(t, np.linalg.norm(arm.hand_velocity_np(mean), axis=1), "r", lw=1.5, label="predicted")
    ax.set(xlabel="t (s)", ylabel="hand speed (m/s)", title="speed profiles")
    ax.legend(fontsize=7)


def controls(ax, t: np.ndarray, u: np.ndarray, names) -> None:
    for j, name in enumerate(names):
        ax.step(t, np.append(u[:, j], u[-1, j]), where="post", label=name)
    ax.set(xlabel="t (s)", ylabel="activation", title="open-loop controls")
    ax.legend(fontsize=6)


def variances(ax, t: np.ndarray, cov: Optional[np.ndarray], paths: Optional[np.ndarray]) -> None:
    for i, name in enumerate(("shoulder", "elbow")):
        style = "-" if i == 0 else "--"
        if paths is not None and len(paths) > 1:
            ax.plot(t, sample_statistics(paths)[1][:, i, i], "k" + style, label=f"MC var {name}")
        if cov is not None:
            ax.plot(t, cov[:, i, i], "r" + style, label=f"predicted var {name}")
    ax.set(xlabel="t (s)", ylabel="joint-angle variance (rad^2)", title="predicted vs Monte Carlo variance")
    ax.legend(fontsize=7)


def stiffness_ellipses(ax, arm: arm6.Arm6, mean: np.ndarray, u: np.ndarray, color="tab:purple",
                       nodes: int = 7, scale: Optional[float] = None, label: str = "") -> None:
    """Hand-stiffness ellipses along the predicted path (Mussa-Ivaldi): at each of `nodes` nodes
    the ellipse {K_x e : |e| = 1} scaled by `scale` m per N/m (default: the stiffest axis drawn
    3 cm long), centred on the hand."""
    from ..scene import ellipse_points

    imp = arm6.impedance(arm, mean, u)
    hand = arm.hand_np(mean[:, :2])
    if scale is None:
        scale = 0.03 / max(1e-9, float(np.abs(np.linalg.eigvalsh(
            0.5 * (imp.hand_stiffness + np.swapaxes(imp.hand_stiffness, 1, 2)))).max()))
    ax.plot(hand[:, 0], hand[:, 1], color="0.4", lw=1)
    K = len(mean)
    for i, k in enumerate(sorted(set(np.linspace(0, K - 1, nodes).round().astype(int).tolist()))):
        S = 0.5 * (imp.hand_stiffness[k] + imp.hand_stiffness[k].T)
        pts = ellipse_points(hand[k], (S * scale) @ (S * scale), nsig=1.0)  # axes = eigenvalues * scale
        ax.plot(pts[:, 0], pts[:, 1], color=color, lw=1.2, label=label if i == 0 else None)
    ax.set(xlabel="x (m)", ylabel="y (m)",
           title=f"hand stiffness ellipses (1 mm per {1e-3 / scale:.0f} N/m)")
    ax.axis("equal")


def stiffness_over_time(ax, arm: arm6.Arm6, t: np.ndarray, mean: np.ndarray, u: np.ndarray) -> None:
    """Eigenvalues of the hand stiffness (N/m) and of the joint stiffness (N m/rad) over time."""
    imp = arm6.impedance(arm, mean, u)
    sym = lambda M: 0.5 * (M + np.swapaxes(M, 1, 2))  # noqa: E731
    wh, wj = np.linalg.eigvalsh(sym(imp.hand_stiffness)), np.linalg.eigvalsh(sym(imp.joint_stiffness))
    ax.plot(t, wh[:, 0], "tab:purple", ls="--", label="hand, min (N/m)")
    ax.plot(t, wh[:, 1], "tab:purple", label="hand, max (N/m)")
    ax2 = ax.twinx()
    ax2.plot(t, wj[:, 0], "tab:green", ls="--", label="joint, min (N m/rad)")
    ax2.plot(t, wj[:, 1], "tab:green", label="joint, max (N m/rad)")
    ax.set(xlabel="t (s)", ylabel="hand stiffness eigenvalue (N/m)", title="stiffness over the movement")
    ax2.set_ylabel("joint stiffness eigenvalue (N m/rad)")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7)
