"""tuner: optimization-based tuning of fixed-order controllers for the
flexible-manipulator benchmark of Moberg, Öhr and Gunnarsson.

The Python API (docs/api.md; :mod:`tuner.api`)::

    import tuner
    tuner.evaluate("studies/reference_pid.json").V
    tuner.run("studies/quick.toml", n_trials=200).best["C2"].values

Its functions are imported on first use (PEP 562 ``__getattr__``), so that
``import tuner`` and ``python -m tuner --help`` import no NumPy, CasADi or Optuna.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: The API's names, all from :mod:`tuner.api`.
API = ("Best", "Run", "best", "controller", "design", "evaluate", "export", "load_controller",
       "load_study", "run")

__all__ = ["__version__", *API]


def __getattr__(name: str) -> Any:
    if name in API:
        api = importlib.import_module("tuner.api")
        # All at once, and after tuner.api's own imports: importing the module
        # tuner.export binds it here as ``export``, and the API's function of
        # that name must win (``from tuner.export import ..`` still gets the module).
        globals().update({key: getattr(api, key) for key in API})
        return globals()[name]
    raise AttributeError(f"module 'tuner' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *API})
