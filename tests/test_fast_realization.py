"""The fast realization of a structure's controllers is the former one, bit for bit.

``legacy_spaces``/``legacy_design`` are the code of commit f6aff78 (np.block
cascades, ``from_dict`` round trips); every structure's controller of random
parameters must have the same spec and the same bytes in A, B, C, D.
"""

import math

import legacy_design
import legacy_spaces
import numpy as np
import optuna
import pytest

from objectives import design
from objectives.controller import ControllerError, MultiSensorController, from_dict
from tuner.spaces import SpaceError, get_structure, suggest

optuna.logging.set_verbosity(optuna.logging.WARNING)

STRUCTURES = ("pid+notch+notch+lead+lowpass", "pid+notch", "pid+lowpass", "pid+lead",
              "pid+lead+notch+lowpass", "pid+notch+notch+notch+lowpass+lead+lead+lead",
              "pid+acc", "pid+notch+acc+lowpass+lead", "pid+notch+lead+acc+notch",
              "pid+notch+notch+lead+lowpass+acc+lowpass",
              "leadlag", "order1", "order4", "order5", "order9", "order13", "pid")


def same_bits(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same_controller(new, old):
    assert type(new) is type(old)
    assert new.spec == old.spec
    if isinstance(new, MultiSensorController):
        assert list(new.parts) == list(old.parts)
        for name in new.parts:
            assert_same_controller(new.parts[name], old.parts[name])
        return
    for a, b in ((new.A, old.A), (new.B, old.B), (new.C, old.C)):
        assert same_bits(a, b)
    assert type(new.D) is float and same_bits(new.D, old.D)
    assert new.A.flags.c_contiguous and new.A.dtype == float


def samples(structure, space, n, seed, widen=1.0):
    """Random parameters of the space, each log range widened by ``widen`` on both sides."""
    rng = np.random.default_rng(seed)
    distributions = structure.distributions(space)
    for _ in range(n):
        params = {}
        for name, d in distributions.items():
            if d.log:
                low, high = math.log(d.low) - math.log(widen), math.log(d.high) + math.log(widen)
                params[name] = math.exp(rng.uniform(low, high))
            else:
                params[name] = rng.uniform(d.low, d.high)
        yield params


@pytest.mark.parametrize("name", STRUCTURES)
@pytest.mark.parametrize("discretization", ["tustin", "matched"])
def test_random_controllers_are_the_former_ones_bit_for_bit(name, discretization):
    structure, legacy = get_structure(name), legacy_spaces.get_structure(name)
    settings = {} if name in ("pid", "pid+acc") else {"discretization": discretization}
    if name == "pid+acc" and discretization == "matched":
        pytest.skip("pid+acc has no discretization setting")
    space = structure.validate_space(settings)
    assert space == legacy.validate_space(settings)
    for params in samples(structure, space, 150, seed=len(name)):
        assert_same_controller(structure.controller(params, space), legacy.controller(params, space))
    # Outside the ranges too (other magnitudes, dampings beyond 1).
    for params in samples(structure, space, 50, seed=7, widen=3.0):
        assert_same_controller(structure.controller(params, space), legacy.controller(params, space))


@pytest.mark.parametrize("name", ["order5", "order9", "leadlag"])
@pytest.mark.parametrize("form", ["tf", "ss"])
def test_forced_forms_are_the_former_ones(name, form):
    structure, legacy = get_structure(name), legacy_spaces.get_structure(name)
    space = structure.validate_space({})
    for params in samples(structure, space, 40, seed=11):
        assert_same_controller(structure.controller(params, space, form=form),
                               legacy.controller(params, space, form=form))


def test_optuna_samples_and_the_c2_best_space():
    """The parameters a search gives (Optuna floats) on c2_best's space."""
    import tomllib

    from conftest import ROOT

    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    structure = get_structure(study["structure"])
    legacy = legacy_spaces.get_structure(study["structure"])
    space = structure.validate_space(study["space"])
    distributions = structure.distributions(space)
    optuna_study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=5))
    for _ in range(100):
        trial = optuna_study.ask()
        params = suggest(trial, distributions)
        optuna_study.tell(trial, 0.0)
        # A partial space (validated inside) and the validated one give the same.
        for given in (space, study["space"]):
            assert_same_controller(structure.controller(params, given), legacy.controller(params, given))


def test_series_and_discrete_state_space_are_the_former_ones():
    rng = np.random.default_rng(3)
    for _ in range(200):
        prototype = design.Prototype(float(rng.uniform(0.1, 10)), bool(rng.integers(2)))
        old = legacy_design.Prototype(prototype.gain, prototype.integrator)
        for _ in range(int(rng.integers(1, 6))):
            zero = bool(rng.integers(2))
            hz = float(np.exp(rng.uniform(np.log(0.5), np.log(900))))
            if rng.integers(2):
                prototype.add_real(hz, zero)
            else:
                prototype.add_pair(hz, float(rng.uniform(0.01, 3.0)), zero)
        if len(prototype.zeros) > len(prototype.poles) + (not prototype.integrator):
            continue
        old.zeros, old.poles = list(prototype.zeros), list(prototype.poles)
        for method in design.DISCRETIZATIONS:
            new_d, old_d = prototype.discretize(method), old.discretize(method)
            assert new_d.zeros == old_d.zeros and new_d.poles == old_d.poles
            assert same_bits(new_d.gain, old_d.gain)
            try:
                old_ss = old_d.state_space()
            except (ValueError, IndexError) as exc:   # zero and pole chunks that do not pair
                with pytest.raises(type(exc)):
                    new_d.state_space()
                continue
            for a, b in zip(new_d.state_space(), old_ss, strict=True):
                assert same_bits(a, b)
    parts = [from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5, "Tf": 0.01}),
             from_dict({"type": "tf", "num": [0.5, -0.2, 0.1], "den": [1.0, -0.5, 0.06]}),
             from_dict({"type": "tf", "num": [2.5], "den": [1.0]}),   # order 0
             from_dict({"type": "ss", "A": [[0.5]], "B": [-1.0], "C": [0.0], "D": -0.0})]
    for k in range(1, len(parts) + 1):
        for order in (parts[:k], parts[:k][::-1]):
            assert_same_controller(design.series(*order, description="d"),
                                   legacy_design.series(*order, description="d"))


def test_errors_are_the_former_ones():
    structure, legacy = get_structure("pid+notch+lead"), legacy_spaces.get_structure("pid+notch+lead")
    space = structure.validate_space({})
    params = structure.params_of(from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5,
                                            "Tf": 0.01}), space)
    cases = [({k: v for k, v in params.items() if k != "notch1_hz"}, SpaceError),
             ({k: v for k, v in params.items() if k != "Kd"}, SpaceError),
             ({**params, "lead1_ratio": "x"}, SpaceError),
             ({**params, "Tf": -0.01}, ControllerError),
             ({**params, "Kp": 1e300}, ControllerError),
             ({**params, "Kd": 1e49}, ControllerError)]   # the cascade past MAX_MAGNITUDE
    for bad, error in cases:
        with pytest.raises(error) as new:
            structure.controller(bad, space)
        with pytest.raises(Exception) as old:
            legacy.controller(bad, space)
        assert type(old.value).__name__ == error.__name__ and str(new.value) == str(old.value)
    for bad_space in ({"notch_hz": [0.0, 1.0]}, {"discretization": "euler"}, {"nope": 1}):
        with pytest.raises(SpaceError) as new:
            structure.controller(params, bad_space)
        with pytest.raises(legacy_spaces.SpaceError) as old:
            legacy.controller(params, bad_space)
        assert str(new.value) == str(old.value)
    # A space that validated once and then changed is validated again.
    changing = {"discretization": "tustin"}
    structure.controller(params, changing)
    changing["discretization"] = "matched"
    assert_same_controller(structure.controller(params, changing), legacy.controller(params, changing))
    changing["discretization"] = 1
    with pytest.raises(SpaceError):
        structure.controller(params, changing)
