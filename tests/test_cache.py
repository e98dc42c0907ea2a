"""The compiled-rollout cache verifies what it loads: a damaged library is built
again, never loaded (a truncated one crashed every run with SIGBUS; a garbage or
empty one, also from CC=/bin/true, failed every run and was never rebuilt)."""

import os
import shutil
import subprocess
import sys
import time

import pytest
from conftest import ROOT

# A short closed-loop run of the reference PID (order 2) and of a gain (order 0);
# prints the result and whether the compiled rollout served it.
SCRIPT = (
    "import numpy as np\n"
    "from objectives.controller import from_dict\n"
    "from objectives.loop import rollout, simulate\n"
    "from objectives.models import NOMINAL\n"
    "for spec in ({'type': 'pid', 'Kp': 22.9, 'Ki': 97.7, 'Kd': 2.37, 'Tf': 0.0042},\n"
    "             {'type': 'tf', 'num': [20.0], 'den': [1.0]}):\n"
    "    c = from_dict(spec)\n"
    "    r = simulate(NOMINAL.parameter_vector, c, n_samples=2500)\n"
    "    print(repr(float(np.ptp(r.tool_position[2000:]))), rollout(c.order).compiled)\n")


def run(cache, **env):
    done = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "TUNER_CACHE_DIR": str(cache), **env})
    assert done.returncode == 0, done.stderr   # a SIGBUS gives -7
    return done.stdout.split("\n"), done.stderr


def library(cache, order):
    (found,) = cache.glob(f"tuner_loop_exact_n{order}_*.so")
    return found


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A cache with the order-2 and order-0 libraries, and their results."""
    cache = tmp_path_factory.mktemp("cache")
    lines, _ = run(cache)
    assert lines[0].endswith("True") and lines[1].endswith("True")
    return cache, lines


DAMAGE = {
    "truncated": lambda path, other: path.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2]),
    "garbage": lambda path, other: path.write_bytes(os.urandom(path.stat().st_size)),
    "empty": lambda path, other: path.write_bytes(b""),
    # Another order's library and its checksum under this one's name.
    "other_order": lambda path, other: (shutil.copy(other, path),
                                        shutil.copy(other.with_suffix(".sha256"),
                                                    path.with_suffix(".sha256"))),
}


@pytest.mark.slow
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_library_is_built_again(tmp_path, built, damage):
    cache, expected = built
    shutil.copytree(cache, tmp_path / "cache")
    cache = tmp_path / "cache"
    target = library(cache, 2)
    DAMAGE[damage](target, library(cache, 0))
    lines, stderr = run(cache)
    assert lines == expected   # the same numbers, from a compiled rollout
    if damage != "other_order":  # caught by its checksum, before loading
        assert "cannot be verified" in stderr and "building it again" in stderr
    assert not list(cache.glob("*.part"))
    # Rebuilt and verified: the next run uses it without a word.
    again, stderr = run(cache)
    assert again == expected and "cannot be verified" not in stderr


@pytest.mark.slow
def test_a_compiler_that_writes_nothing_caches_nothing(tmp_path, built):
    _, expected = built
    cache = tmp_path / "cache"
    cache.mkdir()
    stale = cache / "tuner_loop_exact_n2_0123456789abcdef.so.part"   # a killed build's leftover
    stale.write_bytes(b"half")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    lines, stderr = run(cache, CC="/bin/true")
    # The VM's answer is the compiled one (test_loop checks it to 1e-12); here: no library.
    assert [line.split()[1] for line in lines if line] == ["False", "False"]
    assert "compiling the rollout failed" in stderr
    assert not list(cache.glob("*.so")) and not list(cache.glob("*.part"))
    lines, _ = run(cache)   # a real compiler afterwards builds and uses it
    assert lines == expected
