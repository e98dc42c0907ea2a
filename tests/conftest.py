import json
import uuid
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


@pytest.fixture(scope="session")
def postgres_server(tmp_path_factory):
    """A PostgreSQL server of the pgserver wheel, on a Unix socket, for the session."""
    import pgserver

    server = pgserver.get_server(tmp_path_factory.mktemp("pgdata"), cleanup_mode="stop")
    yield server
    server.cleanup()


def new_database(server) -> str:
    """The URL of a new, empty database on the PostgreSQL ``server``."""
    name = f"t_{uuid.uuid4().hex[:12]}"
    server.psql(f"CREATE DATABASE {name};")
    socket = server.get_uri().partition("host=")[2]
    return f"postgresql+psycopg://postgres@/{name}?host={socket}"


@pytest.fixture(params=["sqlite", "postgresql"])
def storage_url(request, tmp_path):
    """A new, empty database of each kind: the SQLite file ``tmp_path/tiny.db``,
    or a database on the session's PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/tiny.db"
    return new_database(request.getfixturevalue("postgres_server"))


def cli_in_process(argv: list[str]) -> tuple[int, str]:
    """``python -m tuner ARGV`` in this process: its exit code (argparse's
    SystemExit included) and its stderr; stdout is dropped."""
    import contextlib
    import io

    from tuner import cli

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(argv)
        except SystemExit as exc:   # argparse's --help (0) or its one-line error (2)
            code = exc.code if isinstance(exc.code, int) else 2
    return code, err.getvalue()
