"""The discrete closed loop (BENCHMARK.md §2), generated from the CasADi plant.

One sample of the loop is a CasADi Function built from :func:`plant_rhs`:
measurement through the delay line, noise, controller, gain, saturation, and
the plant integrated over the sample by classic RK4 with two substeps, inputs
held (zero-order hold). The rollout over all samples runs that Function as C:
CasADi generates the code, the system C compiler builds it once per
controller order into a shared library cached on disk, and ctypes calls it
(releasing the GIL, so threads run rollouts in parallel). Without a working
compiler the same Function runs in CasADi's virtual machine, slower.

Loop state ``[x (8), xc (order), delay line (4)]``; the delay line holds
``qm`` at the previous four samples, so ``y_k = qm(t_k - d Ts) + n_k`` selects
tap ``d - 1`` (d = 1 or 4). Before t = 0 everything is at rest at zero.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from objectives import benchmark as bm
from objectives.controller import Controller
from objectives.disturbances import disturbances
from objectives.plant import N_PARAMETERS, N_STATES, plant_rhs, rhs_function, rk4_step, tool_position

log = logging.getLogger(__name__)

DELAY_LINE = 4  # taps: enough for Td = 2 ms
_COMPILE_FLAGS = ("-O2", "-fPIC", "-shared", "-Wl,-Bsymbolic")


@dataclass(frozen=True)
class Response:
    """Sampled response of one closed-loop run."""

    tool_position: np.ndarray   # z_k [m]
    torque: np.ndarray          # u_k after saturation [Nm]


def step_function(order: int, smooth_width: float | None = None) -> ca.Function:
    """One sample of the closed loop for a controller of the given order.

    ``step(state, inputs, params) -> (next_state, [z_k, u_k])`` with
    ``inputs = [w_k, v_k, n_k]`` and ``params`` = plant parameters, then
    ``vec(Ac), Bc, Cc, Dc``, the delay-tap selector (4) and the loop gain.
    """
    x = ca.SX.sym("x", N_STATES)
    xc = ca.SX.sym("xc", order)
    line = ca.SX.sym("delay_line", DELAY_LINE)
    w, v, noise = ca.SX.sym("w"), ca.SX.sym("v"), ca.SX.sym("n")
    p = ca.SX.sym("p", N_PARAMETERS)
    Ac = ca.SX.sym("Ac", order, order)
    Bc = ca.SX.sym("Bc", order)
    Cc = ca.SX.sym("Cc", 1, order)
    Dc = ca.SX.sym("Dc")
    tap = ca.SX.sym("tap", DELAY_LINE)
    gain = ca.SX.sym("gain")

    error = -(ca.dot(tap, line) + noise)
    controller_output = (ca.mtimes(Cc, xc) if order else 0) + Dc * error
    u = ca.fmin(ca.fmax(gain * controller_output, -bm.TORQUE_LIMIT), bm.TORQUE_LIMIT)
    f = rhs_function(smooth_width)
    x_next = rk4_step(f, x, u + w, v, p, bm.SAMPLE_TIME, bm.RK4_SUBSTEPS)
    xc_next = ca.mtimes(Ac, xc) + Bc * error
    line_next = ca.vertcat(x[0], line[:DELAY_LINE - 1])

    state = ca.vertcat(x, xc, line)
    params = ca.vertcat(p, ca.vec(Ac), Bc, ca.vec(Cc), Dc, tap, gain)
    return ca.Function(
        f"tuner_loop_step_n{order}",
        [state, ca.vertcat(w, v, noise), params],
        [ca.vertcat(x_next, xc_next, line_next), ca.vertcat(tool_position(x, p), u)],
        ["state", "inputs", "params"], ["next_state", "outputs"])


def loop_parameters(model_parameters: np.ndarray, controller: Controller,
                    gain: float = 1.0, delay_samples: int = bm.DELAY_SAMPLES) -> np.ndarray:
    """The ``params`` vector of :func:`step_function`."""
    if not 1 <= delay_samples <= DELAY_LINE:
        raise ValueError(f"delay_samples must be 1..{DELAY_LINE}, got {delay_samples}")
    tap = np.zeros(DELAY_LINE)
    tap[delay_samples - 1] = 1.0
    return np.concatenate([model_parameters, controller.A.ravel(order="F"), controller.B,
                           controller.C, [controller.D], tap, [gain]])


# --- Compiled rollout ----------------------------------------------------------

_DRIVER = r"""
#include <stdlib.h>
#include <string.h>
/* Rollout over n samples: inputs is n x 3 (w, v, noise), row-major. */
int {name}_rollout(const double* params, const double* inputs, long n,
                   double* z, double* u) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double** arg = malloc(sizeof(double*) * (sz_arg > 3 ? sz_arg : 3));
  double** res = malloc(sizeof(double*) * (sz_res > 2 ? sz_res : 2));
  casadi_int* iw = malloc(sizeof(casadi_int) * (sz_iw + 1));
  double* w = malloc(sizeof(double) * (sz_w + 1));
  double state[{nstate}], next[{nstate}], out[2];
  int status = 0;
  memset(state, 0, sizeof state);
  for (long k = 0; k < n; ++k) {
    arg[0] = state; arg[1] = inputs + 3 * k; arg[2] = params;
    res[0] = next; res[1] = out;
    if ({name}(arg, res, iw, w, 0)) { status = 1; break; }
    memcpy(state, next, sizeof state);
    z[k] = out[0]; u[k] = out[1];
  }
  free(arg); free(res); free(iw); free(w);
  return status;
}
"""


def cache_dir() -> Path:
    """Where compiled rollouts live: ``$TUNER_CACHE_DIR`` or ``~/.cache/tuner``."""
    root = os.environ.get("TUNER_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "tuner")
    return Path(root)


def _compile(step: ca.Function) -> Path | None:
    """Build ``step`` and its rollout driver into a cached shared library."""
    compiler = os.environ.get("CC") or "cc"
    if os.environ.get("TUNER_NO_COMPILE") or shutil.which(compiler) is None:
        return None
    name = step.name()
    with tempfile.TemporaryDirectory() as tmp:
        generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        generator.add(step)
        generator.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_text() + _DRIVER.replace("{name}", name).replace(
            "{nstate}", str(step.size1_in(0)))
        digest = hashlib.sha256((source + compiler + " ".join(_COMPILE_FLAGS)).encode()).hexdigest()
        target = cache_dir() / f"{name}_{digest[:16]}.so"
        if target.exists():
            return target
        Path(tmp, "rollout.c").write_text(source)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = Path(tempfile.mkstemp(dir=target.parent, suffix=".so.part")[1])
            subprocess.run([compiler, *_COMPILE_FLAGS, str(Path(tmp, "rollout.c")), "-o", str(partial)],
                           check=True, capture_output=True, text=True)
            os.replace(partial, target)  # atomic: concurrent builders never see half a file
        except (OSError, subprocess.CalledProcessError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            log.warning("compiling the rollout failed, using CasADi's VM (slower): %s",
                        detail.strip().splitlines()[-1] if detail.strip() else exc)
            return None
    return target


class Rollout:
    """Closed-loop simulation for controllers of one order."""

    def __init__(self, order: int, compiled: bool = True):
        self.order = order
        self.step = step_function(order)
        library = _compile(self.step) if compiled else None
        self.compiled = library is not None
        if self.compiled:
            function = getattr(ctypes.CDLL(str(library)), f"{self.step.name()}_rollout")
            double_p = ctypes.POINTER(ctypes.c_double)
            function.argtypes = [double_p, double_p, ctypes.c_long, double_p, double_p]
            function.restype = ctypes.c_int
            self._function = function
        self._vm: dict[int, ca.Function] = {}

    def run(self, params: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simulate; ``inputs`` is ``n x 3`` (w, v, noise). Returns z [m], u [Nm]."""
        params = np.ascontiguousarray(params, dtype=float)
        inputs = np.ascontiguousarray(inputs, dtype=float)
        n = inputs.shape[0]
        if not self.compiled:
            if n not in self._vm:
                self._vm[n] = self.step.mapaccum(n)
            _, outputs = self._vm[n](np.zeros(self.step.size1_in(0)), inputs.T,
                                     np.tile(params[:, None], (1, n)))
            outputs = np.array(outputs)
            return outputs[0].copy(), outputs[1].copy()
        z, u = np.empty(n), np.empty(n)
        double_p = ctypes.POINTER(ctypes.c_double)
        status = self._function(params.ctypes.data_as(double_p), inputs.ctypes.data_as(double_p),
                                n, z.ctypes.data_as(double_p), u.ctypes.data_as(double_p))
        if status:
            raise RuntimeError("the compiled rollout reported an error")
        return z, u


_ROLLOUTS: dict[tuple[int, bool], Rollout] = {}
_ROLLOUTS_LOCK = threading.Lock()


def rollout(order: int, compiled: bool = True) -> Rollout:
    """The (cached) :class:`Rollout` for a controller order."""
    with _ROLLOUTS_LOCK:
        key = (order, compiled)
        if key not in _ROLLOUTS:
            _ROLLOUTS[key] = Rollout(order, compiled)
        return _ROLLOUTS[key]


def benchmark_inputs(n_samples: int = bm.N_SAMPLES) -> np.ndarray:
    """The benchmark's ``n x 3`` input sequence (w, v, noise)."""
    d = disturbances()
    return np.column_stack([d.motor_torque, d.tool_torque, d.noise])[:n_samples]


_INPUTS: np.ndarray | None = None


def simulate(model_parameters: np.ndarray, controller: Controller, gain: float = 1.0,
             delay_samples: int = bm.DELAY_SAMPLES, n_samples: int = bm.N_SAMPLES,
             compiled: bool = True) -> Response:
    """Run the benchmark sequence through the closed loop of one model."""
    global _INPUTS
    if _INPUTS is None:
        _INPUTS = np.ascontiguousarray(benchmark_inputs())
    params = loop_parameters(model_parameters, controller, gain, delay_samples)
    z, u = rollout(controller.order, compiled).run(params, _INPUTS[:n_samples])
    return Response(z, u)


__all__ = ["Response", "Rollout", "benchmark_inputs", "cache_dir", "loop_parameters",
           "plant_rhs", "rollout", "simulate", "step_function"]
