"""The realization vector ``[vec(A), vec(B), C, D]`` the surrogate differentiates
with respect to, and the controller of such a vector."""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from objectives.controller import AnyController, Controller, MultiSensorController, from_dict

__all__ = ["controller_from_realization", "realization", "realization_blocks",
           "realization_size"]


def realization_size(order: int, k: int = 1) -> int:
    """Length of :func:`realization` for a controller of ``order`` states and ``k`` sensors."""
    return order * order + order * k + order + k


def realization(controller: AnyController) -> np.ndarray:
    """The realization vector ``[vec(A), vec(B), C, D]`` (column-major) of a controller.

    ``B`` is ``order x k`` and ``D`` has ``k`` entries, one per sensor of its
    loop (``k = 1``: ``[vec(A), B, C, D]``; a :class:`MultiSensorController`
    gives its parts' block-diagonal realization). It is the controller's
    slice of :func:`objectives.loop.loop_parameters`;
    :meth:`Surrogate.value_and_gradient` differentiates with respect to it.
    """
    A, B, C, D = controller.realization()
    return np.concatenate([A.ravel(order="F"), B.ravel(order="F"), C, D]).astype(float)


def realization_blocks(template: MultiSensorController) -> np.ndarray:
    """Which entries of a multi-sensor :func:`realization` its parts hold.

    A boolean mask over the vector: False at the entries of ``A`` between
    different parts and of ``B`` outside a sensor's own part, which a
    ``two_sensor`` controller has zero (:func:`controller_from_realization`
    cannot represent them).
    """
    orders = [part.order for part in template.parts.values()]
    n, k = sum(orders), len(orders)
    owner = np.repeat(np.arange(k), orders)            # the part of each state
    in_A = (owner[:, None] == owner[None, :]).ravel(order="F")
    in_B = (owner[:, None] == np.arange(k)[None, :]).ravel(order="F")
    return np.concatenate([in_A, in_B, np.ones(n + k, dtype=bool)])


def controller_from_realization(vector: np.ndarray, order: int,
                                spec: dict[str, Any] | None = None,
                                template: MultiSensorController | None = None,
                                ) -> Controller | MultiSensorController:
    """The controller of a realization vector: ``"ss"``, or ``"ss"`` parts.

    Parameters
    ----------
    vector : array_like
        ``[vec(A) (column-major), B, C, D]``, length ``order^2 + 2 order + 1``;
        with ``template``, ``[vec(A), vec(B) (order x k), C, D (k)]``
        (:func:`realization` of a controller like ``template``).
    order : int
        Number of controller states (in all).
    spec : dict, optional
        A controller description whose ``name`` and ``description`` are kept.
    template : MultiSensorController, optional
        Gives the type, the parts' names and orders: the block-diagonal
        realization is split back into one ``"ss"`` part per sensor (the
        parts' states in the template's order).

    Raises
    ------
    ValueError
        If the length does not match the order, if ``template`` has another
        order, or if an entry outside the parts' blocks
        (:func:`realization_blocks`) is nonzero;
        :class:`objectives.controller.ControllerError` (a ValueError) if an
        entry is not finite.
    """
    vector = np.asarray(vector, dtype=float).ravel()
    k = 1 if template is None else len(template.parts)
    if template is not None and template.order != order:
        raise ValueError(f"the template controller has order {template.order}, not {order}")
    size = realization_size(order, k)
    if vector.size != size:
        raise ValueError(f"a realization of order {order} with {k} input(s) has {size} "
                         f"entries, got {vector.size}")
    n2 = order * order
    if template is None:
        A = vector[:n2].reshape(order, order, order="F")
        B, C, D = vector[n2:n2 + order], vector[n2 + order:n2 + 2 * order], vector[-1]
        description = {"type": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                       "D": float(D)}
    else:
        outside = ~realization_blocks(template) & (vector != 0)
        if outside.any():
            raise ValueError(f"a {template.structure} controller has no coupling between its "
                             f"parts: realization entries {np.flatnonzero(outside).tolist()} "
                             "must be 0")
        A = vector[:n2].reshape(order, order, order="F")
        B = vector[n2:n2 + order * k].reshape(order, k, order="F")
        C = vector[n2 + order * k:n2 + order * k + order]
        D = vector[-k:]
        description = {"type": template.structure}
        first = 0
        for j, (name, part) in enumerate(template.parts.items()):
            block = slice(first, first + part.order)
            description[name] = {"type": "ss", "A": A[block, block].tolist(),
                                 "B": B[block, j].tolist(), "C": C[block].tolist(),
                                 "D": float(D[j])}
            first += part.order
    for key in ("name", "description"):
        if spec and key in spec:
            description[key] = spec[key]
    return cast(Controller | MultiSensorController, from_dict(description))
