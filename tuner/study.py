"""Study files (TOML): what to tune, how, and where to store it.

A study file is validated completely before anything runs or touches the
storage; every problem is a :class:`StudyFileError` with one line naming the
file and the field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    PositiveInt,
    ValidationError,
    field_validator,
    model_validator,
)

from objectives import benchmark as bm
from objectives.controller import Controller, ControllerFileError, load
from objectives.models import ModelSets, benchmark_model_sets
from objectives.plant_file import BENCHMARK, PlantFileError
from objectives.plant_models import load_model_sets, models_record
from objectives.uncertainty import SetsFileError
from tuner.cluster_url import cluster_problem
from tuner.errors import InputError
from tuner.sampler_kinds import RESTARTS, SAMPLERS, sampler_help
from tuner.spaces import SpaceError, Structure, get_structure
from tuner.storage_url import resolve_sqlite_url, storage_problem

if TYPE_CHECKING:
    from tuner.storage import TunerStorage

# Reading a study file imports no database package (show, run --help): Optuna
# and SQLAlchemy are imported by the storage, when it is opened.

TARGETS = ("c1", "c2", "both")
#: CMA-ES's default step, as a fraction of each parameter's (log) range; chosen
#: by measurement on the shipped studies (README, *Search progress*).
DEFAULT_SIGMA0 = 0.04
#: Objective names per role, and each role's default (the table of objectives,
#: :mod:`objectives.benchmark`); a measure name means its worst value over the
#: role's scored runs.
OBJECTIVES = bm.OBJECTIVES
DEFAULT_OBJECTIVE = bm.DEFAULT_OBJECTIVE
#: The largest seed a study file may give: every sampler takes 0 .. 2**32 - 1.
MAX_SEED = 2**32 - 1


def study_names(name: str, target: str) -> dict[str, str]:
    """The Optuna study name per role: ``{"C1": name}``, ``{"C2": name}``, or
    ``{"C1": name + ".c1", "C2": name + ".c2"}`` for target ``both``."""
    if target not in TARGETS:
        raise ValueError(f"unknown target {target!r} (use one of {', '.join(TARGETS)})")
    if target == "both":
        return {"C1": f"{name}.c1", "C2": f"{name}.c2"}
    return {"C1" if target == "c1" else "C2": name}


class StudyFileError(InputError):
    """A study file that cannot be used; the message is one line."""


class Study(BaseModel):
    """The contents of a study file."""

    # Strict: a TOML string or boolean is never taken for a number.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    # Not "." or "..": the name is a folder under results/.
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=100)
    storage: str | None = None                    # relative sqlite paths: to this file's folder
    results: str | None = None                    # folder of run logs and exports (the same)
    target: Literal["c1", "c2", "both"] = "c2"
    structure: str = "pid"
    space: dict[str, Any] = Field(default_factory=dict)
    sampler: str | None = None                    # default: cmaes, or nsga2 for several objectives
    sigma0: float | None = Field(default=None, gt=0, le=1)   # cmaes step, fraction of each range
    population: int | None = Field(default=None, ge=4, le=1000)   # cmaes' first population
                                                  # (default: 4 + 3 ln(parameters))
    restart: Literal[RESTARTS] | None = None      # where a stalled cmaes restarts
                                                  # (default: best; see tuner.samplers)
    early_stopping: bool | None = None            # stop trials that cannot beat the incumbent
                                                  # (default: on for cmaes)
    seed: int | None = None
    n_trials: PositiveInt | None = None
    # Simulation work per search, in run-equivalents (27 s of closed loop each;
    # tuner.budget): the same file gives the same trials on any machine.
    budget: PositiveFloat | None = Field(default=None, allow_inf_nan=False)
    # Target both: the C1 search's budget, if not `budget` (a C1 trial simulates
    # Mnom alone, about a tenth of a C2 trial's work).
    c1_budget: PositiveFloat | None = Field(default=None, allow_inf_nan=False)
    timeout: PositiveFloat | None = Field(default=None, allow_inf_nan=False)  # seconds, per search
    n_jobs: PositiveInt | None = None             # cores per search (default: all, shared out
                                                  # among the workers): processes evaluating
                                                  # CMA-ES samples ahead (at most 4), else
                                                  # threads per evaluation
    workers: PositiveInt = Field(default=1, le=256)   # processes on the study
    cluster: str | None = None                    # Dask scheduler, tcp://HOST:PORT
    objectives: list[str] | None = None
    enqueue: list[str] = Field(default_factory=list)   # controller files, relative to this file
    refine_top: int = Field(default=0, ge=0)      # refine the K best trials after the run
    heartbeat_interval: PositiveInt = 10          # seconds between trial heartbeats
    plant: str = Field(default="benchmark", min_length=1)   # a plant file, relative to this
                                                  # file, or the built-in "benchmark"
    sets: str | None = Field(default=None, min_length=1)   # its uncertainty sets: a CSV of
                                                  # models or a TOML recipe (default: the
                                                  # benchmark's, or its recipe around the plant)
    grace_period: PositiveInt | None = None       # seconds before a silent trial is failed

    @field_validator("storage")
    @classmethod
    def _storage_given(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("empty; remove the key for the default sqlite:///results/NAME.db")
        return value

    @field_validator("cluster")
    @classmethod
    def _cluster_address(cls, value: str | None) -> str | None:
        problem = None if value is None else cluster_problem(value)
        if problem:
            raise ValueError(problem)
        return value

    @field_validator("seed")
    @classmethod
    def _seed_in_range(cls, value: int | None) -> int | None:
        if value is not None and not 0 <= value <= MAX_SEED:
            raise ValueError(f"must be from 0 to {MAX_SEED} (2**32 - 1), got {value}")
        return value

    @field_validator("structure")
    @classmethod
    def _known_structure(cls, value: str) -> str:
        get_structure(value)  # raises SpaceError, reported with the field
        return value

    @field_validator("sampler")
    @classmethod
    def _known_sampler(cls, value: str | None) -> str | None:
        if value is not None and value not in SAMPLERS:
            raise ValueError(f"unknown sampler {value!r} (use {sampler_help()})")
        if value is not None and SAMPLERS[value].missing():
            raise ValueError(f"sampler {value} needs the package {SAMPLERS[value].missing()}, "
                             f"which is not installed (pip install '.[{value}]', or use another "
                             "sampler)")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> "Study":
        if self.n_trials is None and self.timeout is None and self.budget is None:
            raise ValueError("set budget, n_trials or timeout (any of them) so the study ends")
        if self.c1_budget is not None and self.target != "both":
            raise ValueError("'c1_budget' is for target both (the C1 search of the pair); "
                             "for one controller set 'budget'")
        if self.objectives is not None:
            if self.target == "both":
                raise ValueError("'objectives' needs target c1 or c2 (target both runs two "
                                 "single-objective searches)")
            if not self.objectives:
                raise ValueError("'objectives' must name at least one objective")
            if len(set(self.objectives)) != len(self.objectives):
                raise ValueError(f"'objectives' repeats a name: {self.objectives}")
            allowed = OBJECTIVES[self.roles[0]]
            unknown = [o for o in self.objectives if o not in allowed]
            if unknown:
                raise ValueError(f"unknown objective {unknown[0]!r} for target {self.target} "
                                 f"(use {', '.join(allowed)})")
        several = bool(self.objectives) and len(self.objectives) > 1
        if several and not SAMPLERS[self.sampler_name].multi_objective:
            allowed = ", ".join(k.name for k in SAMPLERS.values() if k.multi_objective)
            raise ValueError(f"sampler {self.sampler_name} is single-objective; use one of "
                             f"{allowed} for several objectives")
        for key in ("sigma0", "population", "restart"):
            if getattr(self, key) is not None and self.sampler_name != "cmaes":
                raise ValueError(f"'{key}' is CMA-ES's; sampler {self.sampler_name} takes none "
                                 "(remove it or set sampler = \"cmaes\")")
        return self

    # --- derived settings -------------------------------------------------------

    @property
    def sampler_name(self) -> str:
        """The sampler: as given, else cmaes (warm-started), or nsga2 for
        several objectives."""
        if self.sampler is not None:
            return self.sampler
        return "nsga2" if self.objectives and len(self.objectives) > 1 else "cmaes"

    @property
    def early_stopping_on(self) -> bool:
        if self.early_stopping is not None:
            return self.early_stopping
        return SAMPLERS[self.sampler_name].learns_from_pruned

    @property
    def sigma0_value(self) -> float:
        return DEFAULT_SIGMA0 if self.sigma0 is None else self.sigma0

    @property
    def restart_value(self) -> str:
        return self.restart or "best"

    @property
    def roles(self) -> tuple[str, ...]:
        """Controllers this study tunes: ("C1",), ("C2",) or ("C1", "C2")."""
        return {"c1": ("C1",), "c2": ("C2",), "both": ("C1", "C2")}[self.target]

    def role_budget(self, role: str) -> float | None:
        """The search budget of ``role`` [run-equivalents]: ``c1_budget`` for
        target both's C1 if set, else ``budget``."""
        if role == "C1" and self.c1_budget is not None:
            return self.c1_budget
        return self.budget

    def objective_names(self, role: str) -> list[str]:
        return list(self.objectives) if self.objectives else [DEFAULT_OBJECTIVE[role]]

    def study_name(self, role: str) -> str:
        """The Optuna study name in the storage."""
        return study_names(self.name, self.target)[role]

    @property
    def storage_url(self) -> str:
        return self.storage or f"sqlite:///results/{self.name}.db"

    @property
    def results_dir(self) -> Path:
        return Path(self.results or "results") / self.name

    @property
    def grace_period_s(self) -> int:
        return self.grace_period or 2 * self.heartbeat_interval

    def open_storage(self) -> TunerStorage:
        """The study's storage (created if missing), with its heartbeat settings."""
        from tuner.storage import open_storage

        return open_storage(self.storage_url, self.heartbeat_interval, self.grace_period_s)

    def definition(self, role: str, space: dict, models: ModelSets | None = None
                   ) -> dict[str, Any]:
        """What must not change between runs of one stored study; a plant other
        than the benchmark's adds its record (:func:`objectives.plant_models.models_record`)."""
        definition = {"name": self.name, "target": self.target, "role": role,
                      "structure": self.structure, "space": space,
                      "objectives": self.objective_names(role),
                      "directions": ["minimize"] * len(self.objective_names(role))}
        record = None if models is None else models_record(models)
        if record is not None:
            definition["plant"] = record
        return definition


class LoadedStudy:
    """A validated study file with its structure, space and enqueued controllers."""

    def __init__(self, path: Path, study: Study, structure: Structure, space: dict,
                 enqueued: list[tuple[str, Controller]], models: ModelSets | None = None):
        self.path = path
        self.study = study
        self.structure = structure
        self.space = space
        self.enqueued = enqueued
        #: What its designs are scored on: the plant's nominal model, sets and limits.
        self.models = models or benchmark_model_sets()

    def definition(self, role: str) -> dict[str, Any]:
        """The stored definition of one role's study (:meth:`Study.definition`)."""
        return self.study.definition(role, self.space, self.models)

    def __getstate__(self) -> dict:
        # A structure holds functions made at import; the registry has it by name.
        return {**self.__dict__, "structure": self.study.structure}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, structure=get_structure(state["structure"]))


def _field(loc: tuple) -> str:
    return ".".join(str(part) for part in loc) or "(file)"


def _nul_field(value: Any, where: str = "") -> str | None:
    """The dotted field of the first string (key or value) holding a NUL byte."""
    if isinstance(value, str):
        return (where or "(file)") if "\0" in value else None
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        name = f"{where}.{key}" if where else str(key)
        if isinstance(key, str) and "\0" in key:
            return name.replace("\0", "\\x00")
        found = _nul_field(item, name)
        if found is not None:
            return found
    return None


def load_study_file(path: str | Path) -> LoadedStudy:
    """Read and validate a study file; raises :class:`StudyFileError`."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise StudyFileError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise StudyFileError(f"{path}: not a text file (expected a TOML study file)") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyFileError(f"{path}: not valid TOML ({exc})") from None
    where = _nul_field(raw)
    if where is not None:   # a path with one makes os and pathlib raise ValueError
        raise StudyFileError(f"{path}: field '{where}': holds a NUL byte (\\u0000), which no "
                             "name or path may hold")
    try:
        study = Study.model_validate(raw)
    except ValidationError as exc:
        error = exc.errors()[0]
        cause = error.get("ctx", {}).get("error")
        if isinstance(cause, SpaceError):
            raise StudyFileError(f"{path}: field 'structure': {cause}") from None
        message = error["msg"].removeprefix("Value error, ")
        if error["type"] == "extra_forbidden":
            message = f"unknown key (allowed: {', '.join(Study.model_fields)})"
        elif error["type"] == "literal_error" or error["type"].endswith(("_type", "_parsing")):
            message = f"{message}, got {error['input']!r}"
        where = f"field '{_field(error['loc'])}'" if error["loc"] else "study"
        raise StudyFileError(f"{path}: {where}: {message}") from None

    structure = get_structure(study.structure)
    try:
        space = structure.validate_space(dict(study.space))
    except SpaceError as exc:
        raise StudyFileError(f"{path}: field 'space.{exc.field}': {exc}") from None

    models = _model_sets(path, study)
    enqueued = []
    for i, entry in enumerate(study.enqueue):
        try:  # relative paths are relative to the study file's folder
            enqueued.append((entry, load(path.parent / entry)))
        except ControllerFileError as exc:
            raise StudyFileError(f"{path}: field 'enqueue[{i}]': {exc}") from None
    # Relative paths are the study file's, so that any folder can run or show it.
    study = study.model_copy(update={"storage": resolve_sqlite_url(path.parent, study.storage_url),
                                     "results": str((path.parent / (study.results or "results"))
                                                    .resolve())})
    problem = storage_problem(study.storage_url)
    if problem is not None:
        raise StudyFileError(f"{path}: field 'storage': {problem}")
    return LoadedStudy(path, study, structure, space, enqueued, models)


def _model_sets(path: Path, study: Study) -> ModelSets:
    """The study's plant and sets, paths relative to the study file."""
    plant = study.plant if study.plant == BENCHMARK else path.parent / study.plant
    try:
        return load_model_sets(plant, None if study.sets is None else path.parent / study.sets)
    except PlantFileError as exc:
        raise StudyFileError(f"{path}: field 'plant': {exc}") from None
    except SetsFileError as exc:
        raise StudyFileError(f"{path}: field 'sets': {exc}") from None
