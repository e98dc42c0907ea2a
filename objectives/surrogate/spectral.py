"""The linear stability margin: the closed loop's spectral radius and its exact
derivative with respect to the realization (the mathematics: ``docs/surrogate.md``)."""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from objectives import benchmark as bm
from objectives import constraints
from objectives.controller import AnyController
from objectives.plant import N_STATES, Slope
from objectives.sensors import loop_of
from objectives.surrogate.realizations import realization_size

__all__ = ["spectral_radius_and_gradient"]


def spectral_radius_and_gradient(parameters: tuple[float, ...],
                                 controller: AnyController,
                                 slope: Slope, gain: float = 1.0,
                                 delay_samples: int = bm.DELAY_SAMPLES,
                                 gradient: bool = True) -> tuple[float, np.ndarray | None]:
    """Spectral radius of :func:`objectives.constraints.closed_loop_matrix` and
    its derivative with respect to :func:`realization`.

    The closed loop is affine in the realization, so with the dominant
    eigenvalue ``lambda`` and its right and left eigenvectors ``v, w``,
    ``d lambda / d M_ab = conj(w_a) v_b / (w^H v)`` and ``d rho = Re(conj(lambda)
    d lambda) / rho`` (exact where the dominant eigenvalue, or pair, is simple).
    A sensor with direct feedthrough from the torque (``y = Cy x + Dy u``;
    neither the motor angle nor the tool acceleration has any: u drives the
    motor alone) puts ``C`` and ``D`` into its delay line's first row as well.
    """
    sensors = loop_of(controller.sensors)
    k = len(sensors)
    n_real = realization_size(controller.order, k)
    M = constraints.closed_loop_matrix(parameters, controller, slope, gain, delay_samples)
    if not np.all(np.isfinite(M)):
        return math.inf, np.full(n_real, np.nan) if gradient else None
    if not gradient:
        return float(np.max(np.abs(np.linalg.eigvals(M)))), None
    eigenvalues, left, right = scipy.linalg.eig(M, left=True, right=True)
    i = int(np.argmax(np.abs(eigenvalues)))
    lam, w, v = eigenvalues[i], left[:, i], right[:, i]
    G = np.outer(np.conj(w), v) / (np.conj(w) @ v)           # d lambda / d M
    nx, d, nc = N_STATES, delay_samples, controller.order
    xc = slice(nx + k * d, nx + k * d + nc)
    measured = [nx + j * d + d - 1 for j in range(k)]        # the read tap of each line
    _, gamma = constraints.discrete_plant(parameters, slope)
    dA = G[xc, xc]                                             # d lambda / d A_ij
    dB = np.column_stack([-G[xc, m] for m in measured])        # d lambda / d B_ij
    dC = gain * (gamma @ G[:nx, xc])
    dD = np.array([-gain * (gamma @ G[:nx, m]) for m in measured])
    for j, sensor in enumerate(sensors):
        _, Dy = constraints.linear_output(parameters, sensor.output, slope)
        if Dy:                     # line j's input row: Dy u = Dy gain (C xc - sum D_i y_i)
            first = nx + j * d
            dC = dC + gain * Dy * G[first, xc]
            dD = dD - gain * Dy * G[first, measured]
    dlam = np.concatenate([dA.ravel(order="F"), dB.ravel(order="F"), dC, dD])
    rho = abs(lam)
    return float(rho), np.real(np.conj(lam) * dlam) / rho
