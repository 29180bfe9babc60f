"""The interval integrator of the moment ODE: classical RK4 with u held, on SX or MX alike."""
from __future__ import annotations

from typing import Callable

__all__ = ["rk4"]


def rk4(ode: Callable, y, t, h, substeps: int, nz: int):
    """y after ``substeps`` RK4 steps of total length h from time t. ode(z, t) -> dy/dt, where
    z = y[:nz] is the state and the entries after it are quadratures (running-cost integrals)
    that the state's derivative does not depend on."""
    hh = h / substeps
    for i in range(substeps):
        tt = t + i * hh
        zz = y[:nz]
        k1 = ode(zz, tt)
        k2 = ode(zz + hh / 2 * k1[:nz], tt + hh / 2)
        k3 = ode(zz + hh / 2 * k2[:nz], tt + hh / 2)
        k4 = ode(zz + hh * k3[:nz], tt + hh)
        y = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y
