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

The file must hold on any x86-64 machine, not only the one that wrote it, so
what it keeps follows from which results are the same bits everywhere:

* float ``+ - * /`` and ``sqrt`` are correctly rounded (IEEE 754), so Python's
  and numpy's arithmetic are; so is ``np.poly`` (its two-term convolutions
  gave the same bits on every x86-64 kernel of numpy's OpenBLAS, Katmai to
  SkylakeX);
* ``exp``, ``log``, ``sin``, ``cos`` are not: glibc picks an FMA or an SSE2
  build of them by CPU (their ``exp`` differ in about 7 of 10,000
  arguments), and numpy's float64 ``np.exp``/``np.log`` have AVX-512 kernels
  of their own (``np.exp`` differs from glibc's in about 5 of 100). Nor is
  LAPACK (``np.linalg.eigvals``) from one OpenBLAS kernel to another.

So the cases' parameters are drawn with arithmetic and square roots only
(:func:`log_uniform`; an earlier version drew prototype frequencies with
``np.exp``, and 20 digests written on a machine without AVX-512 failed on one
with it), and the ``c2_best`` ones, which Optuna draws with ``math.exp``,
are stored and replayed (the test still checks that Optuna gives them). Then:

* what is made with arithmetic alone (Tustin, the PID, cascades and series,
  the ``tf`` and ``ss`` forms of Tustin designs) is kept as a sha256 digest,
  compared bit for bit. ``np.roots`` (LAPACK) only decides between a ``tf``
  and a cascade ``ss`` (``Discrete.holds``), by a margin far above its last
  bits;
* what goes through pole-zero matching (``z = exp(s Ts)``: numpy's complex
  exp, which calls glibc's ``exp``, ``cos`` and ``sin``) is kept as its values
  and compared to within :data:`RTOL` (see :func:`close`);
* errors are compared exactly (their messages hold no such numbers).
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

#: Matched values agree to within RTOL of the magnitude of their array (see
#: :func:`close`). glibc's exp, cos and sin are within 1 ulp (2.2e-16) in each
#: build, so two machines' matched roots differ by a few ulps; the sums and
#: products of a realization carry that at most as far as their condition
#: allows: with every libm result of the cases moved by 2 ulps at random, the
#: worst deviation was MEASURED_WORST. RTOL leaves a margin of about 100
#: above it, and is still 1e-4 of a parameter change in the 7th digit (which
#: moves a root, a coefficient or the gain by 1e-7 of its size and more).
RTOL = 1e-11
MEASURED_WORST = None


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
            array = np.asarray(matrix, dtype=float)
            h.update(repr(array.shape).encode() + array.tobytes())
        h.update(type(part.D).__name__.encode())
    return h.hexdigest()


def parts_of(controller) -> list:
    parts = getattr(controller, "parts", None)
    return list(parts.values()) if parts else [controller]


def number(x):
    """A float as a JSON number (exact: json writes repr), a complex as [re, im]."""
    return [float(x.real), float(x.imag)] if isinstance(x, complex) else float(x)


def array(matrix, dtype=None) -> dict:
    """An array as JSON: its dtype, shape and entries (row-major)."""
    matrix = np.asarray(matrix, dtype=dtype)
    return {"array": matrix.dtype.str, "shape": list(matrix.shape),
            "values": [number(x) for x in matrix.ravel().tolist()]}


def controller_values(controller) -> dict:
    """A controller's spec and realization as JSON values."""
    return {"spec": json.loads(json.dumps(controller.spec, default=repr)),
            "realization": [[array(m, float) for m in (part.A, part.B, part.C, part.D)]
                            + [type(part.D).__name__] for part in parts_of(controller)]}


def prototype_values(discrete) -> dict:
    """A discretized prototype's root groups and gain as JSON values."""
    def groups(roots):
        return [[number(r) for r in group] for group in roots]
    return {"zeros": groups(discrete.zeros), "poles": groups(discrete.poles),
            "gain": float(discrete.gain)}


def close(now, stored, where="") -> list[str]:
    """Where ``now`` differs from ``stored``: each array (a list of numbers)
    of entries within RTOL of the largest magnitude among them, a number
    within RTOL of its own, anything else (keys, shapes, types, strings)
    equal."""
    if isinstance(stored, dict) or isinstance(now, dict):
        if not (isinstance(stored, dict) and isinstance(now, dict)) or now.keys() != stored.keys():
            return [f"{where}: keys {sorted(now) if isinstance(now, dict) else now!r}"]
        if "array" in stored:
            if (now["array"], now["shape"]) != (stored["array"], stored["shape"]):
                return [f"{where}: {now['array']} {now['shape']} for "
                        f"{stored['array']} {stored['shape']}"]
            return close(now["values"], stored["values"], where)
        return [d for key in stored for d in close(now[key], stored[key], f"{where}/{key}")]
    if isinstance(stored, list) and stored and all(
            isinstance(x, float) or (isinstance(x, list) and len(x) == 2
                                     and all(isinstance(y, float) for y in x)) for x in stored):
        # Entries of one array: floats, or complex ones as [re, im].
        kinds = [isinstance(x, float) for x in stored]
        if not (isinstance(now, list) and len(now) == len(stored)
                and [isinstance(x, float) for x in now] == kinds):
            return [f"{where}: {now!r} for {stored!r}"]
        a = np.array([complex(*x) if isinstance(x, list) else x for x in now], dtype=complex)
        b = np.array([complex(*x) if isinstance(x, list) else x for x in stored], dtype=complex)
        if not (np.all(np.isfinite(a) == np.isfinite(b)) and np.all(a[~np.isfinite(b)]
                                                                    == b[~np.isfinite(b)])):
            return [f"{where}: {now!r} for {stored!r}"]
        finite = np.isfinite(b)
        scale = np.max(np.abs(b[finite]), initial=0.0)
        deviation = np.max(np.abs(a[finite] - b[finite]), initial=0.0)
        if deviation > RTOL * scale:
            return [f"{where}: off by {deviation:.3g} of {scale:.3g}"]
        return []
    if isinstance(stored, float) and isinstance(now, float) and stored != now:
        if not (abs(now - stored) <= RTOL * abs(stored)):
            return [f"{where}: {now!r} for {stored!r}"]
        return []
    if isinstance(stored, list) and isinstance(now, list) and len(now) == len(stored):
        return [d for i, (x, y) in enumerate(zip(now, stored)) for d in close(x, y, f"{where}/{i}")]
    return [] if now == stored and type(now) is type(stored) else [f"{where}: {now!r} for {stored!r}"]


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

    def record(key, make, exact=True):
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
            for i, params in enumerate([*samples(distributions, 60, seed=len(name)),
                                        *samples(distributions, 20, seed=7, widen=3.0)]):
                record(f"{name}/{method}/{i}", lambda: structure.controller(params, space),
                       exact=method == "tustin")
    for name in ("order5", "order9", "leadlag"):
        structure = get_structure(name)
        space = structure.validate_space({})   # Tustin
        for form in ("tf", "ss"):
            for i, params in enumerate(samples(structure.distributions(space), 20, seed=11)):
                record(f"{name}/{form}/{i}", lambda: structure.controller(params, space, form=form))
    study = tomllib.loads((ROOT / "studies" / "c2_best.toml").read_text())
    structure = get_structure(study["structure"])
    space = structure.validate_space(study["space"])
    assert space["discretization"] == "tustin"
    if c2_params is None:
        c2_params = optuna_params(structure, space, suggest)
    for i, params in enumerate(c2_params):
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
            exact = method == "tustin"
            discrete = prototype.discretize(method)
            found[f"prototype/{i}/{method}"] = (hashlib.sha256(repr(
                (discrete.zeros, discrete.poles, float(discrete.gain).hex())).encode()).hexdigest()
                if exact else prototype_values(discrete))
            try:
                realization = [np.asarray(m) for m in discrete.state_space()]
                found[f"prototype/{i}/{method}/ss"] = (hashlib.sha256(b"".join(
                    repr((m.shape, m.dtype.str)).encode() + m.tobytes()
                    for m in realization)).hexdigest()
                    if exact else [array(m) for m in realization])
            except (ValueError, IndexError) as error:   # chunks that do not pair
                found[f"prototype/{i}/{method}/ss"] = f"error {type(error).__name__}"
    parts = [from_dict({"type": "pid", "Kp": 3.0, "Ki": 7.0, "Kd": 0.5, "Tf": 0.01}),
             from_dict({"type": "tf", "num": [0.5, -0.2, 0.1], "den": [1.0, -0.5, 0.06]}),
             from_dict({"type": "tf", "num": [2.5], "den": [1.0]}),   # order 0
             from_dict({"type": "ss", "A": [[0.5]], "B": [-1.0], "C": [0.0], "D": -0.0})]
    for k in range(1, len(parts) + 1):
        for direction, order in (("forward", parts[:k]), ("reverse", parts[:k][::-1])):
            record(f"series/{k}/{direction}", lambda: design.series(*order, description="d"))
    return {"outcomes": found, "c2_best params": c2_params}


def current(c2_params=None) -> dict:
    from objectives import design
    from objectives.controller import from_dict
    from tuner.spaces import get_structure, suggest

    return outcomes(get_structure, suggest, design, from_dict, c2_params)


@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads(DATA.read_text())


def test_every_controller_and_error_is_the_former_one(expected):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    now = current(expected["c2_best params"])["outcomes"]
    stored = expected["outcomes"]
    assert now.keys() == stored.keys()
    differ = {key: (close(now[key], stored[key]) if isinstance(stored[key], (dict, list))
                    else [] if now[key] == stored[key] else [f"{now[key]} for {stored[key]}"])
              for key in stored}
    differ = {key: found for key, found in differ.items() if found}
    assert not differ, (f"{len(differ)} of {len(stored)} differ, e.g. "
                        f"{dict(list(differ.items())[:3])}")
    # The sample has controllers, errors, both realizations of prototypes, and
    # both digests and values.
    assert sum(isinstance(v, str) and v.startswith("error") for v in now.values()) >= 9
    assert sum(isinstance(v, dict) for v in now.values()) > 1000
    assert sum(isinstance(v, str) and len(v) == 64 for v in now.values()) > 1500
    assert len(now) > 2000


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
