"""The Python API: what the command line does, as functions for notebooks and scripts.

Each function calls the code its command runs (``evaluate``, ``run``,
``show``, ``export``) and raises :class:`tuner.errors.InputError` with the
command's one-line message where the command would print it and exit 2.
``import tuner`` imports none of this (``tuner.__getattr__`` does on first
use), and this module imports the evaluator (CasADi) and Optuna only in the
functions that need them. docs/api.md shows it at work.

A study is given as a study file's path, as a dict of the same keys (written
to a study file in ``base_dir``, so that the command line can show, export or
continue it too), as a :class:`~tuner.study.LoadedStudy`, or as a :class:`Run`.
The names ``tuner`` gives are ``tuner.API``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from objectives.controller import (
    AnyController,
    Controller,
    ControllerError,
    MultiInputController,
    MultiSensorController,
    from_dict,
    load,
)
from tuner.ccode import C_FORMS
from tuner.errors import InputError
from tuner.export import export as export_study
from tuner.export import read_studies
from tuner.records import CONTROLLER, StoredTrial, is_feasible
from tuner.spaces import SpaceError, get_structure
from tuner.study import LoadedStudy, Study, load_study_file

if TYPE_CHECKING:
    from objectives.evaluate import Evaluation

#: A controller as the API takes it: an object, a controller file's path, or its dict.
ControllerLike = AnyController | str | Path | Mapping[str, Any]
#: First line of a study file written from a dict: only such a file is ever rewritten.
GENERATED_HEADER = "# Written by tuner.run (or tuner.load_study) from a dict; rewritten from it each time.\n"


# --- Controllers ------------------------------------------------------------------------


def load_controller(path: str | Path) -> AnyController:
    """Read a controller file (``pid``, ``tf``, ``ss`` or ``two_sensor``, README *Evaluate*).

    Raises
    ------
    InputError
        The file cannot be read or is not a controller; the message names it.
    """
    try:
        return load(path)
    except ControllerError as exc:
        raise InputError(str(exc)) from None


def controller(spec: Mapping[str, Any]) -> AnyController:
    """A controller from a controller file's dict, e.g.
    ``{"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042}``.

    Raises
    ------
    InputError
        ``spec`` is not a valid controller description.
    """
    try:
        return from_dict(dict(spec) if isinstance(spec, Mapping) else spec)
    except ControllerError as exc:
        raise InputError(f"controller: {exc}") from None


def design(structure: str, params: Mapping[str, float],
           space: Mapping[str, Any] | None = None) -> AnyController:
    """The controller of a structure (``"pid+notch"``, ``"order5"``, ..) at
    ``params``, e.g. a trial's parameters (:attr:`Best.params`).

    ``space``: the study's ``[space]`` settings, where the structure has
    options (``discretization``, ``integrator``); default: the structure's.

    Raises
    ------
    InputError
        An unknown structure, a bad space, or a missing parameter.
    """
    try:
        shape = get_structure(structure)
    except SpaceError as exc:
        raise InputError(str(exc)) from None   # it names the structure
    try:
        return shape.controller(dict(params), shape.validate_space(dict(space or {})))
    except SpaceError as exc:
        raise InputError(f"structure {structure!r}: {exc}") from None


def _controller_of(value: ControllerLike) -> AnyController:
    if isinstance(value, (Controller, MultiSensorController, MultiInputController)):
        return value
    if isinstance(value, Mapping):
        return controller(value)
    return load_controller(value)


def evaluate(c2: ControllerLike, c1: ControllerLike | None = None,
             n_jobs: int | None = None, plant: str | os.PathLike = "benchmark",
             sets: str | os.PathLike | None = None) -> Evaluation:
    """Score a design on the benchmark (or a plant of one's own), as ``python -m
    tuner evaluate`` does.

    Parameters
    ----------
    c2 : Controller, path or dict
        C2 (for M1 and M2), and C1 too unless ``c1`` is given.
    c1 : Controller, path or dict, optional
        C1 (for Mnom).
    n_jobs : int, optional
        Threads for the runs (default: all cores).
    plant, sets : path, optional
        A plant file and its sets (docs/plants.md), as ``evaluate --plant
        --sets``; default the benchmark's.

    Returns
    -------
    objectives.evaluate.Evaluation
        ``V_nom``, ``V1``, ``V2``, ``V``, ``V_C2`` (None only where a run
        diverged), ``feasible``, ``violations`` (constraint, model, value,
        amount), ``measures`` (``"nom"``, ``"M1"``, ``"M2"``: the 15 measures,
        worst over the set), ``worst_model(set, measure)``, and ``to_dict()``
        (``evaluate --json``'s object).
    """
    from objectives.evaluate import Evaluator

    if n_jobs is not None and (not isinstance(n_jobs, int) or isinstance(n_jobs, bool)
                               or n_jobs < 1):
        raise InputError(f"n_jobs={n_jobs!r}: use a whole number of at least 1, or None for "
                         "all cores")
    design_c2 = _controller_of(c2)
    design_c1 = None if c1 is None else _controller_of(c1)
    from objectives.plant_file import PlantFileError
    from objectives.plant_models import load_model_sets
    from objectives.uncertainty import SetsFileError

    try:
        models = load_model_sets(plant, sets)
    except (PlantFileError, SetsFileError) as exc:
        raise InputError(str(exc)) from None
    evaluator = Evaluator(n_jobs=n_jobs, models=models)
    try:
        return evaluator.evaluate(design_c2, design_c1)
    finally:
        evaluator.executor.close()


# --- Records ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Best:
    """The best feasible trial of one search of a study.

    Attributes
    ----------
    study : str
        The search's study name in the storage (``NAME``, or ``NAME.c1`` /
        ``NAME.c2`` for target both).
    role : str
        ``"C1"`` or ``"C2"``.
    trial : tuner.records.StoredTrial
        The trial as stored: ``number``, ``state``, ``values``, ``params``,
        ``user_attrs`` (``V_nom``, ``V1``, ``V2``, ``V``, ``V_C2``, the
        measures, ``violations``, ``source``, ..).
    values : Mapping[str, float]
        Its objective values by objective name (e.g. ``{"V_C2": 102.99}``).
    controller : Controller or MultiSensorController
        The controller it evaluated (what ``export`` writes).
    """

    study: str
    role: str
    trial: StoredTrial
    values: Mapping[str, float]
    controller: AnyController = field(compare=False)   # its arrays have no truth value; the trial holds it

    def __repr__(self) -> str:   # the trial's ~60 attributes left out
        return (f"Best(study={self.study!r}, role={self.role!r}, number={self.number}, "
                f"values={dict(self.values)!r}, params={dict(self.params)!r})")

    @property
    def number(self) -> int:
        return self.trial.number

    @property
    def params(self) -> Mapping[str, Any]:
        """The structure's parameters (empty for an enqueued controller that is no point of it)."""
        return self.trial.params

    @property
    def feasible(self) -> bool:
        return is_feasible(self.trial)


@dataclass(frozen=True)
class Run:
    """What :func:`run` did.

    Attributes
    ----------
    study : tuner.study.LoadedStudy
        The study, with the overrides; pass it to :func:`best` or :func:`export`.
    exit_code : int
        ``python -m tuner run``'s: 0, or 128 + the signal's number if a signal
        (Ctrl-C: 130) stopped it after the current trial.
    best : Mapping[str, Best]
        The best feasible trial per role (``"C1"``, ``"C2"``), for the roles
        that have one.
    """

    study: LoadedStudy
    exit_code: int
    best: Mapping[str, Best]


#: A study as the API takes it: a study file's path, its keys as a dict, a
#: loaded study, or a :class:`Run` of it.
StudyLike = str | Path | Mapping[str, Any] | LoadedStudy | Run


# --- Studies ----------------------------------------------------------------------------


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
#: A study name, as the study file's ``name`` field allows (a file name too).
_NAME = re.compile(next(m.pattern for m in Study.model_fields["name"].metadata
                        if getattr(m, "pattern", None)))


def _toml_key(key: Any) -> str:
    text = str(key)
    return text if _BARE_KEY.fullmatch(text) else json.dumps(text, ensure_ascii=False)


def _toml_value(value: Any) -> str:
    # A JSON string, number, boolean or array is TOML too; tables are inline.
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}"
                               for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if value is None:
        raise ValueError("None inside a value (leave the key out for its default)")
    return json.dumps(value, ensure_ascii=False, allow_nan=False)


def study_file_text(study: Mapping[str, Any]) -> str:
    """A study dict as study-file TOML (keys whose value is None are left out:
    their defaults apply).

    Raises
    ------
    InputError
        A value TOML cannot hold (NaN, an object that is not a str, number,
        bool, list or dict).
    """
    lines = [GENERATED_HEADER.rstrip("\n")]
    for key, value in study.items():
        if value is None:
            continue
        try:
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
        except (TypeError, ValueError) as exc:
            raise InputError(f"study dict: field '{key}': {value!r} is not a study-file value "
                             f"({exc})") from None
    return "\n".join(lines) + "\n"


def write_study_file(study: Mapping[str, Any], base_dir: str | Path = ".") -> Path:
    """Write a study dict as ``base_dir/NAME.toml`` (``study.toml`` while it
    has no valid name: loading it then says why), never over a file that
    this function did not write."""
    if not isinstance(study, Mapping):
        raise InputError(f"study: expected a study file's path or a dict of its keys, "
                         f"got {type(study).__name__}")
    name = study.get("name")
    stem = name if isinstance(name, str) and _NAME.fullmatch(name) else "study"
    path = Path(base_dir) / f"{stem}.toml"
    text = study_file_text(study)
    try:
        if path.exists() and not path.read_text(errors="replace").startswith(GENERATED_HEADER):
            raise InputError(f"{path}: a study file not written from a dict is there; "
                             f"run it as a file (tuner.run({str(path)!r})) or give another "
                             "base_dir or name")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the study file ({exc.strerror or exc})") from None
    return path


def load_study(study: StudyLike, base_dir: str | Path = ".") -> LoadedStudy:
    """The validated study of a study file's path, a dict of its keys, a
    loaded study (returned as is) or a :class:`Run` (its study).

    A dict is written to ``base_dir/NAME.toml`` first (:func:`write_study_file`),
    so that its relative paths (``storage``, ``results``, ``enqueue``) are
    ``base_dir``'s, as a file's are its folder's, and so that the command line
    can show, export or continue it.

    Raises
    ------
    InputError
        The study file's one-line message (field and problem).
    """
    if isinstance(study, Run):
        return study.study
    if isinstance(study, LoadedStudy):
        return study
    if isinstance(study, (str, Path)):
        return load_study_file(study)
    return load_study_file(write_study_file(study, base_dir))


def _with_overrides(loaded: LoadedStudy, overrides: Mapping[str, Any]) -> LoadedStudy:
    """``loaded`` with the given study keys replaced, validated as the file's are."""
    given = {key: value for key, value in overrides.items() if value is not None}
    if not given:
        return loaded
    try:
        study = Study.model_validate({**loaded.study.model_dump(), **given})
    except ValidationError as exc:
        error = exc.errors()[0]
        key = error["loc"][0] if error["loc"] else next(iter(given))
        message = error["msg"].removeprefix("Value error, ")
        raise InputError(f"{key}={given.get(key)!r}: {message}") from None
    return LoadedStudy(loaded.path, study, loaded.structure, loaded.space, loaded.enqueued)


# --- Results ----------------------------------------------------------------------------


def _bests(loaded: LoadedStudy) -> dict[str, Best]:
    settings = loaded.study
    try:
        stored = read_studies(settings.storage_url, settings.name, settings.target)
    except InputError as exc:
        raise InputError(f"{loaded.path}: {exc}") from None
    bests = {}
    for role, study in stored.items():
        trial = study.best
        if trial is None:
            continue
        try:
            chosen = from_dict(trial.user_attrs.get(CONTROLLER))
        except ControllerError as exc:
            raise InputError(f"{loaded.path}: trial {trial.number} of study {study.name!r} "
                             f"holds no usable controller: {exc}") from None
        bests[role] = Best(study.name, role, trial, dict(zip(study.objectives, trial.values)),
                           chosen)
    return bests


def best(study: StudyLike, role: str | None = None, base_dir: str | Path = ".") -> Best:
    """The best feasible trial of a study, read as ``show`` reads it (an
    SQLite file without Optuna).

    Parameters
    ----------
    study : path, dict or LoadedStudy
        The study (see :func:`load_study`).
    role : {"C1", "C2"}, optional
        Which search; needed for target both only.

    Raises
    ------
    InputError
        A bad study file, no study stored yet, no feasible trial yet, or no
        ``role`` for target both.
    """
    loaded = load_study(study, base_dir)
    roles = loaded.study.roles
    if role is None and len(roles) > 1:
        raise InputError(f"{loaded.path}: target both has two searches; pass role='C1' or "
                         "role='C2'")
    role = roles[0] if role is None else role
    if role not in roles:
        raise InputError(f"{loaded.path}: role {role!r}: the study's roles are "
                         f"{', '.join(roles)}")
    found = _bests(loaded)
    if role not in found:
        raise InputError(f"{loaded.path}: no feasible trial yet in study "
                         f"{loaded.study.study_name(role)!r}")
    return found[role]


def run(study: StudyLike, base_dir: str | Path = ".", *, n_trials: int | None = None,
        timeout: float | None = None, budget: float | None = None, n_jobs: int | None = None,
        workers: int | None = None, cluster: str | None = None) -> Run:
    """Run, or continue, a study, as ``python -m tuner run`` does: its
    progress and closing summary are printed, every trial is stored, and
    running it again continues it.

    Parameters
    ----------
    study : path, dict or LoadedStudy
        The study (see :func:`load_study`; a dict's relative paths are ``base_dir``'s).
    n_trials, timeout, budget, n_jobs, workers, cluster : optional
        Replace the study file's keys of these names for this run, checked
        as the file's are (``run --budget``, ``--workers``, ``--cluster``
        do the same). ``n_trials`` and ``budget`` are the study's totals,
        the stored trials included.

    Returns
    -------
    Run
        The study, the exit code and the best trial per role.
    """
    from tuner.orchestration import run_study

    loaded = _with_overrides(load_study(study, base_dir), {
        "n_trials": n_trials, "timeout": timeout, "budget": budget, "n_jobs": n_jobs,
        "workers": workers, "cluster": cluster})
    code = run_study(loaded)
    try:
        bests = _bests(loaded)
    except InputError:   # target both stopped before its C1 search was created
        bests = {}
    return Run(loaded, code, bests)


def export(study: StudyLike, out_dir: str | Path | None = None,
           base_dir: str | Path = ".", c_form: str | None = None) -> list[Path]:
    """Write the study's best controller(s), Pareto and trial tables and
    coefficients, as ``python -m tuner export`` does.

    ``out_dir``: default the study's results folder (``results/NAME``);
    ``c_form``: also the C code in that form (``"sos"`` or ``"ss"``, as
    ``export --format c --c-form``). Returns the written paths.

    Raises
    ------
    InputError
        No study stored yet, or no feasible trial (then nothing is written).
    """
    if c_form is not None and c_form not in C_FORMS:
        raise InputError(f"c_form {c_form!r}: use one of {', '.join(C_FORMS)} (or None)")
    loaded = load_study(study, base_dir)
    settings = loaded.study
    try:
        return export_study(settings.storage_url, settings.name, settings.target,
                            Path(out_dir) if out_dir is not None else settings.results_dir,
                            c_form)
    except InputError as exc:
        raise InputError(f"{loaded.path}: {exc}") from None
