"""Composed stage kernels: the interval step and its exact derivatives as a CasADi MX graph of small
generated functions, for dynamics whose expanded (SX) derivatives are too large to compile.

The expanded kernels (core.kernels) differentiate the whole RK4 step of the moment ODE as one
scalar expression graph: for dense rigid-body dynamics its Hessian holds the third derivatives of
f, unrolled once per direction, and its C grows far faster than the dynamics' own (docs/models.md
has the figures). Here the step is an MX graph that calls one small function of the model,
fAG(x, u, t, p) -> (f, df/dx, G G^T), four times (the RK4 stages) and does the covariance algebra
A P + P A^T + G G^T as dense matrix products. Its derivatives are taken on that graph in one sweep
over all directions that calls the model's function's one-direction derivatives once per
direction, so the generated code holds fAG, one forward and one reverse derivative of it and one
forward-over-reverse derivative, whatever the number of directions, and the nominal values are
shared by all directions.

Which directions are needed follows from the structure of the propagations this serves
(``linear`` and ``taylor1``): the mean does not depend on P and the covariance ODE is linear in P,
so the Lagrangian's Hessian has no (P, P) block, and its columns along the mean and control
directions give every non-zero (the (P, mean) blocks by symmetry). The Jacobian's mean and control
columns are the same directional derivatives; its P columns come from one MX Jacobian in which the
model's function is not differentiated at all (its seeds are structurally zero). :func:`composable`
checks the problem for it, and :func:`composed_kernels` the Hessian's sparsity.

The arithmetic is the expanded step's (same RK4 stages, same products), so both kinds of kernel
return the same numbers to rounding; test_composed checks that against the expanded kernels and
finite differences.
"""
from __future__ import annotations

from typing import Optional

import casadi as ca
import numpy as np

from .errors import InvalidProblem
from .integrate import rk4, rk4_congruent, rk4_midpoint
from .covariance import _triu_indices, mean_diagonal, n_vech, unvech
from .params import call_with_params, layout, split
from .problem import Problem

__all__ = ["composable", "composed_kernels", "model_function", "COMPOSED_PROPAGATIONS"]

COMPOSED_PROPAGATIONS = ("linear", "taylor1")
# the model's functions are differentiated one direction at a time: a sweep over k directions
# calls the one-direction derivative k times (its C once) and shares the nominal values
ONE_DIRECTION = {"cse": True, "max_num_dir": 1}


def model_function(problem: Problem) -> ca.Function:
    """fAG(x, u, t, p_system) -> (f, df/dx, G G^T): what the composed step calls (eq. 17)."""
    s = problem.system
    x, u, t = ca.SX.sym("x", s.n), ca.SX.sym("u", s.m), ca.SX.sym("t")
    ps = ca.SX.sym("p", int(s.default_parameter_vector().size))
    f = s.f_p(x, u, t, ps)
    G = s.G_p(x, u, t, ps)
    return ca.Function("fAG", [x, u, t, ps], [f, s.jacobian_x()(x, u, t, ps), G @ G.T], ONE_DIRECTION)


def drift_function(problem: Problem) -> ca.Function:
    """f(x, u, t, p_system) -> f alone (the midpoint step's mean stages)."""
    s = problem.system
    x, u, t = ca.SX.sym("x", s.n), ca.SX.sym("u", s.m), ca.SX.sym("t")
    ps = ca.SX.sym("p", int(s.default_parameter_vector().size))
    return ca.Function("f", [x, u, t, ps], [s.f_p(x, u, t, ps)], ONE_DIRECTION)


def composable(problem: Problem) -> Optional[str]:
    """None when the composed kernels serve ``problem``, else why not: the propagation must keep
    the mean independent of P and the covariance ODE linear in P, and no running-cost term may be
    curved in P (then the stage Hessian has no (P, P) block)."""
    if problem.propagation not in COMPOSED_PROPAGATIONS:
        return f"propagation {problem.propagation!r} (composed kernels serve {COMPOSED_PROPAGATIONS})"
    n, m = problem.system.n, problem.system.m
    zs, u, t = ca.SX.sym("z", n + n_vech(n)), ca.SX.sym("u", m), ca.SX.sym("t")
    lay = layout(problem.all_parameters)
    pd = split(ca.SX.sym("p", sum(sz for _, sz in lay.values())), lay)
    for name, fn in problem.cost_terms("running").items():
        term = ca.SX(call_with_params(fn, (zs[:n], unvech(zs[n:], n), u, t), pd))
        if ca.jacobian_sparsity(ca.gradient(term, zs[n:]), zs[n:]).nnz():
            return f"running cost {name!r} is curved in the covariance"
    return None


def _vech_maps(n: int):
    tri = _triu_indices(n)
    pos = {ij: k for k, ij in enumerate(tri)}
    full = [pos[(min(i, j), max(i, j))] for j in range(n) for i in range(n)]  # column-major
    half = [j * n + i for (i, j) in tri]
    return full, half


def _gather(sp: ca.Sparsity, dense: ca.MX) -> ca.MX:
    """The entries of a dense MX at the non-zeros of sp (sp's shape is dense's)."""
    r, c = sp.get_triplet()
    idx = (np.asarray(c, int) * sp.size1() + np.asarray(r, int)).tolist()
    return ca.MX(sp, dense.nz[idx] if idx else ca.MX(0, 1))


def composed_kernels(problem: Problem, substeps: int, path_fn: ca.Function) -> tuple[dict, dict]:
    """({'stage', 'stage_jac', 'stage_hess'}, {'Jz', 'Jh', 'Hs'}): MX functions with the signatures
    of the expanded kernels (core.kernels' docstring) and the sparsities of their derivative
    outputs. path_fn(z, u, t, p) -> h_path (SX, the path constraints)."""
    pb, s = problem, problem.system
    n, m = s.n, s.m
    nv = n_vech(n)
    nz = n + nv
    lay = layout(pb.all_parameters)
    npar = sum(sz for _, sz in lay.values())
    n_user = sum(v.size for v in pb.parameters.values())
    full, half = _vech_maps(n)

    fAG = model_function(pb)
    u, t = ca.SX.sym("u", m), ca.SX.sym("t")
    # the running-cost integrands, each a function of (m, P, u, t)
    zs, p = ca.SX.sym("z", nz), ca.SX.sym("p", npar)
    pd = split(p, lay)
    running = pb.cost_terms("running")
    terms = [ca.SX(call_with_params(fn, (zs[:n], unvech(zs[n:], n), u, t), pd)) for fn in running.values()]
    nl = len(terms)
    integrand = ca.Function("integrand", [zs, u, t, p], [ca.vertcat(*terms) if nl else ca.SX(0, 1)],
                            ONE_DIRECTION)
    path = ca.Function("path", [zs, u, t, p], [path_fn(zs, u, t, p)], ONE_DIRECTION)

    Zm, ZP = ca.MX.sym("zm", n), ca.MX.sym("zP", nv)
    U, T, H, Pv = ca.MX.sym("u", m), ca.MX.sym("t"), ca.MX.sym("h"), ca.MX.sym("p", npar)
    PS = Pv[n_user:]

    if pb.covariance_step in ("congruent", "midpoint"):
        extra = {}
        if pb.covariance_step == "midpoint":
            f_only = drift_function(pb)
            extra["drift"] = lambda mm, PP, tt: f_only(mm, U, tt, PS)
        step = rk4_congruent if pb.covariance_step == "congruent" else rk4_midpoint
        mn, Pn, q = step(lambda mm, PP, tt: fAG(mm, U, tt, PS),
                         (lambda mm, PP, tt: integrand(ca.vertcat(mm, ca.vec(PP)[half]), U, tt, Pv))
                         if nl else None, Zm, ca.reshape(ZP[full], n, n), T, H, substeps, **extra)
        zn = ca.vertcat(mn, ca.vec(Pn)[half])
        l = ca.sum1(q) if nl else ca.MX(0)
    else:
        def ode(zz, tt):
            fv, A, Q = fAG(zz[:n], U, tt, PS)
            AP = ca.mtimes(A, ca.reshape(zz[n:][full], n, n))
            dz = ca.vertcat(fv, ca.vec(AP + AP.T + Q)[half])
            return ca.vertcat(dz, integrand(zz, U, tt, Pv)) if nl else dz

        y = rk4(ode, ca.vertcat(Zm, ZP, ca.MX.zeros(nl)), T, H, substeps, nz)
        zn = y[:nz]
        l = ca.sum1(y[nz:]) if nl else ca.MX(0)
    hp = path(ca.vertcat(Zm, ZP), U, T, Pv)
    nh = hp.shape[0]
    inner = [Zm, ZP, U, T, H, Pv]
    zu = ca.vertcat(Zm, ZP, U)
    lam, mu, sig = ca.MX.sym("lam", nz), ca.MX.sym("mu", nh), ca.MX.sym("sigma")
    lag = sig * l - ca.dot(lam, zn) + (ca.dot(mu, hp) if nh else 0)
    grad = ca.gradient(lag, zu)
    sparsity = {"Jz": ca.jacobian_sparsity(zn, zu), "Jh": ca.jacobian_sparsity(hp, zu),
                "Hs": ca.triu(ca.jacobian_sparsity(grad, zu)) + mean_diagonal(n, nz + m)}
    r, c = sparsity["Hs"].get_triplet()
    r, c = np.asarray(r, int), np.asarray(c, int)
    if np.any((r >= n) & (r < nz) & (c >= n) & (c < nz)):
        raise InvalidProblem("composed kernels: the stage Hessian has a (P, P) block")
    mu_dirs = list(range(n)) + list(range(nz, nz + m))  # mean and control directions in (z, u)
    D = np.zeros((nz + m, len(mu_dirs)))
    D[mu_dirs, np.arange(len(mu_dirs))] = 1.0
    seeds = ca.DM(D)

    # Jacobian: its mean and control columns in one forward sweep, its P columns by one MX
    # Jacobian (the model's functions get zero seeds there and are not differentiated)
    Jmu = ca.jtimes(zn, zu, seeds)
    JP = ca.densify(ca.jacobian(zn, ZP))
    Jfull = ca.horzcat(Jmu[:, :n], JP, Jmu[:, n:])
    Jh = ca.jacobian(hp, zu) if nh else ca.MX(0, nz + m)

    # Hessian of the stage Lagrangian: its mean and control columns, forward over reverse
    C = ca.jtimes(grad, zu, seeds)  # (nz + m) x |mu_dirs|
    col_of = {j: k for k, j in enumerate(mu_dirs)}
    r, c = sparsity["Hs"].get_triplet()
    idx = []
    for i, j in zip(r, c):  # entry (i, j), i <= j: column j when it is a direction, else row i's
        idx.append(col_of[j] * (nz + m) + i if j in col_of else col_of[i] * (nz + m) + j)
    Hs = ca.MX(sparsity["Hs"], C.nz[idx] if idx else ca.MX(0, 1))

    z = ca.MX.sym("z", nz)
    outer = [z, U, T, H, Pv]
    split_in = [z[:n], z[n:], U, T, H, Pv]
    names = ["z", "u", "t", "h", "p"]
    stage_in = ca.Function("stage_in", inner, [zn, l, hp])
    jac_in = ca.Function("stage_jac_in", inner, [_gather(sparsity["Jz"], Jfull),
                                                  _gather(sparsity["Jh"], ca.densify(Jh))])
    hess_in = ca.Function("stage_hess_in", inner + [lam, mu, sig], [Hs])
    return {
        "stage": ca.Function("stage", outer, list(stage_in(*split_in)), names, ["z_next", "l", "h_path"]),
        "stage_jac": ca.Function("stage_jac", outer, list(jac_in(*split_in))),
        "stage_hess": ca.Function("stage_hess", outer + [lam, mu, sig], [hess_in(*split_in, lam, mu, sig)]),
    }, sparsity
