"""A controller file's provenance: made from a tuned trial, shown and checked.

The file keeps the structure and design parameters it was realized from
(:class:`objectives.controller.Provenance`, key ``provenance``) beside the
realized matrices, which are what is evaluated. :func:`mismatch` realizes the
parameters again (:func:`tuner.spaces.get_structure`) and compares the
result with the matrices: the same realization, or (a refined trial may have
been realized in the other form) the same frequency response.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from objectives.controller import AnyController, Provenance, provenance_of

#: The relative difference of frequency responses taken as the same controller.
RESPONSE_RTOL = 1e-7
#: Where responses are compared: z = exp(j w Ts) from 0.1 Hz to just below Nyquist.
_POINTS = np.exp(1j * np.pi * np.geomspace(1e-4, 0.99, 24))


def provenance(structure: str, params: Mapping[str, float], space: dict[str, Any]) -> Provenance:
    """The provenance of a trial's controller (its structure, ``trial.params``
    and the study's space)."""
    return Provenance(structure, {k: float(v) for k, v in params.items()}, space)


def describe(record: Provenance) -> str:
    """One line: ``structure pid+notch: Kp = 22.9, ..``."""
    values = ", ".join(f"{k} = {v:.6g}" for k, v in record.parameters.items())
    return f"structure {record.structure}: {values or 'no parameters'}"


def _responses(controller: AnyController) -> np.ndarray:
    A, B, C, D = controller.realization()
    if A.size == 0:
        return np.tile(D, (len(_POINTS), 1)).astype(complex)
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(z * eye - A, B) + D for z in _POINTS])


def _difference(controller: AnyController, again: AnyController) -> float:
    """The largest relative difference of the two controllers' frequency responses."""
    ours, theirs = _responses(controller), _responses(again)
    scale = np.maximum(np.abs(theirs), np.max(np.abs(theirs)) * 1e-9)
    return float(np.max(np.abs(ours - theirs) / scale))


def params_from_provenance(controller: AnyController, structure: Any,
                           space: dict[str, Any]) -> dict[str, float] | None:
    """The parameters a controller file's provenance gives in ``structure``
    (a :class:`tuner.spaces.Structure`) and ``space``: when it names that
    structure, has its parameters, and realizes the file's frequency response
    there (within ``RESPONSE_RTOL``); else None. So a file exported from, or
    fitted to, a study's structure (``tuner hinf``) warm-starts that study."""
    record = provenance_of(controller)
    if record is None or record.structure != structure.name:
        return None
    from tuner.spaces import SpaceError

    try:
        if set(record.parameters) != set(structure.distributions(space)):
            return None
        again = structure.controller(record.parameters, space)
    except (SpaceError, ValueError):
        return None
    if again.sensors != controller.sensors or _difference(controller, again) > RESPONSE_RTOL:
        return None
    return dict(record.parameters)


def mismatch(controller: AnyController) -> str | None:
    """Why the controller's provenance does not give its matrices, or None
    when it does (or there is no provenance)."""
    record = provenance_of(controller)
    if record is None:
        return None
    from tuner.spaces import SpaceError, get_structure

    try:
        again = get_structure(record.structure).controller(record.parameters, record.space)
    except (SpaceError, ValueError) as exc:
        return f"its provenance cannot be realized again ({exc})"
    if again.key() == controller.key():
        return None
    if again.sensors != controller.sensors:
        return (f"its provenance (structure {record.structure}) reads sensors "
                f"{', '.join(again.sensors)}, the matrices {', '.join(controller.sensors)}")
    difference = _difference(controller, again)
    if difference <= RESPONSE_RTOL:
        return None
    return (f"its matrices are not what its provenance (structure {record.structure}) "
            f"realizes: frequency responses differ by {difference:.3g} relative; the "
            "matrices are what is evaluated")
