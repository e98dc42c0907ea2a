"""A compile of a new controller order says so: a line on stderr before it
starts (with its likely duration when long), and ``compiling order N`` on a
run's progress bar while it lasts (an order-40 loop built for 88 s under
load with nothing shown)."""

import json
import logging
import os
import subprocess
import sys

from conftest import ROOT


def evaluate(folder, cache):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TUNER_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-m", "tuner", "evaluate", str(folder / "ss3.json"),
                           "--json"], cwd=folder, capture_output=True, text=True, timeout=600,
                          env=env)
    assert done.returncode == 0, done.stderr
    json.loads(done.stdout)   # stdout is the result alone
    return done.stderr


def test_evaluate_of_a_new_order_announces_its_compile_once(tmp_path):
    (tmp_path / "ss3.json").write_text(json.dumps({
        "type": "ss", "A": [[0.5, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.1]],
        "B": [0.1, 0.1, 0.1], "C": [0.1, 0.1, 0.1], "D": 2.0}))
    cache = tmp_path / "cache"
    first = evaluate(tmp_path, cache)
    notices = [line for line in first.splitlines() if "compiling" in line]
    assert notices and all(line.startswith("order 3: compiling the") for line in notices), first
    assert f"cached afterwards in {cache}" in notices[0]
    assert "Traceback" not in first
    assert "compiling" not in evaluate(tmp_path, cache)   # cached: nothing to say


def test_a_long_build_says_how_long_before_it_starts():
    from objectives.compiled import LONG_BUILD_BYTES, _build_notice

    short = _build_notice("order 3", "the rollout", 40_000)
    assert short.startswith("order 3: compiling the rollout (the first time only; cached")
    long = _build_notice("order 40", "the rollout", 257_000)   # an order-40 loop's source
    assert long.startswith("order 40: compiling the rollout, about 10-26 s, a minute or more")
    assert "about" in _build_notice("order 30", "the rollout", LONG_BUILD_BYTES)
    assert "about" not in _build_notice("order 20", "the rollout", LONG_BUILD_BYTES - 1)


def test_the_progress_bar_shows_a_build_while_it_lasts():
    from objectives.compiled import builds
    from tuner.build_notice import show_build_notices
    from tuner.runtime import Progress

    show_build_notices()
    progress = Progress("tiny_c2", 10, ["J"], quiet=True)
    try:
        builds.info("order 7: compiling", extra={"build": "order 7", "building": True})
        assert progress.bar.postfix == "compiling order 7"
        builds.info("order 7: built", extra={"build": "order 7", "building": False})
        assert not progress.bar.postfix
    finally:
        progress.close()
    builds.info("order 8: compiling", extra={"build": "order 8", "building": True})
    assert not progress.bar.postfix   # a closed bar no longer watches
    logging.getLogger("objectives.compiled.builds").info(
        "order 8: built", extra={"build": "order 8", "building": False})
