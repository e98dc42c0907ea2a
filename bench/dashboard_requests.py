"""Dashboard under a team's load: the request times of ``python -m tuner
dashboard`` with concurrent clients and idle connections held open.

A study of ``--trials`` stored trials (made directly, nothing evaluated) is
served by the real command on a free loopback port. ``--idle`` connections
each send a request line and then nothing, and stay open; meanwhile
``--clients`` clients each send ``--rounds`` rounds of the dashboard's
requests (the page, the study list, the study's trials, a static file, and
two bad requests that must get a 4xx). Prints the median and the maximum
request time (target: under 2 s) and every answer's status.

    python bench/dashboard_requests.py [--clients 8] [--idle 1] [--rounds 5] [--trials 300]
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: The requests of one round: (path, whether a 4xx is the right answer).
REQUESTS = (("/dashboard", False), ("/api/studies", False), ("/api/studies/1", False),
            ("/api/studies/1?after=10", False), ("/favicon.ico", False),
            ("/api/studies/1?after=zz", True), ("/static/../../etc/passwd", True))


def make_study(folder: Path, trials: int = 300) -> Path:
    """A study file in ``folder`` whose storage holds ``trials`` finished trials."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    database = folder / "load.db"
    path = folder / "load.toml"
    path.write_text(f'name = "load"\nstorage = "sqlite:///{database.as_posix()}"\nn_trials = 1\n')
    study = optuna.create_study(study_name="load", storage=f"sqlite:///{database.as_posix()}")
    kp = optuna.distributions.FloatDistribution(2.0, 200.0, log=True)
    for i in range(trials):
        study.add_trial(optuna.trial.create_trial(
            params={"Kp": 2.0 + i % 150}, distributions={"Kp": kp}, value=100.0 + i % 17,
            user_attrs={"V_C2": 100.0 + i % 17, "feasible": i % 3 != 0},
            system_attrs={"constraints": [0.0 if i % 3 else 1.0]}))
    return path


@contextmanager
def dashboard(study_file: Path, timeout: float = 120.0) -> Iterator[str]:
    """``python -m tuner dashboard STUDY --port 0`` running; its base address
    (``http://127.0.0.1:PORT``). Stopped with Ctrl-C (SIGINT) at the end."""
    process = subprocess.Popen(
        [sys.executable, "-m", "tuner", "dashboard", str(study_file), "--port", "0"],
        cwd=study_file.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + timeout
        base = None
        while base is None and time.monotonic() < deadline:
            line = process.stdout.readline()
            if not line:
                raise RuntimeError(f"the dashboard ended: {process.stderr.read().strip()}")
            found = re.search(r"http://[^/\s]+", line)
            base = found.group(0) if found else None
        if base is None:
            raise RuntimeError("the dashboard printed no address in time")
        yield base
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@contextmanager
def idle_connections(base: str, count: int) -> Iterator[list[socket.socket]]:
    """``count`` connections to ``base`` that sent a request line and nothing more."""
    host, port = base.removeprefix("http://").rsplit(":", 1)
    sockets = []
    try:
        for _ in range(count):
            sock = socket.create_connection((host, int(port)), timeout=10)
            sock.sendall(b"GET /api/studies HTTP/1.1\r\n")
            sockets.append(sock)
        yield sockets
    finally:
        for sock in sockets:
            sock.close()


def request(url: str, timeout: float) -> tuple[int, float]:
    """The status of a GET of ``url`` and its time in seconds (including the
    body's transfer)."""
    started = time.perf_counter()
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            response.read()
            status = response.status
    except urllib.error.HTTPError as exc:
        status = exc.code
    return status, time.perf_counter() - started


def measure(base: str, clients: int = 8, idle: int = 1, rounds: int = 5,
            timeout: float = 60.0) -> list[tuple[str, bool, int, float]]:
    """Every request of ``clients`` concurrent clients, ``rounds`` rounds of
    :data:`REQUESTS` each, with ``idle`` idle connections held open: (path,
    whether a 4xx is right, status, seconds). A request that takes more
    than ``timeout`` raises."""
    work = [(path, bad) for _ in range(rounds) for path, bad in REQUESTS]

    def client(_: int) -> list[tuple[str, bool, int, float]]:
        return [(path, bad, *request(base + path, timeout)) for path, bad in work]

    with idle_connections(base, idle), ThreadPoolExecutor(clients) as pool:
        return [answer for answers in pool.map(client, range(clients)) for answer in answers]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--idle", type=int, default=1, help="idle connections held open")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of requests per client")
    parser.add_argument("--trials", type=int, default=300, help="trials in the served study")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        study_file = make_study(Path(folder), args.trials)
        with dashboard(study_file) as base:
            started = time.perf_counter()
            answers = measure(base, args.clients, args.idle, args.rounds)
            wall = time.perf_counter() - started
    times = [seconds for *_, seconds in answers]
    statuses = collections.Counter(status for _, _, status, _ in answers)
    wrong = [(path, status) for path, bad, status, _ in answers
             if (400 <= status < 500) != bad]
    print(f"{len(answers)} requests from {args.clients} clients, {args.idle} idle connection(s) "
          f"open, {args.trials} trials: {wall:.1f} s")
    print(f"request time: median {statistics.median(times):.3f} s, max {max(times):.3f} s "
          "(target: under 2 s)")
    print("statuses: " + ", ".join(f"{s}: {n}" for s, n in sorted(statuses.items())))
    if wrong:
        print(f"WRONG answers: {wrong[:5]}")
        sys.exit(1)


if __name__ == "__main__":
    main()
