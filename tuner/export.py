"""Read tuning studies back: tables, Pareto sets, the best controllers, a summary.

Studies are written by :mod:`tuner.search` into an Optuna RDB storage (e.g.
``sqlite:///results/NAME.db``). Target ``c1`` or ``c2`` is one study named
``NAME``; target ``both`` is two studies, ``NAME.c1`` (role C1) and ``NAME.c2``
(role C2). Each study carries a ``"definition"`` user attr (role, structure,
objectives, ...), and each complete trial the user attrs ``V_nom``, ``V1``,
``V2``, ``V``, ``V_C2``, ``feasible``, ``n_violations``, the measures
``nom_e1`` .. ``M2_T_RMS``, ``controller``, ``role`` and ``source``; every
trial, stopped ones too, ``simulated_runs`` (:mod:`tuner.budget`).

Only *feasible* complete trials (user attr ``feasible``) count as results:
the best trial, the Pareto set and the exported controllers ignore the others,
however low their objective values are (:mod:`tuner.records` says what the
stored attributes mean, for Optuna's trials and the records alike).

:func:`summary` (``show``) formats records only: an SQLite file's are read
without Optuna (:func:`tuner.records.read_sqlite`), any other storage's
through it (:func:`from_optuna`). This module imports Optuna
and pandas only in the functions that work on their objects, so ``show``
loads neither.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import textwrap
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from objectives import benchmark as bm
from objectives.controller import (
    PROVENANCE,
    Controller,
    ControllerError,
    MultiInputController,
    MultiSensorController,
    from_dict,
    save,
)
from objectives.models import ModelSets
from objectives.sensors import SensorView
from tuner.ccode import c_identifier, write_c
from tuner.deploy import FORMS_FILE, TABLE_FILE, FormCheck, verdict_lines, verdicts_in, write_forms
from tuner.forms import sos_of
from tuner.provenance import provenance

# ExportError: also imported from here (the tests).
from tuner.records import (
    CONTROLLER,
    FEASIBLE,
    MEASURE_SETS,
    N_VIOLATIONS,
    NESTED_MEASURES,
    ROLE,
    ROLES,
    SOURCE,
    WRITTEN_COSTS,
    ExportError,
    StoredStudy,
    StoredTrial,
    UnknownSchema,
    as_float,
    best_of,
    cannot_open,
    criteria_from,
    definition_of,
    is_feasible,
    measure_key,
    missing_study,
    no_storage,
    non_dominated,
    objective_names_from,
    pareto_count,
    read_sqlite,
    role_from,
)
from tuner.storage_url import sqlite_path
from tuner.study import study_names
from tuner.text import plural

if TYPE_CHECKING:
    import optuna
    import pandas as pd

#: The benchmark numbers stored with every trial, as trials-frame columns.
V_COLUMNS = bm.COSTS


# --- Studies -------------------------------------------------------------------


def load_studies(storage: str, name: str, target: str) -> dict[str, optuna.Study]:
    """Load the study (or, for target ``both``, the two studies) of a definition.

    Parameters
    ----------
    storage : str
        Optuna RDB storage URL, e.g. ``"sqlite:///results/NAME.db"``.
    name : str
        The study definition's name.
    target : str
        ``"c1"``, ``"c2"`` or ``"both"``.

    Returns
    -------
    dict[str, optuna.Study]
        The studies by role, in the order C1, C2.

    Raises
    ------
    ExportError
        For an unknown target, a missing database file (it is not created) or
        a study that the storage does not hold.
    """
    import optuna

    studies = {}
    for role, study_name in _study_names(storage, name, target).items():
        try:
            studies[role] = optuna.load_study(study_name=study_name, storage=storage)
        except KeyError:
            try:
                found = optuna.get_all_study_names(storage)
            except Exception:  # the storage itself is unusable; the message below says enough
                found = []
            raise ExportError(missing_study(study_name, storage, found)) from None
        except Exception as exc:  # bad URL, unreadable or foreign database, ...
            raise ExportError(cannot_open(study_name, storage, exc)) from None
    return studies


def read_studies(storage: str, name: str, target: str) -> dict[str, StoredStudy]:
    """The records of the study (or the two studies) of a definition, by role,
    in the order C1, C2: an SQLite file's read without Optuna, any other
    storage's (or an SQLite file of another Optuna schema) through it.

    Raises
    ------
    ExportError
        As :func:`load_studies`, with the same messages.
    """
    names = _study_names(storage, name, target)
    if sqlite_path(storage) is not None:
        try:
            return read_sqlite(storage, names)
        except UnknownSchema:
            pass   # Optuna reads it, or says why not
    return {role: from_optuna(study) for role, study in load_studies(storage, name, target).items()}


def from_optuna(study: optuna.Study) -> StoredStudy:
    """The record (:class:`tuner.records.StoredStudy`) of an Optuna study on an RDB storage (any database): its
    counts, diverged trials and simulation summed in the database, its
    COMPLETE trials read filtered (:func:`tuner.storage.trials_in_states`)."""
    # Here the study is open: Optuna and SQLAlchemy are imported already.
    from optuna.trial import TrialState

    from tuner.budget import spent
    from tuner.storage import trial_counts, trials_in_states

    counts, diverged = trial_counts(study)
    simulated_trials, simulated_runs, _ = spent(study)
    user_attrs = study.user_attrs
    complete = tuple(StoredTrial(number=t.number, state=t.state.name,
                                 values=None if t.values is None else tuple(t.values),
                                 params=dict(t.params), user_attrs=dict(t.user_attrs))
                     for t in trials_in_states(study, (TrialState.COMPLETE,)))
    metric_names = study.metric_names
    return StoredStudy(
        name=study.study_name, directions=tuple(d.name for d in study.directions),
        user_attrs=user_attrs, metric_names=None if metric_names is None else tuple(metric_names),
        counts={state.name: n for state, n in counts.items()}, diverged=diverged,
        simulated_trials=simulated_trials, simulated_runs=simulated_runs, role=study_role(study),
        complete=complete)


def study_role(study: optuna.Study) -> str | None:
    """:func:`tuner.records.role_from` of an Optuna study: ``"C1"`` or ``"C2"`` from the
    definition, else from the first trial's ``role`` (the trials are loaded
    only then)."""
    def trial_roles() -> Iterator[Any]:
        for trial in study.get_trials(deepcopy=False):
            yield trial.user_attrs.get(ROLE)

    return role_from(definition_of(study.user_attrs), trial_roles())


def _study_names(storage: str, name: str, target: str) -> dict[str, str]:
    """The study name per role, after the checks both readers make first: a
    known target, an SQLite file that exists (looking creates none)."""
    try:
        names = study_names(name, target)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    path = sqlite_path(storage)
    if path is not None and not path.exists():
        raise ExportError(no_storage(storage, path))
    return names


def objective_names(study: optuna.Study) -> list[str]:
    """Names of the study's objectives, in ``trial.values`` order
    (:func:`tuner.records.objective_names_from`)."""
    return objective_names_from(definition_of(study.user_attrs), len(study.directions),
                                study.metric_names)


def _complete_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    from optuna.trial import TrialState

    from tuner.storage import trials_in_states

    return trials_in_states(study, (TrialState.COMPLETE,))


# --- Tables --------------------------------------------------------------------


def measure_columns() -> list[str]:
    """The flattened measure columns, ``nom_e1`` .. ``M2_T_RMS``."""
    return [measure_key(s, m) for s in MEASURE_SETS for m in bm.MEASURE_NAMES]


def trials_frame(study: optuna.Study) -> pd.DataFrame:
    """One row per COMPLETE trial, by trial number.

    Parameters
    ----------
    study : optuna.Study
        A study written by :mod:`tuner.search`.

    Returns
    -------
    pandas.DataFrame
        Columns, in order: ``number``, ``state``, ``datetime_start``,
        ``duration_s``, ``source``, ``feasible``, ``n_violations``, one
        ``value_<objective>`` per objective (``trial.values``), ``V_nom``,
        ``V1``, ``V2``, ``V``, ``V_C2``, one ``param_<name>`` per parameter
        seen in any trial, the measures as ``<set>_<measure>`` (``nom_e1`` ..
        ``M2_T_RMS``) and ``controller`` (the controller file's JSON text).
        Missing numbers are NaN.
    """
    import pandas as pd  # (not at the top: show and the search need no frame)

    trials = _complete_trials(study)
    objectives = objective_names(study)
    params: list[str] = []
    for trial in trials:
        params += [p for p in trial.params if p not in params]
    columns = (["number", "state", "datetime_start", "duration_s", SOURCE, FEASIBLE,
                N_VIOLATIONS] + [f"value_{o}" for o in objectives] + list(V_COLUMNS)
               + [f"param_{p}" for p in params] + measure_columns() + [CONTROLLER])
    rows = []
    for trial in trials:
        attrs = trial.user_attrs
        duration = (trial.datetime_complete - trial.datetime_start).total_seconds() \
            if trial.datetime_start is not None and trial.datetime_complete is not None else math.nan
        row: dict[str, Any] = {
            "number": trial.number,
            "state": trial.state.name,
            "datetime_start": trial.datetime_start,
            "duration_s": duration,
            SOURCE: attrs.get(SOURCE),
            FEASIBLE: is_feasible(trial),
            N_VIOLATIONS: attrs.get(N_VIOLATIONS),
        }
        values = trial.values or []
        for i, objective in enumerate(objectives):
            row[f"value_{objective}"] = as_float(values[i]) if i < len(values) else math.nan
        for key in V_COLUMNS:
            row[key] = as_float(attrs.get(key))
        for p in params:
            row[f"param_{p}"] = trial.params.get(p, math.nan)
        nested = attrs.get(NESTED_MEASURES) or {}   # studies stored before the flat attributes
        for s in MEASURE_SETS:
            for m in bm.MEASURE_NAMES:
                row[measure_key(s, m)] = as_float(attrs.get(measure_key(s, m),
                                                          (nested.get(s) or {}).get(m)))
        controller = attrs.get(CONTROLLER)
        row[CONTROLLER] = json.dumps(controller) if controller is not None else None
        rows.append(row)
    frame = pd.DataFrame(rows, columns=columns)
    frame[N_VIOLATIONS] = frame[N_VIOLATIONS].astype("Int64")
    return frame.sort_values("number", kind="stable").reset_index(drop=True)


def pareto_criteria(study: optuna.Study) -> tuple[list[str], list[float]]:
    """The trials-frame columns the Pareto set is taken over, and their signs
    (:func:`tuner.records.criteria_from`).

    Returns
    -------
    (list[str], list[float])
        Several objectives: all ``value_<objective>`` columns. One objective:
        ``V_nom``, ``V1``, ``V2`` for a C2-role study, else the objective
        itself (so the set is the best trial and its ties). The sign is +1
        for a minimized column, -1 for a maximized one.
    """
    return criteria_from(objective_names(study), [d.name for d in study.directions],
                         study_role(study))


def pareto_size(study: optuna.Study, complete: list[optuna.trial.FrozenTrial] | None = None) -> int:
    """How many trials :func:`pareto_frame` holds, without building the
    trials frame (``complete``: the study's complete trials, if already read)."""
    criteria, signs = pareto_criteria(study)
    return pareto_count(_complete_trials(study) if complete is None else complete,
                        objective_names(study), criteria, signs)


def pareto_frame(study: optuna.Study) -> pd.DataFrame:
    """The non-dominated FEASIBLE complete trials, columns as :func:`trials_frame`.

    The criteria are those of :func:`pareto_criteria`; trials with a missing
    (NaN) criterion are left out. Sorted by the first criterion, then number.
    """
    frame = trials_frame(study)
    criteria, signs = pareto_criteria(study)
    candidates = frame[frame[FEASIBLE] & frame[criteria].notna().all(axis=1)]
    points = candidates[criteria].to_numpy(dtype=float) * np.array(signs)
    pareto = candidates[non_dominated(points)]
    return pareto.sort_values([criteria[0], "number"], kind="stable").reset_index(drop=True)


def best_trial(study: optuna.Study, complete: list[optuna.trial.FrozenTrial] | None = None
               ) -> optuna.trial.FrozenTrial | None:
    """The best FEASIBLE complete trial by the first objective, ``None`` if there is none.

    Infeasible trials are ignored whatever their values; ties go to the lowest
    trial number. ``complete``: the study's complete trials, if already read.
    """
    return best_of(_complete_trials(study) if complete is None else complete,
                   study.directions[0].name)


# --- Export --------------------------------------------------------------------


def _best_controller(study: optuna.Study,
                     storage: str) -> tuple[optuna.trial.FrozenTrial, Controller | MultiSensorController]:
    trial = best_trial(study)
    if trial is None:
        n = len(_complete_trials(study))
        raise ExportError(f"no feasible trial yet in study {study.study_name!r} in {storage} "
                          f"({n} complete trial{'s' if n != 1 else ''}); nothing exported")
    try:
        controller = from_dict(trial.user_attrs.get(CONTROLLER))
    except ControllerError as exc:
        raise ExportError(f"trial {trial.number} of study {study.study_name!r} holds no usable "
                          f"controller: {exc}") from None
    return trial, controller


def total_v(c1_trial: optuna.trial.FrozenTrial, c2_trial: optuna.trial.FrozenTrial) -> float:
    """Benchmark V of a C1/C2 pair: ``0.6 V_nom(C1) + V_C2(C2)`` (NaN if one is missing)."""
    return bm.BETA_NOM * as_float(c1_trial.user_attrs.get(bm.V_NOM)) \
        + as_float(c2_trial.user_attrs.get(bm.V_C2))


def _repr_list(values: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


#: How a multi-sensor controller's parts are named in ``coefficients.txt``, from each
#: registered :class:`Sensor`: the suffix of their num/den lines and what they map to
#: u [Nm]. Any other part: :func:`part_name`.
PART_NAMES: SensorView[tuple[str, str]] = SensorView(
    lambda s: (s.symbol, f"e_{s.symbol} = -({s.label} delayed) [{s.unit}]"))


def part_name(sensor: str) -> tuple[str, str]:
    """The suffix of a part's num/den lines and what the part maps to u, for
    the part of sensor ``sensor``: :data:`PART_NAMES`' for a registered
    sensor, else the sensor's name as an identifier (``motor_velocity``:
    ``num_motor_velocity``, ``e_motor_velocity``)."""
    if sensor in PART_NAMES:
        return PART_NAMES[sensor]
    suffix = c_identifier(sensor)
    return suffix, f"e_{suffix} = -({sensor.replace('_', ' ')} delayed)"


def _tf_lines(controller: Controller, suffix: str = "",
              checks: dict[str, FormCheck] | None = None) -> list[str]:
    """The part's num/den lines, its verdicts (``checks`` by form) and its sections."""
    num, den = controller.transfer_function()
    lines = [f"num{suffix} = {_repr_list(num)}", f"den{suffix} = {_repr_list(den)}"]
    if checks:
        lines += [f"# {form} form: {check.verdict()}" for form, check in checks.items()]
        if not checks["tf"].passed:
            use = next((f for f, c in checks.items() if c.passed), None)
            lines.append(f"# WARNING: do not deploy num{suffix}/den{suffix}: use the "
                         f"{use or 'ss'} form (sos{suffix} below, or A, B, C, D)")
    lines.append(f"sos{suffix} = {sos_of(controller).tolist()!r}")
    return lines


def _multi_input_lines(controller: MultiInputController,
                       checks: dict[str, FormCheck] | None) -> list[str]:
    """What ``coefficients.txt`` says of an ``ss_multi`` controller: its ss form."""
    inputs = ", ".join(f"e_{part_name(s)[0]}" for s in controller.sensors)
    lines = [f"# ss_multi: one state space, ({inputs}) -> u [Nm], x+ = A x + B e, "
             "u = C x + D e, B a column per input in that order",
             "# its A, B, C, D are the controller line's (forms.json: the ss form); "
             "a transfer function or sections per input are not offered (the inputs share "
             "one state)"]
    return lines + [f"# {form} form: {check.verdict()}" for form, check in (checks or {}).items()]


def coefficients_text(name: str, target: str, storage: str,
                      exported: dict[str, tuple[optuna.Study, optuna.trial.FrozenTrial,
                                                Controller | MultiSensorController]],
                      checks: list[FormCheck] | None = None) -> str:
    """The text of ``coefficients.txt`` for the exported controllers (by role),
    with the verdicts of their forms (``checks``, :mod:`tuner.deploy`) where given.

    A motor-only controller is one ``num``/``den`` pair. A multi-sensor one
    (``two_sensor``, BENCHMARK.md §9) has a pair per part, ``num_m``/``den_m``
    (motor angle, e_m -> u) and ``num_a``/``den_a`` (tool acceleration, e_a -> u),
    with ``u = C_m(e_m) + C_a(e_a)``; the part of any other sensor is named by
    :func:`part_name`. An ``ss_multi`` controller (one state, an input per
    sensor) is given as its ``A``, ``B``, ``C``, ``D`` only (the controller
    line): no transfer function or sections per input.
    """
    lines = [f"# tuner export of {name!r} (target {target}) from {storage}",
             "# Each controller as a discrete transfer function in powers of z^-1,",
             "# C(z) = (num[0] + num[1] z^-1 + ...) / (1 + den[1] z^-1 + ...), e -> u,",
             "# ready for a discrete transfer-function block (Simulink 'Discrete Transfer Fcn'",
             "# with the sample time Ts; Matlab: tf(num, den, Ts, 'Variable', 'z^-1')).",
             "# The num/den/Ts lines are valid Python and Matlab; numbers at full precision.",
             "# Only where its checks below pass: a transfer function of high order can be",
             "# badly conditioned (deploy.md). sos = second-order sections [b0 b1 b2 1 a1 a2]."]
    warnings = verdict_lines(checks) if checks else []
    lines += [f"# {line}" for line in warnings if line.startswith("WARNING")]
    by_part = {}
    for check in checks or []:
        by_part.setdefault(check.part, {})[check.form] = check
    for role, (study, trial, controller) in exported.items():
        lines += ["", f"[{role}]",
                  f"role: {role}",
                  f"structure: {controller.structure} (order {controller.order})",
                  f"study: {study.study_name}",
                  f"trial: {trial.number}",
                  f"source: {trial.user_attrs.get(SOURCE)}"]
        lines += [f"{key}: {as_float(trial.user_attrs.get(key))!r}" for key in V_COLUMNS]
        lines += [f"controller: {json.dumps(controller.to_dict())}",
                  f"Ts = {bm.SAMPLE_TIME!r}"]
        if isinstance(controller, MultiInputController):
            lines += _multi_input_lines(controller, by_part.get(role))
            continue
        if not isinstance(controller, MultiSensorController):
            lines += _tf_lines(controller, checks=by_part.get(role))
            continue
        names = {sensor: part_name(sensor) for sensor in controller.parts}
        total = " + ".join(f"C_{suffix}(e_{suffix})" for suffix, _ in names.values())
        lines.append(f"# u = {total}: one transfer function per part, summed")
        for sensor, part in controller.parts.items():
            suffix, what = names[sensor]
            lines += [f"# {sensor} part: {part.structure} (order {part.order}), {what} -> u [Nm]"]
            lines += _tf_lines(part, f"_{suffix}", by_part.get(f"{role}.{sensor}"))
    if set(exported) == set(ROLES):
        c1, c2 = exported["C1"][1], exported["C2"][1]
        lines += ["", f"# total V = {bm.BETA_NOM} * V_nom(C1 trial {c1.number}) "
                  f"+ V_C2(C2 trial {c2.number}) = {total_v(c1, c2)!r}"]
    return "\n".join(lines) + "\n"


def described(exported: dict[str, tuple[optuna.Study, optuna.trial.FrozenTrial,
                                         Controller | MultiSensorController]],
              role: str, storage: str, when: str) -> Controller | MultiSensorController:
    """The exported controller of ``role`` with a ``description``: the study,
    trial and V's it came from, when, and for a C1/C2 pair how to score both."""
    study, trial, controller = exported[role]
    attrs = trial.user_attrs
    keys = bm.ROLE_COSTS["C1"] if role == "C1" else WRITTEN_COSTS
    values = ", ".join(f"{k} = {_number(attrs.get(k), 4)}" for k in keys)
    text = (f"{role} exported {when} from study {study.study_name!r} in {storage}, "
            f"trial {trial.number} ({attrs.get(SOURCE)}): {values}")
    if set(exported) == set(ROLES):
        c1, c2 = exported["C1"][1], exported["C2"][1]
        text += (f". One half of a C1/C2 pair: C1 (best_controller_c1.json) acts on Mnom, "
                 f"C2 (best_controller_c2.json) on M1 and M2; the total V = {bm.BETA_NOM} "
                 f"V_nom(C1) + V_C2(C2) = {_number(total_v(c1, c2), 4)} needs both: python -m "
                 "tuner evaluate best_controller_c2.json --c1 best_controller_c1.json")
    elif role == "C2":
        text += " (V and V_nom with C1 = C2)"
    name = controller.spec.get("name") or f"{study.study_name} trial {trial.number}"
    spec = {**controller.spec, "name": name, "description": text}
    definition = definition_of(study.user_attrs)
    if trial.params and isinstance(definition.get("structure"), str):
        spec[PROVENANCE] = provenance(definition["structure"], trial.params,
                                      definition.get("space") or {}).to_dict()
    return dataclasses.replace(controller, spec=spec)


def export(storage: str, name: str, target: str, out_dir: Path,
           c_form: str | None = None, models: ModelSets | None = None) -> list[Path]:
    """Write the best controller(s), the Pareto set(s), the trial table(s)
    and the deployable forms, checked.

    Files in ``out_dir`` (created if needed), for target ``c1`` or ``c2``:
    ``best_controller.json``, ``pareto.csv``, ``trials.csv``,
    ``coefficients.txt``. For target ``both``: ``best_controller_c1.json`` (C1, for
    Mnom), ``best_controller_c2.json`` (C2, for M1 and M2), ``pareto_c1.csv``, ``pareto_c2.csv``, ``trials_c1.csv``,
    ``trials_c2.csv``, ``coefficients.txt``. Then the forms of every part and
    their checks (:func:`tuner.deploy.write_forms`): ``forms.json``,
    ``deploy.md``, ``checks.csv``, ``parts.csv``, ``controller.py``, ``controller.m``; with
    ``c_form`` (``"sos"`` or ``"ss"``) also ``NAME_ROLE.h`` and ``NAME_ROLE.c``
    per role (:mod:`tuner.ccode`).

    Parameters
    ----------
    storage : str
        Optuna RDB storage URL.
    name : str
        The study definition's name.
    target : str
        ``"c1"``, ``"c2"`` or ``"both"``.
    out_dir : pathlib.Path
        Output folder.
    c_form : str or None
        The form of the C code, or None for none.
    models : ModelSets or None
        The study's plant and sets, which the forms are checked on (default
        the benchmark's).

    Returns
    -------
    list[pathlib.Path]
        The written files, in the order above.

    Raises
    ------
    ExportError
        A missing study, or a study without a feasible trial; then nothing is
        written.
    """
    studies = load_studies(storage, name, target)
    exported = {role: (study, *_best_controller(study, storage)) for role, study in studies.items()}
    if c_form is not None and any(isinstance(c, MultiInputController) for _, _, c in exported.values()):
        raise ExportError(f"study {name!r}: C code for an ss_multi controller is not offered "
                          "(its inputs share one state); export without the C form and deploy "
                          "its A, B, C, D")
    tables = {role: (trials_frame(study), pareto_frame(study)) for role, study in studies.items()}

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    when = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    design = {role: described(exported, role, storage, when) for role in exported}
    if target == "both":
        for role in ROLES:
            path = out_dir / f"best_controller_{role.lower()}.json"
            save(design[role], path)
            written.append(path)
        for kind, index in (("pareto", 1), ("trials", 0)):
            for role in ROLES:
                path = out_dir / f"{kind}_{role.lower()}.csv"
                tables[role][index].to_csv(path, index=False)
                written.append(path)
    else:
        (role,) = studies
        path = out_dir / "best_controller.json"
        save(design[role], path)
        written.append(path)
        for kind, index in (("pareto", 1), ("trials", 0)):
            path = out_dir / f"{kind}.csv"
            tables[role][index].to_csv(path, index=False)
            written.append(path)
    from objectives.evaluate import Evaluator  # not at import: show needs no simulation

    forms_files, checks = write_forms(name, design, out_dir,
                                      None if models is None else Evaluator(models=models))
    path = out_dir / "coefficients.txt"
    path.write_text(coefficients_text(name, target, storage, exported, checks))
    written += [path, *forms_files]
    if c_form is not None:
        for role, controller in design.items():
            failing = [f"WARNING: {c.part} {c.form} form {c.verdict()}" for c in checks
                       if c.form == c_form and c.part.split(".")[0] == role and not c.passed]
            written += write_c(controller, out_dir, c_identifier(f"{name}_{role.lower()}"), c_form,
                               " ".join([controller.spec.get("description", ""), *failing]))
    return written


# --- Summary -------------------------------------------------------------------


def _number(value: Any, digits: int = 4) -> str:
    value = as_float(value)
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


#: Why a run ended, as ``run`` stores it in the study's ``last_run`` attribute.
STOPPED_BY = {"n_trials": "reached n_trials", "timeout": "reached its timeout",
              "budget": "used its budget",
              "interrupt": "stopped by Ctrl-C", "finished": "its sampler finished"}


def _last_run(study: StoredStudy) -> str | None:
    last = study.user_attrs.get("last_run")
    if not isinstance(last, dict):
        return None
    why = STOPPED_BY.get(last.get("stopped_by"), str(last.get("stopped_by")))
    ended = str(last.get("ended", "?")).replace("T", " ")
    return (f"{why} at {ended}: {plural(int(last.get('trials', 0)), 'trial')} "
            f"in {float(last.get('seconds', 0)):.0f} s")


def _simulation(study: StoredStudy) -> str | None:
    """The mean simulated run-equivalents per trial over the trials that
    store them (:data:`SIMULATED_RUNS`), summed in the database; None if none does."""
    trials, simulated = study.simulated_trials, study.simulated_runs
    if not trials:
        return None
    return (f"{simulated / trials:.2f} run-equivalents per trial (mean over "
            f"{plural(trials, 'trial')}; {simulated:,.0f} in all)")


def _params_text(params: Mapping[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in params.items())


def summary(storage: str, name: str, target: str, study_file: str | Path | None = None,
            results_dir: str | Path | None = None) -> str:
    """What ``python -m tuner show`` and the end of ``run`` print.

    Per study: its trials (evaluated in full, feasible, stopped early,
    failed), how its last run ended, the start (the enqueued controller) and
    the best feasible trial with its improvement over the start, its V's,
    parameters and controller, and the Pareto size; for target ``both`` the
    total V of the best pair; then where the run log is and what to do next
    (with ``study_file``). The studies are read as records
    (:func:`read_studies`: an SQLite file without Optuna) and formatted by
    :func:`summary_text`.

    Raises
    ------
    ExportError
        A missing study.
    """
    return summary_text(read_studies(storage, name, target), storage, name, target,
                        study_file, results_dir)


def summary_text(studies: Mapping[str, StoredStudy], storage: str, name: str, target: str,
                 study_file: str | Path | None = None,
                 results_dir: str | Path | None = None) -> str:
    """:func:`summary`'s text of the ``studies`` (by role) of a definition."""
    lines = [f"{name} (target {target}) in {storage}"]
    best = {}
    out = Path(results_dir) if results_dir is not None else None
    for role, study in studies.items():
        definition = study.definition
        # Counted in the database: a study of 60,000 trials took a minute to load.
        count, diverged = study.counts, study.diverged
        complete = count["COMPLETE"]
        trials = study.complete   # every figure below is over them
        n_feasible = sum(is_feasible(t) for t in trials)
        parts = [f"{complete:,} evaluated in full ({n_feasible:,} feasible"
                 + (f", {100 * n_feasible / complete:.0f} %)" if complete else ")")]
        pruned = count["PRUNED"]
        if pruned - diverged:
            parts.append(f"{pruned - diverged:,} stopped early")
        if diverged:
            parts.append(f"{diverged:,} diverged (no V)")
        for label, state in (("failed", "FAIL"), ("running", "RUNNING"), ("waiting", "WAITING")):
            if count[state]:
                parts.append(f"{count[state]:,} {label}")
        objectives = study.objectives
        lines += ["", f"{role} study {study.name}: structure "
                  f"{definition.get('structure', '?')}, objective{'s' if len(objectives) > 1 else ''} "
                  f"{', '.join(objectives)}",
                  f"  {'trials':<11}{plural(sum(count.values()), 'trial')}: {', '.join(parts)}"]
        simulation = _simulation(study)
        if simulation:
            lines.append(f"  {'simulation':<11}{simulation}")
        last = _last_run(study)
        if last:
            lines.append(f"  {'last run':<11}{last}")
        start = study.start
        if start is not None:
            feasible = "feasible" if is_feasible(start) else "infeasible"
            lines.append(f"  {'start':<11}{objectives[0]} = {_number(start.values[0], 3)} "
                         f"(trial {start.number}, {start.user_attrs.get(SOURCE)}, {feasible})")
        trial = study.best
        if trial is None:
            lines.append(f"  {'best':<11}no feasible trial yet")
            continue
        best[role] = trial
        values = ", ".join(f"{o} = {_number(v, 3)}" for o, v in zip(objectives, trial.values))
        gain = ""
        if start is not None and is_feasible(start) and len(objectives) == 1 \
                and trial.number != start.number and start.values[0]:
            gain = f", {100 * (1 - trial.values[0] / start.values[0]):.2f} % below the start"
        keys = bm.COSTS if role == "C2" else bm.ROLE_COSTS["C1"]
        others = ", ".join(f"{k} = {_number(trial.user_attrs.get(k), 3)}" for k in keys
                           if k not in objectives)
        lines.append(f"  {'best':<11}{values} (trial {trial.number}, "
                     f"{trial.user_attrs.get(SOURCE)}){gain}")
        if others:
            lines.append(f"  {'':<11}{others}")
        if trial.params:
            lines += textwrap.wrap(_params_text(trial.params), width=92,
                                   initial_indent=f"  {'parameters':<11}",
                                   subsequent_indent=" " * 13, break_on_hyphens=False)
        spec = trial.user_attrs.get(CONTROLLER) or {}
        try:
            order = from_dict(spec).order
            lines.append(f"  {'controller':<11}{spec.get('type')} of order {order}")
        except ControllerError:
            pass
        criteria = study.criteria[0]
        if len(criteria) > 1:   # with one criterion the best is all there is
            lines.append(f"  {'pareto':<11}{plural(study.pareto_size, 'feasible design')} "
                         f"not dominated in {', '.join(c.removeprefix('value_') for c in criteria)}")
    if len(studies) == 2:
        if set(best) == set(ROLES):
            lines += ["", f"total V = {bm.BETA_NOM} V_nom(C1, trial {best['C1'].number}) + "
                      f"V_C2(C2, trial {best['C2'].number}) = {_number(total_v(best['C1'], best['C2']), 3)}"]
        else:
            lines += ["", "total V: - (needs a feasible trial in both studies)"]
    if out is not None and (out / "run.log").exists():
        lines += ["", f"run log: {out / 'run.log'}"]
    if out is not None and (out / FORMS_FILE).exists():   # what the last export found
        lines += ["", f"last export's deployable forms ({out / TABLE_FILE}):"]
        lines += [f"  {line}" for line in verdicts_in(out)]
    if study_file is not None:
        exported = ("best_controller_c1.json, best_controller_c2.json" if target == "both"
                    else "best_controller.json")
        where = f"{out}/" if out is not None else "the results folder"
        steps = [("export", f"{exported} and tables, in {where}"),
                 ("report", "figures and tables of the best"),
                 ("refine", "polish the best by gradients"),
                 ("dashboard", "browse every trial")]
        width = max(len(f"python -m tuner {c} {study_file}") for c, _ in steps)
        lines += [f"{'next:' if i == 0 else '':<9}{f'python -m tuner {c} {study_file}':<{width}}  # {what}"
                  for i, (c, what) in enumerate(steps)]
    return "\n".join(lines)
