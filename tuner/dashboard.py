"""optuna-dashboard for a study file, with the feasible best as the best trial.

optuna-dashboard takes a study's best trial from ``storage.get_best_trial``,
which picks the lowest COMPLETE value whatever the trial's constraints (its
Best Trial box showed an unstable design; Optuna issue #6825). Here the
dashboard gets the study's storage behind :class:`FeasibleBestStorage`, whose
best trial is the best feasible one, and its study view drops any infeasible
trial from the best trials it sends (none is left when no trial is feasible
yet). A trial stopped early is stored without a value and its lower bound
as its intermediate value (step: the samples simulated); the dashboard plots
a pruned trial's intermediate values only if it has a value, so it is shown
with its bound as value, as Optuna's own pruned trials have. Everything else
is optuna-dashboard's own: the constraints the tuner stores (the
``constraints`` system attribute) make it draw infeasible trials gray in the
history and slice plots.

It is served by waitress, whose threads answer the requests of many clients
at once: a client that sent half a request and stays idle holds no thread,
and is closed after :data:`IDLE_TIMEOUT_S`. Bad client input is a 4xx answer
(:func:`client_errors`), never a 500.
"""

from __future__ import annotations

import abc
import copy
import functools
import io
import json
import logging
import math
from collections.abc import Callable, Container, Iterable
from typing import Any
from urllib.parse import parse_qs

import optuna
from optuna.storages import BaseStorage
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

from tuner.errors import InputError
from tuner.storage import sqlite_path
from tuner.study import LoadedStudy

__all__ = ["FeasibleBestStorage", "bound_as_value", "client_errors", "dashboard_app", "serve"]

#: The dashboard's study view, whose ``best_trials`` it reads for the Best Trial box.
STUDY_VIEW = "/api/studies/<study_id:int>"
#: Threads answering requests: one per watcher of a team, and more.
THREADS = 8
#: Seconds after which a connection that sends nothing is closed.
IDLE_TIMEOUT_S = 30
#: Query parameters optuna-dashboard reads as whole numbers >= 0.
COUNT_PARAMETERS = ("after",)


def _feasible(trial: FrozenTrial) -> bool:
    return all(c <= 0.0 for c in trial.constraints.values())


def bound_as_value(trial: FrozenTrial) -> FrozenTrial:
    """A trial stopped early as the dashboard shows it: a PRUNED trial without a
    value gets its last intermediate value (its early-stopping lower bound) as
    its value, as Optuna's own ``tell`` stores a pruned trial's value; any other
    trial as it is.

    The dashboard's intermediate-value plot draws a pruned trial only if it has
    a value; the search stores a stopped trial without one (its bound is no V).
    """
    if trial.state != TrialState.PRUNED or trial.values is not None or not trial.intermediate_values:
        return trial
    bound = trial.intermediate_values[max(trial.intermediate_values)]
    if math.isnan(bound):
        return trial
    shown = copy.copy(trial)   # the backend's trial is shared (deepcopy=False)
    shown.values = [bound]
    return shown


class FeasibleBestStorage(BaseStorage):
    """A storage that answers like ``backend`` except that its best trial of
    a study is the best feasible COMPLETE one (all constraints <= 0), or,
    when none is feasible, ``backend``'s own (which the dashboard view then
    drops), and that a single-objective study's trials stopped early have their
    bound as value (:func:`bound_as_value`)."""

    def __init__(self, backend: BaseStorage):
        self._backend = backend

    def get_best_trial(self, study_id: int) -> FrozenTrial:
        directions = self._backend.get_study_directions(study_id)
        if len(directions) > 1:
            return self._backend.get_best_trial(study_id)  # raises as Optuna does
        sign = 1.0 if directions[0] == StudyDirection.MINIMIZE else -1.0
        trials = self._backend.get_all_trials(study_id, deepcopy=False, states=(TrialState.COMPLETE,))
        feasible = [t for t in trials if t.values and math.isfinite(t.values[0]) and _feasible(t)]
        if not feasible:
            return self._backend.get_best_trial(study_id)
        return min(feasible, key=lambda t: (sign * t.values[0], t.number))

    def get_all_trials(self, study_id: int, deepcopy: bool = True,
                       states: Container[TrialState] | None = None) -> list[FrozenTrial]:
        trials = self._backend.get_all_trials(study_id, deepcopy=deepcopy, states=states)
        if len(self._backend.get_study_directions(study_id)) != 1:
            return trials
        return [bound_as_value(t) for t in trials]

    def get_trial(self, trial_id: int) -> FrozenTrial:
        trial = self._backend.get_trial(trial_id)
        study_id = self._backend.get_study_id_from_trial_id(trial_id)
        if len(self._backend.get_study_directions(study_id)) != 1:
            return trial
        return bound_as_value(trial)

    def __getattr__(self, name: str) -> Any:  # the non-abstract rest, e.g. get_n_trials
        if name == "_backend":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self._backend, name)


def _delegate(name: str) -> Callable:
    def method(self, *args, **kwargs):
        return getattr(self._backend, name)(*args, **kwargs)
    method.__name__ = name
    return method


for _name in BaseStorage.__abstractmethods__:
    if _name not in FeasibleBestStorage.__dict__:   # not those it answers itself
        setattr(FeasibleBestStorage, _name, _delegate(_name))
abc.update_abstractmethods(FeasibleBestStorage)


def _only_feasible_best(view: Callable) -> Callable:
    @functools.wraps(view)
    def wrapped(*args, **kwargs):
        body = view(*args, **kwargs)
        if isinstance(body, dict) and "best_trials" in body:
            body["best_trials"] = [t for t in body["best_trials"]
                                   if all(c <= 0.0 for c in t.get("constraints", []))]
        return body
    return wrapped


def _bad_request(start_response: Callable, reason: str) -> list[bytes]:
    body = json.dumps({"reason": reason}).encode()
    start_response("400 Bad Request", [("Content-Type", "application/json"),
                                       ("Content-Length", str(len(body)))])
    return [body]


def _json_object_body(environ: dict) -> str | None:
    """Why the body of a POST or PUT is not a JSON object (None if it is),
    read and put back as ``application/json``; an empty body is ``{}``
    (optuna-dashboard's views read ``request.json`` as an object)."""
    try:
        length = int(environ.get("CONTENT_LENGTH") or 0)
    except ValueError:
        return "Content-Length must be a whole number"
    body = (environ["wsgi.input"].read(length) if length > 0 else b"") or b"{}"
    try:
        parsed = json.loads(body)
    except ValueError:   # not JSON, or not UTF-8
        parsed = None
    if not isinstance(parsed, dict):
        return "the request's body must be a JSON object"
    environ.update({"wsgi.input": io.BytesIO(body), "CONTENT_LENGTH": str(len(body)),
                    "CONTENT_TYPE": "application/json"})
    return None


def client_errors(app: Callable) -> Callable:
    """``app`` answering 400 to the bad client input optuna-dashboard answers
    500 to: a count parameter (``?after=zz``) that is not a whole number >= 0,
    and a POST or PUT whose body is not a JSON object. A request without an
    ``Accept-Encoding`` header is served as one that accepts only the identity
    encoding (optuna-dashboard's static files read the header and failed
    without it)."""

    def checked(environ: dict, start_response: Callable) -> Iterable[bytes]:
        environ.setdefault("HTTP_ACCEPT_ENCODING", "identity")
        query = parse_qs(environ.get("QUERY_STRING", ""), keep_blank_values=True)
        for name in COUNT_PARAMETERS:
            if any(not value.isascii() or not value.isdigit() for value in query.get(name, ())):
                return _bad_request(start_response, f"'{name}' must be a whole number >= 0")
        if environ.get("REQUEST_METHOD") in ("POST", "PUT"):
            problem = _json_object_body(environ)
            if problem is not None:
                return _bad_request(start_response, problem)
        return app(environ, start_response)

    return checked


def dashboard_app(storage_url: str) -> Callable:
    """The optuna-dashboard WSGI app (a Bottle app) of ``storage_url``, best
    trials feasible, bad client input answered 4xx (:func:`client_errors`)."""
    import optuna_dashboard

    app = optuna_dashboard.wsgi(FeasibleBestStorage(optuna.storages.get_storage(storage_url)))
    for route in app.routes:
        if route.rule == STUDY_VIEW and route.method == "GET":
            route.callback = _only_feasible_best(route.callback)
            route.reset()
            break
    else:  # a dashboard release that renamed its view: fail loudly, not silently wrong
        raise RuntimeError(f"optuna-dashboard has no view {STUDY_VIEW}; tuner's dashboard "
                           "needs a matching optuna-dashboard release")
    return client_errors(app)


def serve(loaded: LoadedStudy, host: str = "127.0.0.1", port: int = 8080,
          ready: Callable[[str], None] | None = None) -> None:
    """Serve the dashboard of a study file's storage until Ctrl-C.

    Prints the address of each of the file's studies (``ready`` gets the
    base address once the server listens).
    """
    settings = loaded.study
    url = settings.storage_url
    database = sqlite_path(url)
    if database is not None and not database.exists():
        raise InputError(f"{loaded.path}: no study stored yet ({database} does not exist); "
                         f"run: python -m tuner run {loaded.path}")
    import waitress

    storage = optuna.storages.get_storage(url)
    stored = {s.study_name for s in storage.get_all_studies()}
    # Waitress warns of a queue of requests waiting for a thread: a moment's load, not news.
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)
    try:
        server = waitress.create_server(dashboard_app(url), host=host, port=port,
                                        threads=THREADS, channel_timeout=IDLE_TIMEOUT_S)
    except OSError as exc:
        raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); "
                         "choose another --port") from None
    # Several addresses (e.g. localhost: IPv4 and IPv6): the first one's port.
    listening = getattr(server, "effective_port", None) or server.effective_listen[0][1]
    base = f"http://{host}:{listening}/dashboard"
    print(f"optuna-dashboard of {url} (best trials: feasible only)")
    for role in settings.roles:
        name = settings.study_name(role)
        where = (f"{base}/studies/{storage.get_study_id_from_name(name)}" if name in stored
                 else "not run yet")
        print(f"  {name} ({role}): {where}")
    print("Ctrl-C to stop", flush=True)
    if ready is not None:
        ready(base)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
