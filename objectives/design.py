"""Controller design: continuous prototypes, discretization, realization.

A :class:`Prototype` is ``gain (1/s if integrator) prod(1 - s/z) / prod(1 - s/p)``
kept as roots; :meth:`Prototype.discretize` maps it to discrete time by Tustin
or pole-zero matching (:class:`Discrete`), and :func:`realize` writes it as a
:class:`~objectives.controller.Controller`: a ``tf`` when the float
coefficients keep the designed poles and zeros, else a cascade ``ss`` of first-
and second-order sections with exactly the designed poles. :func:`series`
connects controllers in cascade (e.g. the benchmark PID and extra sections).

Every root with negative real part maps strictly inside the unit disk, the
integrator to exactly ``z = 1``, so every realization is real, proper and has
its poles in the closed unit disk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from objectives import benchmark as bm
from objectives.controller import Controller, from_dict, state_space_controller

__all__ = ["DISCRETIZATIONS", "ROOT_TOLERANCE", "Prototype", "Discrete", "cascade", "realize",
           "realize_state_space", "series"]

DISCRETIZATIONS: tuple[str, ...] = ("tustin", "matched")

# A tf controller must realize every designed pole and zero r to within this
# fraction of its distance to the unit circle (which sets the peak sensitivity
# of |z - r| on it), and no closer than 1e-4 of it: the integrator to 1e-10.
# Otherwise the controller is written as a cascade state space.
ROOT_TOLERANCE = 1e-6


class Prototype:
    """``gain (1/s if integrator) prod(1 - s/z) / prod(1 - s/p)``, kept as roots.

    Roots are kept in groups: ``(r,)`` for a factor ``s/w + 1`` (``r = -w``)
    and ``(r1, r2)`` for ``s^2/w^2 + 2 zeta s/w + 1``. Each factor ``1 - s/r``
    has unit DC gain, so the discrete gain is a product of well-scaled terms.
    """

    def __init__(self, gain: float, integrator: bool):
        self.gain = gain
        self.integrator = integrator
        self.zeros: list[tuple[complex, ...]] = []
        self.poles: list[tuple[complex, ...]] = []

    def add_real(self, frequency_hz: float, zero: bool) -> None:
        """The factor ``s/w + 1``, ``w = 2 pi f``."""
        (self.zeros if zero else self.poles).append((complex(-2 * math.pi * frequency_hz),))

    def add_pair(self, frequency_hz: float, damping: float, zero: bool) -> None:
        """The factor ``s^2/w^2 + 2 zeta s/w + 1`` (two real roots if ``zeta >= 1``)."""
        w = 2 * math.pi * frequency_hz
        if damping < 1:
            root = w * complex(-damping, math.sqrt(1 - damping**2))
            group = (root, root.conjugate())
        else:
            # The small root as w / (zeta + sqrt(..)): no cancellation for large zeta.
            spread = math.sqrt(damping**2 - 1)
            group = (complex(-w * (damping + spread)), complex(-w / (damping + spread)))
        (self.zeros if zero else self.poles).append(group)

    def discretize(self, method: str, Ts: float = bm.SAMPLE_TIME) -> Discrete:
        """The discrete zeros, poles and gain of ``C(z) = k prod(z - z_i)/prod(z - p_i)``.

        ``"tustin"``: ``s = (2/Ts)(z - 1)/(z + 1)`` exactly, so the discrete
        response at ``w`` is the prototype's at ``(2/Ts) tan(w Ts/2)``.
        ``"matched"``: ``z = exp(s Ts)`` for every root, each factor keeping
        its unit DC gain; the integrator ``1/s`` becomes ``Ts/(z - 1)``.
        """
        if method not in DISCRETIZATIONS:
            raise ValueError(f"unknown discretization {method!r} (use tustin or matched)")
        gain = self.gain
        zeros: list[tuple] = []
        poles: list[tuple] = []
        for groups, out, zero in ((self.zeros, zeros, True), (self.poles, poles, False)):
            for group in groups:
                mapped = [_discrete_factor(r, method, Ts) for r in group]
                out.append(_root_group([root for root, _ in mapped]))
                # A pair's two gains are conjugates: their product is real.
                # (Python's complex product, the same bits as np.prod's.)
                factor = mapped[0][1] if len(mapped) == 1 else mapped[0][1] * mapped[1][1]
                factor = factor.real
                gain *= factor if zero else 1 / factor
        if self.integrator:
            # Tustin: 1/s -> (Ts/2)(z + 1)/(z - 1); matched: Ts/(z - 1). Pole exactly 1.
            gain *= Ts / 2 if method == "tustin" else Ts
            poles.append((1.0,))
        if method == "tustin":
            # Each pole factor (and the integrator) brings a (z + 1) above, each
            # zero factor one below; the rest are roots at z = -1.
            extra = sum(map(len, poles)) - sum(map(len, zeros))
            zeros += [(-1.0,)] * max(extra, 0)
            poles += [(-1.0,)] * max(-extra, 0)
        return Discrete(zeros, poles, float(gain))


def _discrete_factor(r: complex, method: str, Ts: float) -> tuple[complex, complex]:
    """``(root, g)`` with ``1 - s/r  ->  g (z - root) / (z + 1 if tustin else 1)``."""
    if method == "tustin":
        c = 2.0 / Ts
        return (c + r) / (c - r), 1 - c / r
    # Matched: the root exp(r Ts), and g keeps the factor's unit DC gain.
    root = complex(np.exp(r * Ts))
    return root, 1 / (1 - root)


def _root_group(roots: list[complex]) -> tuple:
    """Real roots as floats, a complex pair as exact conjugates."""
    if all(r.imag == 0 for r in roots):
        return tuple(float(r.real) for r in roots)
    return (roots[0], roots[0].conjugate())


@dataclass
class Discrete:
    """``C(z) = gain prod(z - z_i)/prod(z - p_i)``, roots in groups of one or two."""

    zeros: list[tuple]
    poles: list[tuple]
    gain: float

    def roots(self, zero: bool) -> np.ndarray:
        return np.array([r for group in (self.zeros if zero else self.poles) for r in group],
                        dtype=complex)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in powers of z^-1, ``den[0] = 1``, equal length."""
        num = self.gain * _real_poly(self.roots(zero=True))
        den = _real_poly(self.roots(zero=False))
        # Padded to equal length, powers of z become powers of z^-1 (divide by z^n).
        return np.concatenate([np.zeros(len(den) - len(num)), num]), den

    def holds(self, num: np.ndarray, den: np.ndarray) -> bool:
        """Whether ``num/den`` (float coefficients) still has these poles and
        zeros (see ``ROOT_TOLERANCE``), with every pole but the integrator
        strictly inside the unit disk."""
        designed = self.roots(zero=False)
        poles = _match(designed, np.roots(den))
        zeros = _match(self.roots(zero=True), np.roots(num))
        if poles is None or zeros is None:
            return False
        return bool(np.all(np.abs(poles[np.abs(designed) < 1]) < 1))

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """A cascade of first- and second-order sections, upper block triangular.

        The eigenvalues of ``A`` are those of its diagonal blocks, each
        holding at most two poles exactly (a real pole, or the integrator, as
        a diagonal entry), so the realization is as stable as the design.
        """
        sections = [_section(zeros, poles)
                    for zeros, poles in zip(_chunks(self.zeros), _chunks(self.poles), strict=True)]
        # Series connection, each new section's states first: A stays upper
        # block triangular (quasi-triangular, so eigvals reads its blocks).
        if len(sections) == 1:   # the cascade of one: B D = B and D = D for D = 1
            As, Bs, Cs, D = sections[0]
            A, B, C = np.array(As), np.array(Bs, dtype=float), np.array(Cs)
        else:
            A, B, C, D = cascade(sections)
        # The gain at the output, so that the states do not scale with it.
        return A, B, self.gain * C, self.gain * D


def _match(designed: np.ndarray, realized: np.ndarray) -> np.ndarray | None:
    """``realized`` in the order of ``designed``, or None if some root is off."""
    if designed.size != realized.size:
        return None
    distance = np.abs(designed[:, None] - realized[None, :])
    import scipy.optimize

    rows, cols = scipy.optimize.linear_sum_assignment(distance)
    tolerance = ROOT_TOLERANCE * np.maximum(1 - np.abs(designed), 1e-4)
    if np.any(distance[rows, cols] > tolerance[rows]):
        return None
    return realized[cols]


def _real_poly(roots: np.ndarray) -> np.ndarray:
    """Monic polynomial with these (conjugate-closed) roots, real coefficients."""
    coefficients = np.atleast_1d(np.poly(roots))
    if np.iscomplexobj(coefficients):
        # np.poly keeps complex type when the pairs are not exact conjugates.
        scale = max(1.0, float(np.max(np.abs(coefficients))))
        if np.max(np.abs(coefficients.imag)) > 1e-12 * scale:
            raise AssertionError(f"roots are not conjugate-closed: {roots}")
        coefficients = coefficients.real
    return coefficients.astype(float)


def _chunks(groups: list[tuple]) -> list[tuple]:
    """Root groups as chunks of two roots (pairs first, then real roots two by
    two) and at most one single real root, last."""
    pairs = [group for group in groups if len(group) == 2]
    singles = [group[0] for group in groups if len(group) == 1]
    return pairs + [tuple(singles[i:i + 2]) for i in range(0, len(singles), 2)]


def _section(zeros: tuple, poles: tuple) -> tuple[tuple, tuple, tuple, float]:
    """State space of ``prod(z - z_i)/prod(z - p_i)`` for one or two roots each
    (``A`` as rows, ``B``, ``C``: tuples of floats)."""
    if len(poles) == 1:
        # (z - z0)/(z - p) = 1 + (p - z0)/(z - p)
        return ((poles[0],),), (1.0,), (poles[0] - zeros[0],), 1.0
    p1, p2 = poles
    if isinstance(p1, complex):
        # A complex pair s +- jw: A = [[s, 1], [-w^2, s]].
        a, b, q = p1.real, p1.real, p1.imag**2
    else:
        # Two real poles on the diagonal, exactly: A = [[p1, 1], [0, p2]].
        a, b, q = p1, p2, 0.0
    A = ((a, 1.0), (-q, b))
    # det(zI - A) = z^2 + a1 z + a2; the numerator z^2 + b1 z + b2.
    a1, a2 = -(a + b), a * b + q
    b1, b2 = -(zeros[0] + zeros[1]).real, (zeros[0] * zeros[1]).real
    # 1 + (r1 z + r0)/det with B = [0, 1]: C adj(zI - A) B = c2 z + (c1 - a c2).
    r1, r0 = b1 - a1, b2 - a2
    return A, (0.0, 1.0), (r0 + a * r1, r1), 1.0


def realize(prototype: Prototype, discretization: str, description: str,
            form: str | None = None) -> Controller:
    """The discrete controller of ``prototype``.

    A ``tf`` controller if its float coefficients hold the designed poles and
    zeros, else (high orders, poles near z = 1) a cascade ``ss`` one; ``form``
    ("tf" or "ss") forces either.
    """
    discrete = prototype.discretize(discretization)
    if form != "ss":
        num, den = discrete.transfer_function()
        if form == "tf" or discrete.holds(num, den):
            return cast(Controller, from_dict({"type": "tf", "num": num.tolist(), "den": den.tolist(),
                                              "description": description}))
    # The float64 coefficients of a high-order polynomial with clustered
    # roots near z = 1 have other roots, often unstable ones.
    A, B, C, D = discrete.state_space()
    return state_space_controller(A, B, C, D, description + " (cascade state space: the "
                                  "transfer function's coefficients would move its poles)")


def realize_state_space(prototype: Prototype, discretization: str
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(A, B, C, D)`` of ``realize(prototype, discretization, .., form="ss")``,
    without building the controller (its entries are the same, bit for bit)."""
    return prototype.discretize(discretization).state_space()


def cascade(parts: list[tuple]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The series connection ``parts[-1] ... parts[0]`` of realizations ``(A, B, C, D)``.

    The states of ``parts[0]`` come last: with ``x = [x_k, .., x_0]``, part
    ``i`` is driven by ``C_{i-1} x + D_{i-1} e`` of the cascade before it, so
    ``A`` is block upper triangular with ``outer(B_i, C_{<i})`` above the
    diagonal, ``B = [B_i D_{<i}]``, ``C = [C_i, D_i C_{<i}]`` and ``D = D_k ..
    D_0``. An empty list is the identity (order 0, ``D = 1``). Written into
    one preallocated matrix, with the products of the former ``np.block``
    form in the same order, so the entries are the same bit for bit.
    """
    sizes = [len(part[1]) for part in parts]
    n = sum(sizes)
    # Complex only for prototypes whose roots do not pair (never a structure's).
    dtype = np.result_type(float, *(np.asarray(x) for part in parts for x in part))
    A, B, C = np.zeros((n, n), dtype), np.empty(n, dtype), np.empty(n, dtype)
    D, start = 1.0, n
    for (As, Bs, Cs, Ds), k in zip(parts, sizes):
        new = start - k
        if k:
            Bs = np.asarray(Bs, dtype=dtype)
            A[new:start, new:start] = As
            np.multiply(Bs, D, out=B[new:start])
            # outer(Bs, C) of the cascade so far, then D_i C of it.
            np.multiply(Bs[:, None], C[None, start:], out=A[new:start, start:])
        C[start:] *= Ds
        C[new:start] = Cs
        D = Ds * D
        start = new
    return A, B, C, D


def series(first: Controller, *then: Controller, description: str = "") -> Controller:
    """The cascade ``then[-1] ... then[0] first`` as one ``ss`` controller.

    The states of ``first`` come last and ``A`` stays block upper triangular,
    so its eigenvalues are those of the parts, exactly. A part equal to 1
    (zero ``C``, ``D = 1``) passes its input through unchanged, bit for bit.
    """
    A, B, C, D = cascade([(part.A, part.B, part.C, part.D) for part in (first, *then)])
    return state_space_controller(A, B, C, float(D), description)
