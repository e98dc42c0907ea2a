"""Resonances, antiresonances and frequency responses of a linearized plant.

Pure maths for ``python -m tuner plant`` (no figures): everything is derived
from :func:`objectives.plant.linearize` at a gear slope, so a plant file is
checked against the very model the tuner simulates.

* resonances: the complex eigenvalue pairs of ``A``;
* antiresonances: the complex transmission zeros of motor torque -> motor
  angle (the modes of the arm with the motor held still);
* frequency responses of motor torque -> motor angle and -> tool position;
* the spread (min, max) of every mode over many models.

Each mode ``lambda = -zeta w_n + j w_n sqrt(1 - zeta^2)`` is reported by two
frequencies: the natural frequency ``|lambda| / 2 pi`` (what a modal fit of a
measured frequency response gives, and what the command's table shows) and
the damped frequency ``Im(lambda) / 2 pi`` (the convention of
:func:`objectives.plant.resonance_frequencies_hz` and of BENCHMARK.md §1's
check values); they differ by the factor ``sqrt(1 - zeta^2)``, about 1 % for
the benchmark's most damped mode.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import control
import numpy as np
from scipy.optimize import linear_sum_assignment

from objectives.constraints import GEAR_SLOPES
from objectives.linear_analysis import FrequencyResponse, frequency_response
from objectives.plant import Slope, linearize

__all__ = ["MODE_KINDS", "OUTPUT_UNITS", "SLOPES", "Mode", "ModeSpread", "antiresonances",
           "frequency_responses", "modes", "resonances", "spread"]

ModeKind = Literal["resonance", "antiresonance"]
MODE_KINDS: tuple[ModeKind, ...] = ("resonance", "antiresonance")
SLOPES: tuple[Slope, ...] = GEAR_SLOPES   # the slopes the stability check linearizes at
#: The responses of :func:`frequency_responses` and their units per Nm of motor torque.
OUTPUT_UNITS = {"motor_angle": "rad", "tool_position": "m"}


@dataclass(frozen=True)
class Mode:
    """One lightly damped mode of a linearized plant at one gear slope.

    ``index`` counts the modes of its kind from 1, by ascending natural
    frequency; ``natural_hz = |lambda| / 2 pi``, ``damped_hz = Im(lambda) / 2 pi``
    and ``damping = -Re(lambda) / |lambda|`` (the damping ratio zeta).
    """

    kind: ModeKind
    slope: Slope
    index: int
    natural_hz: float
    damped_hz: float
    damping: float


@dataclass(frozen=True)
class ModeSpread:
    """The range of one mode (kind, slope, index) over ``models`` models.

    ``natural_hz`` and ``damping`` are ``(min, max)``. A model with fewer
    modes of this kind (one overdamped) does not count here.
    """

    kind: ModeKind
    slope: Slope
    index: int
    natural_hz: tuple[float, float]
    damping: tuple[float, float]
    models: int


def _modes(roots: np.ndarray, kind: ModeKind, slope: Slope) -> tuple[Mode, ...]:
    """The upper halves of the complex pairs among ``roots``, ascending in ``|lambda|``."""
    upper = sorted((complex(r) for r in roots if r.imag > 0), key=abs)
    return tuple(Mode(kind, slope, i, abs(r) / (2 * math.pi), r.imag / (2 * math.pi),
                      -r.real / abs(r)) for i, r in enumerate(upper, start=1))


def resonances(parameters: np.ndarray, slope: Slope) -> tuple[Mode, ...]:
    """The resonances at gear slope ``slope``: the complex eigenvalue pairs of ``A``.

    Parameters
    ----------
    parameters : numpy.ndarray
        A parameter vector in :data:`objectives.benchmark.PARAMETER_NAMES` order.
    slope : str
        ``"low"``, ``"mid"`` or ``"high"`` (:func:`objectives.plant.linearize`).
    """
    A = linearize(np.asarray(parameters, dtype=float), slope)[0]
    return _modes(np.linalg.eigvals(A), "resonance", slope)


def antiresonances(parameters: np.ndarray, slope: Slope) -> tuple[Mode, ...]:
    """The antiresonances at ``slope``: complex transmission zeros of torque -> motor angle.

    The zeros of ``(A, B, C, 0)`` of :func:`objectives.plant.linearize`, by
    python-control (the finite eigenvalues of the Rosenbrock pencil).
    """
    A, B, C, _, _ = linearize(np.asarray(parameters, dtype=float), slope)
    return _modes(control.ss(A, B, C, 0.0).zeros(), "antiresonance", slope)


def modes(parameters: np.ndarray, slope: Slope) -> tuple[Mode, ...]:
    """:func:`resonances`, then :func:`antiresonances`, at ``slope``."""
    return resonances(parameters, slope) + antiresonances(parameters, slope)


def _matched(found: Sequence[Mode], reference: Sequence[Mode] | None) -> list[tuple[int, Mode]]:
    """Each of ``found`` with the index of the ``reference`` mode of its kind it stands for.

    The assignment minimizes the summed distance in log natural frequency
    (:func:`scipy.optimize.linear_sum_assignment`): with as many modes as the
    reference it is the order by frequency; a model that lost a mode (one
    overdamped) keeps the others beside their own reference modes. Without a
    reference every mode keeps its own index.
    """
    if reference is None:
        return [(mode.index, mode) for mode in found]
    matched = []
    for kind in MODE_KINDS:
        ours = [m for m in found if m.kind == kind]
        theirs = [m for m in reference if m.kind == kind]
        if ours and theirs:
            cost = np.abs(np.log([[m.natural_hz] for m in ours])
                          - np.log([[r.natural_hz for r in theirs]]))
            matched += [(theirs[j].index, ours[i]) for i, j in zip(*linear_sum_assignment(cost))]
    return matched


def spread(parameter_vectors: Iterable[np.ndarray], slope: Slope,
           reference: Sequence[Mode] | None = None) -> tuple[ModeSpread, ...]:
    """Min and max of every mode's natural frequency and damping over the models.

    Parameters
    ----------
    parameter_vectors : iterable of numpy.ndarray
        The models' parameter vectors.
    slope : str
        The gear slope.
    reference : sequence of Mode, optional
        The modes to match against, e.g. the nominal model's :func:`modes` at
        ``slope`` (:func:`_matched`); by default a model's i-th mode of a kind
        counts as mode i (the two agree when no model lost a mode).

    Returns
    -------
    tuple of ModeSpread
        Ordered as :func:`modes` is; empty without models.
    """
    found: dict[tuple[ModeKind, int], list[Mode]] = {}
    for parameters in parameter_vectors:
        for index, mode in _matched(modes(parameters, slope), reference):
            found.setdefault((mode.kind, index), []).append(mode)
    return tuple(
        ModeSpread(kind, slope, index,
                   (min(m.natural_hz for m in group), max(m.natural_hz for m in group)),
                   (min(m.damping for m in group), max(m.damping for m in group)), len(group))
        for (kind, index), group in sorted(found.items(),
                                           key=lambda item: (MODE_KINDS.index(item[0][0]),
                                                             item[0][1])))


def frequency_responses(parameters: np.ndarray, slope: Slope,
                        f_hz: Sequence[float] | np.ndarray) -> dict[str, FrequencyResponse]:
    """Motor torque -> motor angle [rad/Nm] and -> tool position [m/Nm] at ``slope``.

    Returns
    -------
    dict
        ``{"motor_angle": ..., "tool_position": ...}`` (:data:`OUTPUT_UNITS`),
        the ``C`` and ``E`` rows of :func:`objectives.plant.linearize`; the
        phase starts in (-360, 0] deg (the rigid-body integrator gives -90).
    """
    A, B, C, E, _ = linearize(np.asarray(parameters, dtype=float), slope)
    f_hz = np.asarray(f_hz, dtype=float)
    return {name: frequency_response(control.ss(A, B, row, 0.0), f_hz, phase_from=-360.0)
            for name, row in (("motor_angle", C), ("tool_position", E))}
