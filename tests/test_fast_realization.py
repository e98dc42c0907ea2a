"""The fast realization of a structure's controllers is the former one, bit for bit.

``data/realizations_f6aff78.json`` holds, for every case of :func:`cases`, the
sha256 of the controller that commit f6aff78's code made (its spec and the bytes
of A, B, C, D), or its error's type and message. It was written by this file
run as a script against that commit::

    git worktree add /tmp/f6aff78 f6aff78
    PYTHONPATH=/tmp/f6aff78 python tests/test_fast_realization.py

(the cases only use names both versions have).
"""

import hashlib
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import optuna
import pytest

DATA = Path(__file__).resolve().parent / "data" / "realizations_f6aff78.json"
ROOT = Path(__file__).resolve().parent.parent

STRUCTURES = ("pid+notch+notch+lead+lowpass", "pid+notch", "pid+lowpass", "pid+lead",
              "pid+lead+notch+lowpass", "pid+notch+notch+notch+lowpass+lead+lead+lead",
              "pid+acc", "pid+notch+acc+lowpass+lead", "pid+notch+lead+acc+notch",
              "pid+notch+notch+lead+lowpass+acc+lowpass",
              "leadlag", "order1", "order4", "order5", "order9", "order13", "pid")


def digest(controller) -> str:
    """sha256 of a controller's spec and realization bytes (parts in order)."""
    h = hashlib.sha256(json.dumps(controller.spec, sort_keys=True, default=repr).encode())
    parts = getattr(controller, "parts", None)
    for part in (parts.values() if parts else [controller]):
        for matrix in (part.A, part.B, part.C, part.D):
            array = np.asarray(matrix, dtype=float)
            h.update(repr(array.shape).encode() + array.tobytes())
        h.update(type(part.D).__name__.encode())
    return h.hexdigest()


def samples(distributions, n, seed, widen=1.0):
    """Random parameters, each log range widened by ``widen`` on both sides."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        params = {}
        for name, d in distributions.items():
            if d.log:
                low, high = math.log(d.low) - math.log(widen), math.log(d.high) + math.log(widen)
                params[name] = math.exp(rng.uniform(low, high))
            else:
                params[name] = rng.uniform(d.low, d.high)
        yield params


def outcomes(get_structure, suggest, design, from_dict) -> dict[str, str]:
    """Every case's digest (or error) with the given code."""
    found = {}

    def record(key, make):
        try:
            found[key] = digest(make())
        except Exception as error:   # noqa: BLE001 - the error is the outcome
            found[key] = f"error {type(error).__name__}: {error}"

    for name in STRUCTURES:
        for method in ("tustin", "matched"):
            if name in ("pid", "pid+acc") and method == "matched":
                continue
            structure = get_structure(name)
            space = structure.validate_space({} if name in ("pid", "pid+acc")
                                             else {"discretization": method})
            distributions = structure.distributions(space)
            for i, params in enumerate([*samples(distributions, 60, seed=len(name)),
                                        *samples(distributions, 20, seed=7, widen=3.0)]):
                record(f"{name}/{method}/{i}", lambda: structure.controller(params, space))
    for name in ("order5", "order9", "leadlag"):
        structure = get_structure(name)
        space = structure.validate_space({})
        for form in ("tf", "ss"):
            for i, params in enumerate(samples(structure.distributions(space), 20, seed=11)):
                record(f"{name}/{form}/{i}", lambda: structure.controller(params, space, form=form))
    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    structure = get_structure(study["structure"])
    space = structure.validate_space(study["space"])
    sampler = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=5))
    for i in range(50):   # the Optuna floats a search gives
        trial = sampler.ask()
        params = suggest(trial, structure.distributions(space))
        sampler.tell(trial, 0.0)
        record(f"c2_best/{i}", lambda: structure.controller(params, space))
        record(f"c2_best/partial/{i}", lambda: structure.controller(params, study["space"]))
    structure = get_structure("pid+notch+lead")
    space = structure.validate_space({})
    params = structure.params_of(from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5,
                                            "Tf": 0.01}), space)
    bad = {"no notch1_hz": {k: v for k, v in params.items() if k != "notch1_hz"},
           "no Kd": {k: v for k, v in params.items() if k != "Kd"},
           "text": {**params, "lead1_ratio": "x"}, "negative Tf": {**params, "Tf": -0.01},
           "huge Kp": {**params, "Kp": 1e300}, "huge Kd": {**params, "Kd": 1e49}}
    for label, values in bad.items():
        record(f"error/{label}", lambda: structure.controller(values, space))
    for label, bad_space in (("zero hz", {"notch_hz": [0.0, 1.0]}),
                             ("euler", {"discretization": "euler"}), ("nope", {"nope": 1})):
        record(f"error/space {label}", lambda: structure.controller(params, bad_space))
    rng = np.random.default_rng(3)
    for i in range(120):
        prototype = design.Prototype(float(rng.uniform(0.1, 10)), bool(rng.integers(2)))
        for _ in range(int(rng.integers(1, 6))):
            zero = bool(rng.integers(2))
            hz = float(np.exp(rng.uniform(np.log(0.5), np.log(900))))
            if rng.integers(2):
                prototype.add_real(hz, zero)
            else:
                prototype.add_pair(hz, float(rng.uniform(0.01, 3.0)), zero)
        if len(prototype.zeros) > len(prototype.poles) + (not prototype.integrator):
            continue
        for method in design.DISCRETIZATIONS:
            discrete = prototype.discretize(method)
            found[f"prototype/{i}/{method}"] = hashlib.sha256(repr(
                (discrete.zeros, discrete.poles, float(discrete.gain).hex())).encode()).hexdigest()
            try:
                realization = [np.asarray(m) for m in discrete.state_space()]
                found[f"prototype/{i}/{method}/ss"] = hashlib.sha256(b"".join(
                    repr((m.shape, m.dtype.str)).encode() + m.tobytes()
                    for m in realization)).hexdigest()
            except (ValueError, IndexError) as error:   # chunks that do not pair
                found[f"prototype/{i}/{method}/ss"] = f"error {type(error).__name__}"
    parts = [from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5, "Tf": 0.01}),
             from_dict({"type": "tf", "num": [0.5, -0.2, 0.1], "den": [1.0, -0.5, 0.06]}),
             from_dict({"type": "tf", "num": [2.5], "den": [1.0]}),   # order 0
             from_dict({"type": "ss", "A": [[0.5]], "B": [-1.0], "C": [0.0], "D": -0.0})]
    for k in range(1, len(parts) + 1):
        for direction, order in (("forward", parts[:k]), ("reverse", parts[:k][::-1])):
            record(f"series/{k}/{direction}", lambda: design.series(*order, description="d"))
    return found


def current() -> dict[str, str]:
    from objectives import design
    from objectives.controller import from_dict
    from tuner.spaces import get_structure, suggest

    return outcomes(get_structure, suggest, design, from_dict)


@pytest.fixture(scope="module")
def expected() -> dict[str, str]:
    return json.loads(DATA.read_text())


def test_every_controller_and_error_is_the_former_one(expected):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    now = current()
    assert now.keys() == expected.keys()
    differ = [key for key in expected if now[key] != expected[key]]
    assert not differ, f"{len(differ)} of {len(expected)} differ, e.g. {differ[:5]}"
    # The sample has controllers, errors and both realizations of prototypes.
    assert sum(v.startswith("error") for v in now.values()) >= 9
    assert len(now) > 2000


def test_a_space_that_changed_is_validated_again():
    from objectives.controller import from_dict
    from tuner.spaces import SpaceError, get_structure

    structure = get_structure("pid+notch+lead")
    space = structure.validate_space({})
    params = structure.params_of(from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5,
                                            "Tf": 0.01}), space)
    changing = {"discretization": "tustin"}
    tustin = digest(structure.controller(params, changing))
    changing["discretization"] = "matched"
    assert digest(structure.controller(params, changing)) != tustin
    assert digest(structure.controller(params, changing)) == digest(
        structure.controller(params, {"discretization": "matched"}))
    changing["discretization"] = 1
    with pytest.raises(SpaceError):
        structure.controller(params, changing)


if __name__ == "__main__":
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(current(), indent=0, sort_keys=True) + "\n")
    print(f"wrote {DATA}", file=sys.stderr)
