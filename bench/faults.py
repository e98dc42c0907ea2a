"""Fault injection: kill, signal and damage real runs, then check nothing was lost.

Each fault runs the tiny PID study of ``tests/test_run.py`` in a fresh folder
(new study) or on one with trials (old study), injects the fault, then runs
the same command again and checks: the completed trials before the fault are
all there with the same values (none lost), and the next run ends with exit
code 0 (the study is usable). Prints one line per fault and the counts, which
must all be 0.

    python bench/faults.py [--kills 10] [--seed 1] [--only LABEL]

Faults: kill -9 at a random moment of a new and of an old study; three
workers on a new study; a 0-byte database file; optuna-dashboard started
first on the new study's file and read while the run creates it; SIGTERM and
SIGHUP mid-run; SIGTERM to three workers (no process may be left); the
database file removed mid-run (one line, exit 2, and the same command starts
anew); the results folder read-only mid-run (a read-only bind mount); the
disk full mid-run (a 3 MB tmpfs, where this user may mount one; the run must
end with one line and exit code 2); a truncated, a garbage and an empty
compiled rollout in the cache; the database's folder read-only mid-run; a
PostgreSQL server stopped mid-run and started again (``bench/own_postgres.py``).
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import closing
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "studies" / "reference_pid.json"


def storage_of(folder: Path) -> str:
    """The folder's study storage: SQLite ``tiny.db``, or the URL in ``storage.url``."""
    url = folder / "storage.url"
    return url.read_text() if url.exists() else f"sqlite:///{folder}/tiny.db"


def write_study(folder: Path, n_trials: int) -> Path:
    path = folder / "tiny.toml"
    path.write_text(
        f'name = "tiny"\nstorage = "{storage_of(folder)}"\ntarget = "c2"\n'
        f'structure = "pid"\nseed = 3\nn_trials = {n_trials}\nn_jobs = 1\n'
        f'heartbeat_interval = 1\ngrace_period = 2\nenqueue = ["{REFERENCE}"]\n'
        "[space]\nKp = [5.0, 100.0]\nKi = [5.0, 1000.0]\nKd = [0.3, 10.0]\nTf = [0.001, 0.02]\n")
    return path


def run(folder: Path, *args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tuner", "run", str(folder / "tiny.toml"), *args],
                            cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})


def completed(folder: Path) -> dict[int, float]:
    """trial_id -> value of the complete trials (read only; {} before the tables exist)."""
    if (folder / "storage.url").exists():
        import sqlalchemy

        engine = sqlalchemy.create_engine(storage_of(folder))
        try:
            with engine.connect() as db:
                return dict(db.execute(sqlalchemy.text(
                    "SELECT t.trial_id, v.value FROM trials t JOIN trial_values v "
                    "ON v.trial_id = t.trial_id WHERE t.state = 'COMPLETE'")).all())
        except sqlalchemy.exc.SQLAlchemyError:   # server down, or tables not created yet
            return {}
        finally:
            engine.dispose()
    database = folder / "tiny.db"
    if not database.exists():
        return {}
    try:
        with closing(sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=30)) as db:
            return dict(db.execute("SELECT t.trial_id, v.value FROM trials t JOIN trial_values v "
                                   "ON v.trial_id = t.trial_id WHERE t.state = 'COMPLETE'"))
    except sqlite3.OperationalError:   # tables not created yet
        return {}


def check(folder: Path, before: dict[int, float], env: dict | None = None) -> tuple[int, bool]:
    """(trials lost, usable): run the study on to 10 more trials after the fault."""
    time.sleep(2.5)   # past the grace period: a killed trial is stale
    write_study(folder, n_trials=len(completed(folder)) + 10)
    again = run(folder, env=env)
    _, err = again.communicate(timeout=600)
    after = completed(folder)
    lost = sum(1 for trial_id, value in before.items() if after.get(trial_id) != value)
    return lost, again.returncode == 0 and "Traceback" not in err


def kill_at_random(folder: Path, rng: random.Random, old: bool) -> dict[int, float]:
    if old:
        write_study(folder, n_trials=5)
        run(folder).wait(timeout=600)
    write_study(folder, n_trials=1000)
    process = run(folder)
    time.sleep(rng.uniform(0.0, 4.0))
    before = completed(folder)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    return before


def signal_mid_run(folder: Path, number: int) -> dict[int, float]:
    process = _mid_run(folder, 1000)
    process.send_signal(number)
    process.wait(timeout=120)
    if process.returncode != 128 + number:
        raise RuntimeError(f"{signal.Signals(number).name}: exit code {process.returncode}")
    return completed(folder)


def workers_on_a_new_study(folder: Path) -> dict[int, float]:
    write_study(folder, n_trials=12)
    process = run(folder, "--workers", "3")
    _, err = process.communicate(timeout=600)
    with closing(sqlite3.connect(folder / "tiny.db")) as db:
        finished = db.execute("SELECT COUNT(*) FROM trials WHERE state IN ('COMPLETE', 'PRUNED')"
                              ).fetchone()[0]
    if process.returncode != 0 or finished != 12:
        raise RuntimeError(f"three workers: exit {process.returncode}, {finished} trials for "
                           f"n_trials = 12: {err.strip()[-200:]}")
    return completed(folder)


def empty_database(folder: Path) -> dict[int, float]:
    (folder / "tiny.db").write_bytes(b"")
    return {}


def dashboard_first(folder: Path) -> dict[int, float]:
    """optuna-dashboard on the study's file before it exists (it leaves a 0-byte
    file and exits), then the run, read by a dashboard while it goes on."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    def start_dashboard() -> subprocess.Popen:
        return subprocess.Popen(["optuna-dashboard", f"sqlite:///{folder}/tiny.db", "--port",
                                 str(port), "--quiet"], cwd=folder, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)

    def read() -> bool:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=5) as r:
                return r.status == 200
        except OSError:
            return False

    dashboard = start_dashboard()
    try:
        deadline = time.monotonic() + 30
        while dashboard.poll() is None and not read() and time.monotonic() < deadline:
            time.sleep(0.2)
        write_study(folder, n_trials=400)   # about 10 s: the dashboard starts in about 2
        process = run(folder)
        reads = 0
        while process.poll() is None:
            if dashboard.poll() is not None and completed(folder):
                dashboard = start_dashboard()   # the tables exist now
            reads += read()
            time.sleep(0.05)
        _, err = process.communicate()
        if process.returncode != 0 or not reads:
            raise RuntimeError(f"run beside the dashboard: exit {process.returncode}, "
                               f"{reads} reads: {err.strip()[-200:]}")
    finally:
        dashboard.terminate()
        dashboard.wait(timeout=30)
    return completed(folder)


#: tmpfs mounts to undo after the fault's check.
MOUNTS: list[Path] = []
SERVERS: list = []   # OwnPostgres servers of the fault running


def disk_full(folder: Path) -> dict[int, float] | None:
    """The disk fills up mid-run; None where no tmpfs can be mounted."""
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs",
                                            str(folder)], capture_output=True).returncode != 0:
        return None
    MOUNTS.append(folder)
    filler = folder / "filler"
    filler.write_bytes(b"\0" * 2_200_000)   # room for the tables and a few trials
    write_study(folder, n_trials=100_000)
    process = run(folder)
    _, err = process.communicate(timeout=600)
    errors = [line for line in err.splitlines() if "error:" in line]
    if process.returncode != 2 or "Traceback" in err or len(errors) != 1:
        raise RuntimeError(f"disk full: exit {process.returncode}: {err.strip()[-300:]}")
    filler.unlink()   # room again for the check's run
    return completed(folder)


def _mid_run(folder: Path, n_trials: int = 100_000, *args: str) -> subprocess.Popen:
    """A run of the tiny study, once it has 3 complete trials."""
    write_study(folder, n_trials=n_trials)
    process = run(folder, *args)
    while len(completed(folder)) < 3 and process.poll() is None:
        time.sleep(0.05)
    return process


def _one_line_exit_2(label: str, process: subprocess.Popen, err: str) -> None:
    errors = [line for line in err.splitlines() if "error:" in line]
    if process.returncode != 2 or "Traceback" in err or len(errors) != 1:
        raise RuntimeError(f"{label}: exit {process.returncode}: {err.strip()[-300:]}")


def database_removed(folder: Path) -> dict[int, float]:
    """The database file deleted mid-run: one line, exit 2; its trials went
    with it (nothing to keep), and the same command starts the study anew."""
    process = _mid_run(folder)
    for suffix in ("", "-wal", "-shm"):
        (folder / f"tiny.db{suffix}").unlink(missing_ok=True)
    _, err = process.communicate(timeout=600)
    _one_line_exit_2("database removed", process, err)
    return {}


def _read_only(path: Path) -> bool:
    """``path`` made read-only for root too (a read-only bind mount); False
    where this user cannot mount."""
    if os.geteuid() != 0 or subprocess.run(["mount", "--bind", str(path), str(path)],
                                           capture_output=True).returncode != 0:
        return False
    subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], check=True)
    return True


def read_only_mid_run(folder: Path, part: str) -> dict[int, float] | None:
    """The database's folder or the results folder made read-only mid-run
    (a run's open files stay writable): the run ends cleanly or in one line
    with exit 2; the mount is undone before the check."""
    target = folder / part
    target.mkdir(exist_ok=True)
    process = _mid_run(folder, 60)
    if not _read_only(target):
        process.kill()
        process.wait()
        return None
    try:
        _, err = process.communicate(timeout=600)
        if process.returncode != 0:
            _one_line_exit_2(f"{part} read-only", process, err)
        return completed(folder)
    finally:
        subprocess.run(["umount", "--lazy", str(target)], check=True)


def workers_sigterm(folder: Path) -> dict[int, float]:
    """SIGTERM to a run of three workers: exit 143, and no process of it left."""
    import psutil

    process = _mid_run(folder, 100_000, "--workers", "3")
    time.sleep(2.0)
    family = psutil.Process(process.pid).children(recursive=True)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    _, alive = psutil.wait_procs(family, timeout=30)
    if process.returncode != 128 + signal.SIGTERM or "Traceback" in err or alive:
        raise RuntimeError(f"SIGTERM to three workers: exit {process.returncode}, "
                           f"{len(alive)} processes left: {err.strip()[-200:]}")
    return completed(folder)


def postgresql_stopped(folder: Path) -> dict[int, float]:
    """A PostgreSQL server of its own stopped mid-run: one line, exit 2; started
    again before the check, which must find every trial stored before."""
    from own_postgres import OwnPostgres

    server = OwnPostgres()
    SERVERS.append(server)
    (folder / "storage.url").write_text(server.new_database())
    process = _mid_run(folder)
    server.stop()
    _, err = process.communicate(timeout=600)
    _one_line_exit_2("PostgreSQL stopped", process, err)
    server.start()
    return completed(folder)


def damaged_cache(folder: Path, damage: str) -> dict[int, float]:
    cache = folder / "cache"
    write_study(folder, n_trials=2)
    run(folder, env={"TUNER_CACHE_DIR": str(cache)}).wait(timeout=600)   # builds the library
    for library in cache.glob("*.so"):
        data = library.read_bytes()
        library.write_bytes({"truncated": data[:len(data) // 2], "garbage": os.urandom(len(data)),
                             "empty": b""}[damage])
    return completed(folder)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=10, help="random kill -9 moments (half on new studies)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--only", default="", help="run only the faults whose label contains this")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    faults = [(f"kill -9, {'old' if i % 2 else 'new'} study", lambda f, i=i: kill_at_random(f, rng, i % 2 == 1), None)
              for i in range(args.kills)]
    faults += [("three workers, new study", workers_on_a_new_study, None),
               ("0-byte database file", empty_database, None),
               ("dashboard first, new study", dashboard_first, None),
               ("disk full mid-run", disk_full, None),
               ("SIGTERM mid-run", lambda f: signal_mid_run(f, signal.SIGTERM), None),
               ("SIGHUP mid-run", lambda f: signal_mid_run(f, signal.SIGHUP), None),
               ("SIGTERM, three workers", workers_sigterm, None),
               ("database removed mid-run", database_removed, None),
               ("results read-only mid-run", lambda f: read_only_mid_run(f, "results"), None),
               ("database folder read-only", lambda f: read_only_mid_run(f, "."), None),
               ("PostgreSQL stopped mid-run", postgresql_stopped, None)]
    faults += [(f"{damage} compiled rollout", lambda f, d=damage: damaged_cache(f, d), damage)
               for damage in ("truncated", "garbage", "empty")]
    faults = [fault for fault in faults if args.only in fault[0]]
    lost_total = unusable = errors = skipped = 0
    for label, inject, cache in faults:
        with tempfile.TemporaryDirectory() as name:
            folder = Path(name)
            env = {"TUNER_CACHE_DIR": str(folder / "cache")} if cache else None
            try:
                before = inject(folder)
                if before is None:
                    skipped += 1
                    print(f"{label:<28} skipped: this user cannot mount here")
                    continue
                lost, usable = check(folder, before, env)
            except Exception as exc:  # noqa: BLE001 - counted and shown
                errors += 1
                print(f"{label:<28} error: {exc}")
                continue
            finally:
                while MOUNTS:
                    subprocess.run(["umount", "--lazy", str(MOUNTS.pop())], check=True)
                while SERVERS:   # after the check, which needs the server
                    SERVERS.pop().remove()
            lost_total += lost
            unusable += not usable
            print(f"{label:<28} trials before {len(before):>4}  lost {lost}  "
                  f"{'usable' if usable else 'UNUSABLE'}")
    print(f"faults injected {len(faults) - skipped}, trials lost {lost_total}, studies left "
          f"unusable {unusable}, faults that went wrong {errors}"
          + (f" ({skipped} skipped)" if skipped else ""))
    sys.exit(1 if lost_total or unusable or errors else 0)


if __name__ == "__main__":
    main()
