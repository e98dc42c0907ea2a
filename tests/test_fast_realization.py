"""The fast realization of a structure's controllers is the former one.

``data/realizations_f6aff78.json`` holds what commit f6aff78's code made for
every case of :func:`outcomes` (a controller, a discretized prototype and its
realization, or an error's type and message), and the Optuna parameters of
the ``c2_best`` cases. It was written by this file run as a script against
that commit::

    git worktree add /tmp/f6aff78 f6aff78
    PYTHONPATH=/tmp/f6aff78 python tests/test_fast_realization.py
    git worktree remove /tmp/f6aff78

(the cases only use names both versions have).

The file must hold on any x86-64 machine, not only on the one that wrote it.
Float ``+ - * /`` and ``sqrt`` are correctly rounded (IEEE 754), so they give
the same bits everywhere, and so does ``np.poly`` (the same bits on every
x86-64 kernel of numpy's OpenBLAS, Katmai to SkylakeX). Libm's ``exp``,
``log``, ``sin``, ``cos`` and ``pow`` do not: glibc picks an FMA or an SSE2
build of them by CPU (their ``exp`` and their ``x**2`` differ in about 7 of
10,000 arguments), and numpy's float64 ``np.exp`` and ``np.log`` have AVX-512
kernels of their own (``np.exp`` differs from glibc's in about 5 of 100). So:

* the cases' parameters are drawn with arithmetic and square roots only
  (:func:`log_uniform`). The former version of this test drew the
  prototypes' frequencies with ``np.exp``: its digests, written on a machine
  without AVX-512, failed on one with it (20 prototype cases), while the two
  codes agreed bit for bit on each machine. The ``c2_best`` parameters,
  which Optuna draws with ``math.exp``, are stored and replayed (and checked
  against what Optuna draws now, to within its last bits);
* Tustin designs whose roots are all real (:data:`REAL_ROOTS`) and the
  cascades of ``series`` are made with arithmetic alone: their sha256
  digests are compared, bit for bit, and so are the errors' texts (one has
  listed more allowed keys since: :data:`GROWN_LISTS`);
* everything else goes through libm: through ``z = exp(s Ts)`` (pole-zero
  matching; numpy's complex exp calls glibc's ``exp``, ``cos`` and ``sin``)
  or through ``damping**2`` and ``imag**2`` of a complex pair (CPython's
  float power is libm's ``pow``). Its values are stored (JSON numbers, which
  json writes exactly) and compared to within :data:`RTOL` and :data:`ATOL`
  (:func:`close`).

``np.roots`` (LAPACK, whose last bits can change with the OpenBLAS kernel)
only decides whether a ``tf`` holds the designed roots, else a cascade ``ss``
is made (``Discrete.holds``): in these cases far from the threshold, except
in those of :data:`BORDERLINE_FORM`, which are compared in both forms.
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

#: Values agree entry by entry: ``|now - stored| <= RTOL |stored| + ATOL m``,
#: ``m`` the largest magnitude in the entry's array (a realization's small
#: entries are differences of larger ones, e.g. ``C = gain (r0 + a r1, r1)``
#: with ``r1`` a difference of root sums). Measured on these cases with every
#: exp result of the matched roots and every parameter moved by up to 4 ulps
#: (libm builds differ by 1 or 2), at random or all one way: with ATOL = 1e-13
#: the worst needed RTOL was 1.2e-11, in a matched gain (each factor
#: ``1/(1 - exp(p Ts))`` multiplies a root's relative error by ``1/|p Ts|``,
#: up to 2,000 here). So 1e-12 would fail on some machine; RTOL = 1e-10 and
#: ATOL = 1e-12 leave margins of 8 and 10, and still fail the value cases
#: when every parameter moves by 1e-9 of itself (or a formula changes).
RTOL = 1e-10
ATOL = 1e-12

#: Structures whose roots are all real. A complex pair goes through
#: ``damping**2`` and ``imag**2`` (libm's ``pow``, not always ``x * x``).
REAL_ROOTS = ("pid", "pid+acc", "pid+lead", "leadlag", "order1")
#: Structures whose default realization (``tf`` if its coefficients hold the
#: roots, else ``ss``) is decided within a factor 2 of ``ROOT_TOLERANCE`` in
#: about 1 case of 10: there the design's last bits decide (with exp results
#: moved by 2 ulps, 9 of their matched cases changed form), so both forms are
#: compared instead. The other structures' cases are 3.7 times from it or
#: more (order9), 400 times or more for leadlag and order1, which check the
#: decision bit for bit.
BORDERLINE_FORM = ("order4", "order5")
#: Errors whose list of allowed space keys has grown since f6aff78 (9c91c3d:
#: every parameter's name is a space key of its own): the former message,
#: its list first and unchanged, then more keys.
GROWN_LISTS = ("error/space nope",)


def log_uniform(rng, low: float, high: float) -> float:
    """``low (high/low)^t``, ``t`` uniform on a grid of 2^-30: square roots and
    products only, so the same float on any machine (unlike exp and log)."""
    t = int(rng.integers(1 << 30))
    value, root = low, high / low
    for bit in range(29, -1, -1):   # root = (high/low)^(2^(bit - 30))
        root = math.sqrt(root)
        if t >> bit & 1:
            value *= root
    return value


def samples(distributions, n, seed, widen=1.0):
    """Random parameters, each log range widened by ``widen`` on both sides."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        params = {}
        for name, d in distributions.items():
            if d.log:
                params[name] = log_uniform(rng, d.low / widen, d.high * widen)
            else:
                params[name] = d.low + (d.high - d.low) * float(rng.random())
        yield params


def digest(controller) -> str:
    """sha256 of a controller's spec and realization bytes (parts in order)."""
    h = hashlib.sha256(json.dumps(controller.spec, sort_keys=True, default=repr).encode())
    for part in parts_of(controller):
        for matrix in (part.A, part.B, part.C, part.D):
            m = np.asarray(matrix, dtype=float)
            h.update(repr(m.shape).encode() + m.tobytes())
        h.update(type(part.D).__name__.encode())
    return h.hexdigest()


def parts_of(controller) -> list:
    parts = getattr(controller, "parts", None)
    return list(parts.values()) if parts else [controller]


def array(matrix) -> dict:
    """An array as JSON: its dtype, shape and entries as nested lists, floats
    as JSON numbers (exact: json writes repr), complex ones as [re, im]."""
    matrix = np.asarray(matrix)
    values = matrix.tolist()
    if matrix.dtype.kind == "c":
        values = np.stack([matrix.real, matrix.imag], axis=-1).tolist()
    return {"array": matrix.dtype.str, "shape": list(matrix.shape), "values": values}


def entries(side: dict) -> np.ndarray:
    """The entries of an :func:`array`, as complex numbers."""
    complex_ = side["array"][1] == "c"
    values = np.array(side["values"], dtype=float).reshape(side["shape"] + [2] * complex_)
    return values[..., 0] + 1j * values[..., 1] if complex_ else values.astype(complex)


def jsonable(value):
    """A spec as JSON, each list of numbers (a vector or a matrix) as an
    :func:`array`, a text of over 64 characters (a description) as its sha256."""
    if isinstance(value, str) and len(value) > 64:
        return "sha256 " + hashlib.sha256(value.encode()).hexdigest()
    if isinstance(value, dict):
        return {key: jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        try:
            numbers = np.asarray(value) if value else np.zeros(0)
        except ValueError:   # ragged
            numbers = None
        if numbers is not None and numbers.dtype.kind in "fic":
            return array(numbers)
        return [jsonable(item) for item in value]
    return json.loads(json.dumps(value, default=repr))


def controller_values(controller) -> dict:
    """A controller's spec and realization as JSON values. An ``ss`` part's
    A, B and C in the spec are ``"the realization's"`` when they are its
    entries exactly (so they are not written twice)."""
    parts = getattr(controller, "parts", None)
    spec = jsonable(controller.spec)
    realization = []
    for name, part in (parts.items() if parts else [(None, controller)]):
        matrices = [np.asarray(m, dtype=float) for m in (part.A, part.B, part.C, part.D)]
        part_spec = spec if name is None else spec[name]
        if part_spec.get("type") == "ss" and all(
                _holds(part_spec.get(key), m) for key, m in zip("ABC", matrices)):
            part_spec.update({key: "the realization's" for key in "ABC"})
        realization.append([array(m) for m in matrices] + [type(part.D).__name__])
    return {"spec": spec, "realization": realization}


def _holds(side, matrix: np.ndarray) -> bool:
    """Whether the spec's :func:`array` ``side`` is ``matrix``, bit for bit."""
    return (isinstance(side, dict) and side.get("array") == "<f8"
            and side["shape"] == list(matrix.shape)
            and np.array(side["values"], dtype=float).tobytes() == matrix.tobytes())


def prototype_values(discrete) -> dict:
    """A discretized prototype's root groups (each an array: float or complex)
    and gain as JSON values."""
    return {"zeros": [array(group) for group in discrete.zeros],
            "poles": [array(group) for group in discrete.poles], "gain": float(discrete.gain)}


def _within(now: np.ndarray, stored: np.ndarray) -> bool:
    """Every entry within RTOL of itself plus ATOL of the largest magnitude
    of ``stored``; the non-finite ones equal."""
    finite = np.isfinite(stored)
    if not (np.array_equal(finite, np.isfinite(now)) and np.all(now[~finite] == stored[~finite])):
        return False
    now, stored = now[finite], stored[finite]
    scale = np.max(np.abs(stored), initial=0.0)
    return bool(np.all(np.abs(now - stored) <= RTOL * np.abs(stored) + ATOL * scale))


def _shown(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 100 else text[:97] + "..."


def close(now, stored, where="") -> list[str]:
    """Where the values ``now`` differ from ``stored``: an :func:`array` of
    the same dtype and shape with its entries :func:`_within` the stored
    ones (a float as an array of one), anything else (keys, lengths, types,
    strings) equal."""
    differ = [f"{where}: {_shown(now)} for {_shown(stored)}"]
    if isinstance(stored, dict) and "array" in stored:
        if not (isinstance(now, dict) and now.keys() == stored.keys()
                and (now["array"], now["shape"]) == (stored["array"], stored["shape"])):
            return differ
        return [] if _within(entries(now), entries(stored)) else differ
    if isinstance(stored, dict):
        if not (isinstance(now, dict) and now.keys() == stored.keys()):
            return differ
        return [d for key in stored for d in close(now[key], stored[key], f"{where}/{key}")]
    if isinstance(stored, list):
        if not (isinstance(now, list) and len(now) == len(stored)):
            return differ
        return [d for i, (x, y) in enumerate(zip(now, stored)) for d in close(x, y, f"{where}/{i}")]
    if isinstance(stored, float) and type(now) is float:
        return [] if _within(np.array([now]), np.array([stored])) else differ
    return [] if type(now) is type(stored) and now == stored else differ


def optuna_params(structure, space, suggest) -> list[dict]:
    """The parameters of 50 trials of an Optuna random search (the floats a
    search gives)."""
    sampler = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=5))
    found = []
    for _ in range(50):
        trial = sampler.ask()
        found.append(suggest(trial, structure.distributions(space)))
        sampler.tell(trial, 0.0)
    return found


def outcomes(get_structure, suggest, design, from_dict, c2_params=None) -> dict:
    """Every case's digest, values or error with the given code, and the
    ``c2_best`` parameters (drawn by Optuna unless given)."""
    found = {}

    def record(key, make, exact):
        try:
            controller = make()
            found[key] = digest(controller) if exact else controller_values(controller)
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
            exact = method == "tustin" and name in REAL_ROOTS
            for i, params in enumerate([*samples(distributions, 60, seed=len(name)),
                                        *samples(distributions, 20, seed=7, widen=3.0)]):
                if name in BORDERLINE_FORM:
                    for form in ("tf", "ss"):
                        record(f"{name}/{method}/{i}/{form}",
                               lambda: structure.controller(params, space, form=form), exact)
                else:
                    record(f"{name}/{method}/{i}", lambda: structure.controller(params, space),
                           exact)
    for name in ("order5", "order9", "leadlag"):
        structure = get_structure(name)
        space = structure.validate_space({})   # Tustin
        for form in ("tf", "ss"):
            for i, params in enumerate(samples(structure.distributions(space), 20, seed=11)):
                record(f"{name}/{form}/{i}", lambda: structure.controller(params, space, form=form),
                       name in REAL_ROOTS)
    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    structure = get_structure(study["structure"])
    space = structure.validate_space(study["space"])
    assert space["discretization"] == "tustin"
    if c2_params is None:
        c2_params = optuna_params(structure, space, suggest)
    for i, params in enumerate(c2_params):
        record(f"c2_best/{i}", lambda: structure.controller(params, space), exact=False)
        record(f"c2_best/partial/{i}", lambda: structure.controller(params, study["space"]),
               exact=False)
    structure = get_structure("pid+notch+lead")
    space = structure.validate_space({})
    params = structure.params_of(from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5,
                                            "Tf": 0.01}), space)
    bad = {"no notch1_hz": {k: v for k, v in params.items() if k != "notch1_hz"},
           "no Kd": {k: v for k, v in params.items() if k != "Kd"},
           "text": {**params, "lead1_ratio": "x"}, "negative Tf": {**params, "Tf": -0.01},
           "huge Kp": {**params, "Kp": 1e300}, "huge Kd": {**params, "Kd": 1e49}}
    for label, values in bad.items():
        record(f"error/{label}", lambda: structure.controller(values, space), True)
    for label, bad_space in (("zero hz", {"notch_hz": [0.0, 1.0]}),
                             ("euler", {"discretization": "euler"}), ("nope", {"nope": 1})):
        record(f"error/space {label}", lambda: structure.controller(params, bad_space), True)
    rng = np.random.default_rng(3)
    for i in range(120):
        prototype = design.Prototype(0.1 + 9.9 * float(rng.random()), bool(rng.integers(2)))
        for _ in range(int(rng.integers(1, 6))):
            zero = bool(rng.integers(2))
            hz = log_uniform(rng, 0.5, 900.0)
            if rng.integers(2):
                prototype.add_real(hz, zero)
            else:
                prototype.add_pair(hz, 0.01 + 2.99 * float(rng.random()), zero)
        if len(prototype.zeros) > len(prototype.poles) + (not prototype.integrator):
            continue
        for method in design.DISCRETIZATIONS:
            discrete = prototype.discretize(method)
            found[f"prototype/{i}/{method}"] = prototype_values(discrete)
            try:
                found[f"prototype/{i}/{method}/ss"] = [array(m) for m in discrete.state_space()]
            except (ValueError, IndexError) as error:   # chunks that do not pair
                found[f"prototype/{i}/{method}/ss"] = f"error {type(error).__name__}"
    parts = [from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5, "Tf": 0.01}),
             from_dict({"type": "tf", "num": [0.5, -0.2, 0.1], "den": [1.0, -0.5, 0.06]}),
             from_dict({"type": "tf", "num": [2.5], "den": [1.0]}),   # order 0
             from_dict({"type": "ss", "A": [[0.5]], "B": [-1.0], "C": [0.0], "D": -0.0})]
    for k in range(1, len(parts) + 1):
        for direction, order in (("forward", parts[:k]), ("reverse", parts[:k][::-1])):
            record(f"series/{k}/{direction}", lambda: design.series(*order, description="d"), True)
    return {"outcomes": found, "c2_best params": c2_params}


def current(c2_params=None) -> dict:
    from objectives import design
    from objectives.controller import from_dict
    from tuner.spaces import get_structure, suggest

    return outcomes(get_structure, suggest, design, from_dict, c2_params)


@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads(DATA.read_text())


def same(key: str, now, stored) -> list[str]:
    """Where case ``key``'s outcome ``now`` differs from the stored one: a
    digest or an error exactly (see GROWN_LISTS), values by :func:`close`."""
    if not isinstance(stored, str):
        return close(now, stored)
    if now == stored or (key in GROWN_LISTS and isinstance(now, str) and stored.endswith(")")
                         and now.startswith(stored[:-1] + ", ") and now.endswith(")")):
        return []
    return [f"{now} for {stored}"]


def test_every_controller_and_error_is_the_former_one(expected):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    now = current(expected["c2_best params"])["outcomes"]
    stored = expected["outcomes"]
    assert now.keys() == stored.keys()
    differ = {key: found for key in stored if (found := same(key, now[key], stored[key]))}
    assert not differ, (f"{len(differ)} of {len(stored)} differ, e.g. "
                        f"{dict(list(differ.items())[:3])}")
    # The sample has controllers, errors, both realizations of prototypes, and
    # both digests and values.
    assert sum(isinstance(v, str) and v.startswith("error") for v in now.values()) >= 9
    assert sum(not isinstance(v, str) for v in now.values()) > 2500
    assert sum(isinstance(v, str) and len(v) == 64 for v in now.values()) > 400
    assert len(now) > 3000


def test_optuna_gives_the_stored_c2_best_parameters(expected):
    """The replayed parameters are what Optuna draws with the current code, to
    within the last bits of ``math.exp`` (1 ulp in each glibc build)."""
    from tuner.spaces import get_structure, suggest

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    structure = get_structure(study["structure"])
    drawn = optuna_params(structure, structure.validate_space(study["space"]), suggest)
    stored = expected["c2_best params"]
    assert len(drawn) == len(stored) == 50
    for now, then in zip(drawn, stored):
        assert now.keys() == then.keys()
        assert all(math.isclose(now[k], then[k], rel_tol=1e-14) for k in then), (now, then)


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
    found = current()
    # One case a line.
    lines = [f"{json.dumps(key)}: {json.dumps(value, separators=(',', ':'))}"
             for key, value in sorted(found["outcomes"].items())]
    DATA.write_text('{"c2_best params": ' + json.dumps(found["c2_best params"]) + ',\n'
                    '"outcomes": {\n' + ",\n".join(lines) + "\n}}\n")
    print(f"wrote {DATA}", file=sys.stderr)
