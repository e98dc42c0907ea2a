import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "benchmark"


@pytest.fixture(scope="session")
def reference() -> dict:
    """The BENCHMARK.md test vector (``shared/benchmark/reference_pid.json``)."""
    path = SHARED / "reference_pid.json"
    if not path.exists():
        pytest.fail(f"test vector missing: {path} (the shared/ folder must sit beside the repo)")
    return json.loads(path.read_text())


@pytest.fixture(scope="session")
def reference_controller(reference):
    from objectives.controller import from_dict

    return from_dict(reference["controller"])
