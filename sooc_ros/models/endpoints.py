"""Statistics of where a model's movements end, for any model (models.base.Model's endpoint
hooks): the point a model reports (the arm's hand; else its positions), its predicted and Monte
Carlo spread, the hit rate, and the values of the controls (Model.controls_report).

Keys carry the model's ``endpoint_unit`` (the arm: ``endpoint_std_mc_m``); a model without one
reports ``endpoint_std_mc`` in its positions' units.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .base import Model, ModelError, call_hook, state_split

__all__ = ["key", "axes", "endpoints", "predicted_std", "endpoint_stats", "controls_values", "effort", "mean_values"]


def key(model: Model, name: str) -> str:
    """name with the model's endpoint unit (endpoint_std_mc -> endpoint_std_mc_m for the arm)."""
    return f"{name}_{model.endpoint_unit}" if model.endpoint_unit else name


def axes(model: Model, task: Any, context: Any, system) -> list:
    """Names of the reported point's coordinates: x, y, z of a model's end point (e0, e1, ... past
    three), else its positions' state names."""
    if model.endpoint is None:
        return [system.state_names[i] for i in _positions(model, system.n)]
    d = endpoints(model, task, context, np.zeros(system.n)).shape[-1]
    return list("xyz")[:d] if d <= 3 else [f"e{i}" for i in range(d)]


def _positions(model: Model, n: int) -> list:
    return list(state_split(model, n)[0]) or list(range(n))


def endpoints(model: Model, task: Any, context: Any, X) -> np.ndarray:
    """The reported point of states X (..., n): the model's endpoint, else its positions."""
    X = np.asarray(X, float)
    if model.endpoint is None:
        return X[..., _positions(model, X.shape[-1])]
    out = np.asarray(call_hook(model.name, "endpoint", model.endpoint, task, context, X), float)
    if out.shape[:-1] != X.shape[:-1]:
        raise ModelError(f"model {model.name!r}: its endpoint of states {X.shape} has shape {out.shape}")
    return out


def predicted_covariance(model: Model, task: Any, context: Any, m, P) -> np.ndarray:
    """The reported point's covariance predicted from a state's mean m (n,) and covariance P."""
    m, P = np.asarray(m, float), np.asarray(P, float)
    if model.endpoint_covariance is None:
        pos = _positions(model, m.shape[0])
        return P[np.ix_(pos, pos)]
    return np.asarray(call_hook(model.name, "endpoint_covariance", model.endpoint_covariance,
                                task, context, m, P), float)


def predicted_std(model: Model, task: Any, context: Any, m, P) -> np.ndarray:
    """Per-axis std of the reported point predicted from a state's mean m (n,) and covariance P."""
    return np.sqrt(np.clip(np.diag(predicted_covariance(model, task, context, m, P)), 0, None))


def propagation_check(model: Model, task: Any, context: Any, system, plan) -> dict:
    """How far the plan is from where its propagation holds (core.validity): the reported point's
    std at T by the cubature rule beside the plan's, their covariances' relative distance
    (``propagation_mismatch``), the smallest eigenvalue of the plan's covariance along the plan,
    and ``propagation_warning`` (a sentence, "" when neither exceeds its bound)."""
    from ..core.validity import MISMATCH_WARN, cubature_moments

    means, covs = cubature_moments(system, plan)
    C_plan = predicted_covariance(model, task, context, plan.mean[-1], plan.cov[-1])
    C_cub = predicted_covariance(model, task, context, means[-1], covs[-1])
    mismatch = float(np.linalg.norm(C_plan - C_cub) / max(np.linalg.norm(C_cub), 1e-300))
    min_eig = float(min(np.linalg.eigvalsh(0.5 * (P + P.T)).min() for P in plan.cov))
    scale = max(float(np.abs(np.diagonal(plan.cov, axis1=1, axis2=2)).max()), 1e-300)
    warning = []
    if min_eig < -1e-9 * scale:
        warning.append(f"the predicted covariance is indefinite (smallest eigenvalue {min_eig:.3g})")
    if mismatch > MISMATCH_WARN:
        warning.append(f"the end point's predicted covariance is {mismatch:.0%} from a sigma-point "
                       f"propagation of the same controls (bound {MISMATCH_WARN:.0%}): the first-order "
                       "prediction may not hold at this spread (Monte Carlo trials check it)")
    return {key(model, "endpoint_std_cubature"): np.sqrt(np.clip(np.diag(C_cub), 0, None)).tolist(),
            "propagation_mismatch": mismatch, "min_cov_eigenvalue_path": min_eig,
            "propagation_warning": "; ".join(warning)}


def endpoint_stats(model: Model, task: Any, context: Any, x_T, target, radius: float) -> dict:
    """Monte Carlo statistics of final states x_T (S, n) against the target point (the reported
    point's coordinates): mean, std, the mean's error, the fraction within radius."""
    ends = endpoints(model, task, context, x_T)
    target = np.asarray(target, float)
    return {key(model, "endpoint_mean"): ends.mean(0).tolist(),
            key(model, "endpoint_std_mc"): ends.std(0, ddof=1).tolist(),
            key(model, "endpoint_mean_error"): float(np.linalg.norm(ends.mean(0) - target)),
            "hit_rate": float(np.mean(np.linalg.norm(ends - target, axis=1) <= radius)),
            key(model, "hit_radius"): float(radius)}


def effort(u, dt: float) -> float:
    """Integral of u^T u over a movement (piecewise constant u), in control units^2 s."""
    return float(np.sum(np.asarray(u, float) ** 2) * dt)


def controls_values(model: Model, task: Any, context: Any, mean, u) -> dict:
    """The model's controls_report of one movement (its states mean (N+1, n), controls u (N, m)),
    {} if it has none."""
    if model.controls_report is None:
        return {}
    out = call_hook(model.name, "controls_report", model.controls_report, task, context,
                    np.asarray(mean, float), np.asarray(u, float))
    if not isinstance(out, dict):
        raise ModelError(f"model {model.name!r}: its controls_report returned a {type(out).__name__}, expected a dict")
    return out


def mean_values(rows: list) -> dict:
    """The mean over movements of each value of their controls_values (numbers and lists)."""
    if not rows:
        return {}
    return {k: (np.mean([r[k] for r in rows], axis=0).tolist() if isinstance(rows[0][k], (list, tuple))
                else float(np.mean([r[k] for r in rows]))) for k in rows[0]}
