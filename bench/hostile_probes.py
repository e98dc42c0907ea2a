"""Issue 23's hostile inputs 4, 6, 9 and 10, probed through the command line of
two checkouts side by side: this one and an older commit (default f6aff78, the
project before that issue) in a git worktree.

Usage::

    python bench/hostile_probes.py [--commit f6aff78]

Items 1-3, 5, 7 and 8 are ``tests/test_hostile_inputs.py``, which runs against
an older checkout as it is (``PYTHONPATH=WORKTREE python -m pytest
tests/test_hostile_inputs.py`` from a copy of this ``tests/``). These four need
modules of this checkout in their tests, so they are probed here instead:

4. one idle connection open: do 8 concurrent dashboard requests complete?
6. ``/api/studies/1?after=zz``: 4xx or 500?
9. an unreachable ``cluster``: how long until the error, and was a study written?
10. a new controller order: does ``evaluate`` say it compiles?
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STUDY = """
name = "tiny"
structure = "pid"
sampler = "random"
seed = 3
n_trials = 2
early_stopping = false
enqueue = ["{pid}"]
storage = "sqlite:///tiny.db"
{extra}
[space]
Kp = [5.0, 100.0]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tuner(checkout: Path, folder: Path, *args: str, timeout: float = 600
          ) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    return subprocess.run([sys.executable, "-m", "tuner", *args], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=timeout)


def write_study(folder: Path, extra: str = "") -> Path:
    pid = ROOT / "studies" / "reference_pid.json"
    path = folder / "tiny.toml"
    path.write_text(STUDY.format(pid=pid, extra=extra))
    return path


def get(url: str, timeout: float) -> str:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return str(response.status)
    except urllib.error.HTTPError as exc:
        return str(exc.code)
    except OSError as exc:
        return f"no answer ({type(exc).__name__})"


def dashboard_probes(checkout: Path, folder: Path) -> tuple[str, str]:
    """Items 4 and 6 on a dashboard of a two-trial study."""
    study = write_study(folder)
    done = tuner(checkout, folder, "run", str(study))
    if done.returncode:
        return f"run failed: {done.stderr.strip()[-200:]}", "-"
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    server = subprocess.Popen([sys.executable, "-m", "tuner", "dashboard", str(study),
                               "--port", str(port)], cwd=folder, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while get(f"{base}/api/studies", 2) != "200":
            if time.monotonic() > deadline:
                return "dashboard did not start", "-"
            time.sleep(0.3)
        idle = socket.create_connection(("127.0.0.1", port))
        idle.sendall(b"GET /api/studies HTTP/1.1\r\n")   # a request line, then silence
        time.sleep(0.5)
        started = time.monotonic()
        with concurrent.futures.ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(lambda _: get(f"{base}/api/studies", 15), range(8)))
        took = time.monotonic() - started
        ok = sum(a == "200" for a in answers)
        item4 = f"{ok} of 8 requests answered in {took:.1f} s"
        idle.close()   # a one-threaded server answers again once it is gone
        item6 = f"HTTP {get(f'{base}/api/studies/1?after=zz', 15)}"
        return item4, item6
    finally:
        server.terminate()
        server.wait(30)


def cluster_probe(checkout: Path, folder: Path) -> str:
    """Item 9: an unreachable scheduler (a closed local port)."""
    study = write_study(folder, extra=f'cluster = "tcp://127.0.0.1:{free_port()}"')
    started = time.monotonic()
    done = tuner(checkout, folder, "run", str(study))
    took = time.monotonic() - started
    written = (folder / "tiny.db").exists() and (folder / "tiny.db").stat().st_size > 0
    last = (done.stderr.strip().splitlines() or ["(nothing)"])[-1][:90]
    return (f"exit {done.returncode} after {took:.0f} s, study database "
            f"{'written' if written else 'not written'}: {last}")


def compile_probe(checkout: Path, folder: Path) -> str:
    """Item 10: ``evaluate`` of an order no cache holds (a fresh cache folder)."""
    controller = folder / "order7.json"
    a = [[0.5 if i == j else 0.0 for j in range(7)] for i in range(7)]
    controller.write_text('{"type": "ss", "A": %s, "B": %s, "C": %s, "D": 0.0}' % (
        a, [0.0] * 6 + [0.01], [0.0] * 6 + [0.01]))
    env_cache = {"TUNER_CACHE_DIR": str(folder / "cache"), "XDG_CACHE_HOME": str(folder / "cache")}
    env = {**os.environ, "PYTHONPATH": str(checkout), **env_cache}
    done = subprocess.run([sys.executable, "-m", "tuner", "evaluate", str(controller)],
                          cwd=folder, env=env, capture_output=True, text=True, timeout=900)
    notice = [line for line in done.stderr.splitlines() if "compil" in line.lower()]
    return f"says: {notice[0][:90]}" if notice else "says nothing about a compile"


def probe(checkout: Path) -> dict[str, str]:
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name, function in (("4, 6", dashboard_probes), ("9", cluster_probe),
                               ("10", compile_probe)):
            sub = folder / name.replace(", ", "_")
            sub.mkdir()
            result = function(checkout, sub)
            if isinstance(result, tuple):
                results["4"], results["6"] = result
            else:
                results[name] = result
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--commit", default="f6aff78", help="the older commit (default f6aff78)")
    args = parser.parse_args()
    worktree = Path(tempfile.mkdtemp(prefix="hostile-")) / "old"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(worktree),
                    args.commit], check=True)
    try:
        old, new = probe(worktree), probe(ROOT)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)],
                       check=False)
        shutil.rmtree(worktree.parent, ignore_errors=True)
    print(f"| item | {args.commit} | this checkout |\n|---|---|---|")
    for item in ("4", "6", "9", "10"):
        print(f"| {item} | {old[item]} | {new[item]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
