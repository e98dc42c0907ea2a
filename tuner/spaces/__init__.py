"""Controller structures and their Optuna search spaces.

A *structure* is a family of fixed-order discrete controllers with named real
parameters; its *space* is a plain (TOML-like) dict of ranges for them::

    structure = get_structure("order5")
    space = structure.validate_space({"frequency_hz": [1.0, 300.0]})
    distributions = structure.distributions(space)
    params = suggest(trial, distributions)
    controller = structure.controller(params, space)

A space key is either shared by every parameter of a kind (``frequency_hz``,
``notch_hz``, ``notch_damping``) or the name of one parameter (``pole1_hz``,
``notch2_hz``, ``notch1_zeta_zero``), whose own range then overrides the
shared one (:meth:`Structure.parameter_keys`).

Structures (the six families of :data:`STRUCTURES`):

``pid``
    The benchmark PID (:func:`objectives.controller.pid_state_space`) with
    log-uniform ``Kp``, ``Ki``, ``Kd``, ``Tf``.
``pid+<section>+..``
    The PID in cascade with unit-DC-gain sections of :data:`SECTION_KINDS`
    (``notch``, ``lowpass``, ``lead``), e.g. ``pid+notch+notch+lowpass``
    (:class:`PIDSectionsStructure`).
``<motor>+acc+..``
    A motor structure plus tool-acceleration feedback ``Ka/(s + w0)`` times
    sections, e.g. ``pid+acc``, ``pid+notch+acc+lowpass``: ``two_sensor``
    controllers (:class:`ToolAccelerationStructure`).
``<motor>+accband+..``
    The same with a band-pass head ``Ka (s/w^2)/(s^2/w^2 + 2 zeta s/w + 1)``
    (:class:`ToolAccelerationBandStructure`).
``leadlag``
    ``K (1 + w_i/s) (s/w_z + 1)/(s/w_p + 1)``: a PI with one lead or lag.
``order1`` .. ``order13``
    ``K (1/s) prod(zero factors)/prod(pole factors)`` with ``n`` poles (the
    optional integrator counting as one) and ``n`` zeros, as complex pairs
    ``s^2/w^2 + 2 zeta s/w + 1`` plus one real factor ``s/w + 1`` when odd.
``lqg``
    A Kalman filter and LQR gain of the nominal plant linearized at one gear
    slope (:mod:`objectives.lqg`), with log-uniform weights; an order-10
    ``ss`` controller (:class:`LQGStructure`).
``lqg+acc``
    The LQG controller whose filter also reads the tool acceleration, one more
    weight (its noise scale); an order-11 ``ss_multi`` controller
    (:class:`LQGAccStructure`).

The transfer-function structures are continuous prototypes in time-constant
form, with every ``w = 2 pi f > 0`` and ``zeta > 0``, mapped to discrete time
by Tustin (default) or pole-zero matching. So every sample is a real, biproper
controller with its poles strictly inside the unit disk, except an integrator
pole at exactly ``z = 1``.

They are written as ``tf`` controllers when the float coefficients of num/den
keep the designed poles and zeros (each to 1e-6 of its distance to the unit
circle): in practice pid-like orders up to 3 or 4. The coefficients of a
higher-order polynomial with roots clustered near ``z = 1`` (0.5 Hz is
1 - 1.6e-3 at Ts = 0.5 ms) have roots elsewhere, often outside the unit disk;
such samples become ``ss`` controllers, a cascade of first- and second-order
sections with the same poles, zeros and gain.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import TYPE_CHECKING

from objectives.design import DISCRETIZATIONS
from tuner.spaces.acceleration import ToolAccelerationBandStructure, ToolAccelerationStructure
from tuner.spaces.base import MAX_ORDER, NYQUIST_HZ, SpaceError, Structure, _show
from tuner.spaces.lqg import LQGAccStructure, LQGStructure
from tuner.spaces.sections import SECTION_KINDS, PIDSectionsStructure, PIDStructure, Sections
from tuner.spaces.transfer import LeadLagStructure, OrderStructure

if TYPE_CHECKING:
    import optuna

# Optuna is imported where a space becomes distributions or samples (a search),
# not to check a study file's space (show, run --help). The families live in
# one module each (base, sections, transfer, acceleration, lqg); the registry
# of structure names is here.

__all__ = ["SpaceError", "Structure", "PIDStructure", "LeadLagStructure", "OrderStructure",
           "PIDSectionsStructure", "Sections", "ToolAccelerationStructure",
           "ToolAccelerationBandStructure", "LQGStructure",
           "LQGAccStructure", "SECTION_KINDS", "STRUCTURES",
           "MAX_ORDER", "NYQUIST_HZ", "DISCRETIZATIONS", "get_structure", "suggest"]


STRUCTURES: tuple[tuple[str, str, str, Callable[[re.Match], Structure]], ...] = (
    (r"pid", "pid", "the benchmark PID (Kp, Ki, Kd, Tf)", lambda m: PIDStructure()),
    (r"pid((?:\+(?:" + "|".join(SECTION_KINDS) + r"))+)", "pid+<section>+..",
     "the PID times sections " + ", ".join(SECTION_KINDS)
     + ", e.g. pid+notch+notch+lowpass; holds every PID",
     lambda m: PIDSectionsStructure(tuple(m.group(1).split("+")[1:]))),
    (r"lqg\+acc", "lqg+acc", "the LQG controller reading the motor angle and the tool "
     "acceleration (an ss_multi controller), searched by its weights",
     lambda m: LQGAccStructure()),
    (r"(.+?)\+acc((?:\+(?:" + "|".join(SECTION_KINDS) + r"))*)", "<motor>+acc+..",
     "a motor structure plus tool-acceleration feedback Ka/(s + w0) times sections, "
     "e.g. pid+acc, pid+notch+acc+lowpass (two_sensor controllers)",
     lambda m: ToolAccelerationStructure(get_structure(m.group(1)),
                                         tuple(m.group(2).split("+")[1:]))),
    (r"(.+?)\+accband((?:\+(?:" + "|".join(SECTION_KINDS) + r"))*)", "<motor>+accband+..",
     "the same with a band-pass head Ka (s/w^2)/(s^2/w^2 + 2 zeta s/w + 1), "
     "e.g. pid+accband+lowpass",
     lambda m: ToolAccelerationBandStructure(get_structure(m.group(1)),
                                             tuple(m.group(2).split("+")[1:]))),
    (r"leadlag", "leadlag", "a PI times one lead or lag", lambda m: LeadLagStructure()),
    (r"lqg", "lqg", "an LQG controller (Kalman filter and LQR, integral action) of the "
     "nominal plant, searched by its weights", lambda m: LQGStructure()),
    (r"order([1-9]\d*)", f"order1..order{MAX_ORDER}", "n poles and n zeros in time-constant form",
     lambda m: OrderStructure(int(m.group(1)))),
)


def structure_help() -> str:
    """``label: what it is`` for every structure family, one line."""
    return "; ".join(f"{label}: {text}" for _, label, text, _ in STRUCTURES)


def get_structure(name: str) -> Structure:
    """The structure called ``name`` (see :data:`STRUCTURES`)."""
    if isinstance(name, str):
        for pattern, _, _, factory in STRUCTURES:
            match = re.fullmatch(pattern, name)
            if match:
                try:
                    return factory(match)
                except ValueError as exc:
                    raise SpaceError("structure", f"structure '{name}': {exc}") from None
    shown = f"'{name}'" if isinstance(name, str) else _show(name)
    raise SpaceError("structure", f"unknown structure {shown} (use {structure_help()})")


def suggest(trial: optuna.trial.BaseTrial,
            distributions: dict[str, optuna.distributions.BaseDistribution]) -> dict[str, float]:
    """Sample every distribution with the trial's public ``suggest_*`` API.

    Returns ``{name: value}`` in the order of ``distributions``.
    """
    import optuna

    params = {}
    for name, distribution in distributions.items():
        if isinstance(distribution, optuna.distributions.FloatDistribution):
            params[name] = trial.suggest_float(name, distribution.low, distribution.high,
                                               log=distribution.log, step=distribution.step)
        elif isinstance(distribution, optuna.distributions.IntDistribution):
            params[name] = trial.suggest_int(name, distribution.low, distribution.high,
                                             log=distribution.log, step=distribution.step)
        elif isinstance(distribution, optuna.distributions.CategoricalDistribution):
            params[name] = trial.suggest_categorical(name, distribution.choices)
        else:
            raise TypeError(f"unsupported distribution for {name!r}: {distribution!r}")
    return params
