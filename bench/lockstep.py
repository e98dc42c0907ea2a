"""Several runs advanced in lockstep (SIMD across lanes) against one run at a time.

Today a run is one C call: the CasADi-generated sample functions of the exact
loop (``zoh_function``, ``step_function``, ``segment_function`` of
:mod:`objectives.loop`) driven over the 54,000 samples by
``objectives/drivers/rollout_exact.c``. Here L runs of the same controller
order (the models of a set, or any L designs) advance together, sample by
sample, in one C call. No plant equation is written here: every piece of
dynamics is CasADi-generated code, the drivers below only move data.

Variants (each built with ``objectives.loop.compile_library``; the compiler
flags set for the build only):

* ``lane loop``: each lane's data contiguous (lane-major), the single-lane
  ``zoh`` called for each lane inside each sample (``#pragma omp simd`` on the
  lane loop); the lane's block is read straight from its own table.
* ``SX lanes``: one CasADi Function of L lanes, ``zoh`` called on L columns of
  SX symbols (its expressions inlined L times, nothing rewritten), data laid out
  lane-minor (element i of lane l at ``i * L + l``), so that the same
  operation of neighbouring lanes sits side by side for the compiler's SLP
  vectorizer. Each lane's segment block is gathered into the lane-minor
  buffer when its segment changes (only after a fallback).
* In both, a lane whose gear ends the sample in another segment is redone
  alone by the single-lane RK4 ``step`` (rare), as the one-run driver does.

Checks every lockstep result against today's ``Rollout.run`` bit for bit
(prints the largest difference) on the 23 runs of an evaluation and two
unstable (saturated) loops, then measures runs per second of each variant
against today's rollout in the same process: the two called back to back in
pairs (order swapped every pair), the median time of each and the median of
the pairs' ratios; last, the 20 runs of M1 and M2 on both cores' threads.

    python bench/lockstep.py [--pairs 7] [--lanes 4 8 10] [--repeats 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import ctypes
import statistics
import time
from pathlib import Path

import casadi as ca
import numpy as np

import objectives.loop as loop
from objectives import benchmark as bm
from objectives.controller import load
from objectives.executor import StridedExecutor
from objectives.kernels import zoh_kernel
from objectives.loop import (
    DISCRETIZATION_SIZE,
    N_SEGMENTS,
    benchmark_inputs,
    compile_library,
    discretization,
    fill_template,
    loop_parameters,
    rollout,
    segment_function,
    step_function,
    zoh_function,
)
from objectives.models import model_sets
from objectives.plant import N_PARAMETERS
from objectives.sensors import MOTOR_ONLY, Sensor, loop_of, loop_tag

ROOT = Path(__file__).resolve().parent.parent
BLOCK = loop._SEGMENT_SIZE

NATIVE = ("-O3", "-march=native", "-fopenmp-simd", "-ffp-contract=off", "-fno-trapping-math")
NATIVE_FMA = ("-O3", "-march=native", "-fopenmp-simd", "-ffp-contract=fast", "-fno-trapping-math")
PLAIN = ("-O2",)
# Portable: no -march; the lanes kernel is cloned for x86-64-v3 (AVX2, FMA) and the
# baseline, the loader picking the clone for the CPU it runs on.
CLONES = ("-O3", "-fopenmp-simd", "-ffp-contract=off", "-fno-trapping-math")

# Today's one-run driver (objectives/drivers/rollout_exact.c calling CasADi's zoh), here
# only to rebuild it with other flags, behind this bench's calling convention.
ONE_RUN = r"""
int {name}_one(const double* params, const double* tables, const double* inputs, long n,
               long lanes, double* z, double* u, long* n_fallback, int* failed) {
  double state[{nstate}];
  (void)lanes;
  memset(state, 0, sizeof state);
  *failed = {name}_rollout(params, tables, inputs, n, state, z, u, n_fallback);
  return 0;
}
"""


# Lane loop: lane l's state at states + l * nstate, its params at params + l * nparams,
# its table at tables + l * ntable; outputs z, u are lanes x n (lane-major).
LANE_LOOP = r"""
int {name}_rollout(const double* params, const double* tables, const double* inputs, long n,
                   long lanes, double* z, double* u, long* n_fallback, int* failed) {
  const double** arg; double** res; casadi_int* iw; double* w;
  double* states = calloc(2 * lanes * {nstate}, sizeof(double));
  double* nexts = states + lanes * {nstate};
  double* outs = malloc(3 * lanes * sizeof(double));
  double* segments = malloc(lanes * sizeof(double));
  int status = {name}_alloc(&arg, &res, &iw, &w);
  if (!states || !outs || !segments) status = 3;
  for (long l = 0; l < lanes && !status; ++l) {
    n_fallback[l] = 0; failed[l] = 0;
    arg[0] = states + l * {nstate}; arg[1] = params + l * {nparams}; res[0] = segments + l;
    status = {segment}(arg, res, iw, w, 0);
  }
  for (long k = 0; k < n && !status; ++k) {
    const double* in = inputs + {ninputs} * k;
    #pragma omp simd
    for (long l = 0; l < lanes; ++l) {
      long s = (long)segments[l];
      if (!(s >= 0 && s < {nsegments}) || failed[l]) { failed[l] = failed[l] ? failed[l] : 2; s = 0; }
      const double* a[4] = {states + l * {nstate}, in, params + l * {nparams},
                            tables + l * {ntable} + {blocksize} * s};
      double* r[2] = {nexts + l * {nstate}, outs + 3 * l};
      {zoh}(a, r, iw, w, 0);
    }
    for (long l = 0; l < lanes; ++l) {
      double* out = outs + 3 * l;
      if (!failed[l] && out[2] != segments[l]) {  /* a kink was crossed: RK4, this lane alone */
        ++n_fallback[l];
        arg[0] = states + l * {nstate}; arg[1] = in; arg[2] = params + l * {nparams};
        res[0] = nexts + l * {nstate}; res[1] = out;
        {step}(arg, res, iw, w, 0);
        arg[0] = nexts + l * {nstate}; arg[1] = params + l * {nparams}; res[0] = segments + l;
        {segment}(arg, res, iw, w, 0);
      }
      z[l * n + k] = out[0]; u[l * n + k] = out[1];
    }
    double* t = states; states = nexts; nexts = t;
  }
  free(states < nexts ? states : nexts); free(outs); free(segments);
  free(arg); free(res); free(iw); free(w);
  return status;
}
"""

# SX lanes: the lanes Function's state, params and block are lanes x size matrices (CasADi
# is column-major: element i of lane l at i * lanes + l); the caller's params and tables
# are lane-major and gathered here once (params) or when a lane's segment changes (block).
SX_LANES = r"""
int {name}_rollout(const double* params, const double* tables, const double* inputs, long n,
                   long lanes, double* z, double* u, long* n_fallback, int* failed) {
  const double** arg; double** res; casadi_int* iw; double* w;
  enum { L = {lanes} };
  double S[2][{nstate} * L], P[{nparams} * L], B[{blocksize} * L], O[3 * L];
  double one[{nstate}], next[{nstate}], out[2], segments[L];
  double *state = S[0], *after = S[1];
  int status = {name}_alloc(&arg, &res, &iw, &w);
  if (lanes != L) status = 4;
  memset(S, 0, sizeof S);
  for (long l = 0; l < L && !status; ++l) {
    n_fallback[l] = 0; failed[l] = 0;
    for (int i = 0; i < {nparams}; ++i) P[i * L + l] = params[l * {nparams} + i];
    arg[0] = one; arg[1] = params + l * {nparams}; res[0] = segments + l;
    memset(one, 0, sizeof one);
    status = {segment}(arg, res, iw, w, 0);
    long s = (long)segments[l];
    if (!(s >= 0 && s < {nsegments})) { failed[l] = 2; s = 0; }
    for (int i = 0; i < {blocksize}; ++i) B[i * L + l] = tables[l * {ntable} + s * {blocksize} + i];
  }
  for (long k = 0; k < n && !status; ++k) {
    const double* in = inputs + {ninputs} * k;
    arg[0] = state; arg[1] = in; arg[2] = P; arg[3] = B; res[0] = after; res[1] = O;
    if ({lanes_function}(arg, res, iw, w, 0)) { status = 1; break; }
    for (long l = 0; l < L; ++l) {
      if (O[2 * L + l] != segments[l] && !failed[l]) {  /* a kink: RK4, this lane alone */
        ++n_fallback[l];
        for (int i = 0; i < {nstate}; ++i) one[i] = state[i * L + l];
        arg[0] = one; arg[1] = in; arg[2] = params + l * {nparams}; res[0] = next; res[1] = out;
        {step}(arg, res, iw, w, 0);
        for (int i = 0; i < {nstate}; ++i) after[i * L + l] = next[i];
        O[l] = out[0]; O[L + l] = out[1];
        arg[0] = next; arg[1] = params + l * {nparams}; res[0] = segments + l;
        {segment}(arg, res, iw, w, 0);
        long s = (long)segments[l];
        if (!(s >= 0 && s < {nsegments})) { failed[l] = 2; s = 0; }
        for (int i = 0; i < {blocksize}; ++i)
          B[i * L + l] = tables[l * {ntable} + s * {blocksize} + i];
      }
      z[l * n + k] = O[l]; u[l * n + k] = O[L + l];
    }
    double* t = state; state = after; after = t;
  }
  free(arg); free(res); free(iw); free(w);
  return status;
}
"""

SIMD_LANES = SX_LANES.replace(
    "if ({lanes_function}(arg, res, iw, w, 0)) { status = 1; break; }",
    "{lanes_function}(state, in, P, B, after, O);")
assert SIMD_LANES != SX_LANES


def lane_kernel(order: int, lanes: int, name: str,
                sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> str:
    """C of ``zoh`` over ``lanes`` lanes in one SIMD loop (:func:`objectives.kernels.zoh_kernel`)."""
    return zoh_kernel(zoh_function(order, sensors), f"{name}_zoh_lanes", lanes)


def lanes_function(order: int, lanes: int,
                   sensors: tuple[Sensor, ...] = MOTOR_ONLY) -> ca.Function:
    """``zoh`` over ``lanes`` lanes: its SX expressions inlined once per lane, lane-minor."""
    zoh = zoh_function(order, sensors)
    S = ca.SX.sym("state", lanes, zoh.size1_in(0))
    I = ca.SX.sym("inputs", zoh.size1_in(1))
    P = ca.SX.sym("params", lanes, zoh.size1_in(2))
    B = ca.SX.sym("block", lanes, zoh.size1_in(3))
    calls = [zoh(S[l, :].T, I, P[l, :].T, B[l, :].T) for l in range(lanes)]
    X = ca.horzcat(*[c[0] for c in calls]).T
    O = ca.horzcat(*[c[1] for c in calls]).T
    return ca.Function(f"{zoh.name()}_lanes{lanes}", [S, I, P, B], [X, O],
                       ["state", "inputs", "params", "block"], ["next_state", "outputs"])


LABELS = {"one": "one run at a time", "loop": "lane loop", "sx": "SX lanes",
          "simd": "SIMD lanes"}
FLAGS = {"-O2": PLAIN, "-O3 native": NATIVE, "-O3 native fma": NATIVE_FMA, "-O3 clones": CLONES}


class Lockstep:
    """A compiled driver of ``lanes`` runs: ``run(params, tables, inputs) -> z, u, fallbacks``.

    ``params`` is lanes x :func:`loop_parameters`, ``tables`` lanes x
    :func:`discretization` (each lane's row contiguous), ``inputs`` n x
    n_inputs, shared by all lanes; ``z`` and ``u`` come back lanes x n.
    ``kind`` is ``"one"`` (today's driver, one run per call, ``lanes`` 1),
    ``"loop"``, ``"sx"`` or ``"simd"`` (see the module docstring).
    """

    def __init__(self, kind: str, order: int, lanes: int, flags: tuple[str, ...],
                 sensors: tuple[Sensor, ...] = MOTOR_ONLY):
        zoh, segment = zoh_function(order, sensors), segment_function(order, sensors)
        step = step_function(order, sensors=sensors)
        functions = [zoh, step, segment]
        values = dict(zoh=zoh.name(), step=step.name(), segment=segment.name(),
                      nstate=zoh.size1_in(0), ninputs=zoh.size1_in(1), nparams=zoh.size1_in(2),
                      blocksize=BLOCK, nsegments=N_SEGMENTS, ntable=DISCRETIZATION_SIZE,
                      lanes=lanes)
        flag_tag = "_".join(f.strip("-").replace("=", "").replace("-", "") for f in flags)
        name = (f"lockstep_{kind}{lanes}_n{order}{loop_tag(sensors)}_{flag_tag}"
                .replace("march", "m"))
        if kind == "sx":
            fn = lanes_function(order, lanes, sensors)
            functions.append(fn)
            values["lanes_function"] = fn.name()
            template = SX_LANES
        elif kind == "simd":
            values["lanes_function"] = f"{name}_zoh_lanes"
            template = lane_kernel(order, lanes, name, sensors) + SIMD_LANES
        elif kind == "one":
            template = fill_template(
                "rollout_exact.c", exact=name, step=step.name(), segment=segment.name(),
                zoh_call=f"if ({zoh.name()}(arg, res, iw, w, 0)) {{ status = 1; break; }}",
                nstate=values["nstate"], ninputs=values["ninputs"], nsegments=N_SEGMENTS,
                blocksize=BLOCK) + ONE_RUN
        else:
            template = LANE_LOOP
        values["name"] = name
        driver = template
        for key, value in values.items():
            driver = driver.replace("{" + key + "}", str(value))
        symbol = f"{name}_one" if kind == "one" else f"{name}_rollout"
        library = compile_library(name, functions, driver, symbols=[symbol], optimize=flags)
        if library is None:
            raise SystemExit("no C compiler: the lockstep bench needs one")
        self.function = getattr(ctypes.CDLL(str(library)), symbol)
        self.function.restype = ctypes.c_int
        self.function.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long] * 2 + [ctypes.c_void_p] * 4
        self.lanes, self.kind = lanes, kind

    def run(self, params: np.ndarray, tables: np.ndarray, inputs: np.ndarray):
        params, tables = np.ascontiguousarray(params), np.ascontiguousarray(tables)
        lanes = params.shape[0]
        if self.kind == "one":
            out = [self._call(params[l:l + 1], tables[l:l + 1], inputs) for l in range(lanes)]
            return (np.vstack([o[0] for o in out]), np.vstack([o[1] for o in out]),
                    np.concatenate([o[2] for o in out]))
        return self._call(params, tables, inputs)

    def _call(self, params, tables, inputs):
        lanes, n = params.shape[0], inputs.shape[0]
        z, u = np.empty((lanes, n)), np.empty((lanes, n))
        fallbacks = np.zeros(lanes, dtype=np.int64)
        failed = np.zeros(lanes, dtype=np.intc)
        status = self.function(params.ctypes.data, tables.ctypes.data, inputs.ctypes.data, n,
                               lanes, z.ctypes.data, u.ctypes.data, fallbacks.ctypes.data,
                               failed.ctypes.data)
        if status or failed.any():
            raise RuntimeError(f"lockstep rollout failed ({status}, {failed})")
        return z, u, fallbacks


def evaluation_runs(controller) -> list[np.ndarray]:
    """The params of an evaluation's 23 runs (Mnom regular, gain x2.5, Td = 2 ms; M1; M2)."""
    nominal = model_sets()["nom"][0].parameter_vector
    runs = [loop_parameters(nominal, controller),
            loop_parameters(nominal, controller, gain=bm.ROBUST_GAIN),
            loop_parameters(nominal, controller, delay_samples=bm.ROBUST_DELAY_SAMPLES)]
    return runs + set_runs(controller)


def set_runs(controller) -> list[np.ndarray]:
    """The params of the 20 runs of M1 and M2."""
    return [loop_parameters(m.parameter_vector, controller)
            for name in ("M1", "M2") for m in model_sets()[name]]


def stacked(runs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    params = np.ascontiguousarray(np.array(runs, dtype=float))
    tables = np.ascontiguousarray(np.array([discretization(p[:N_PARAMETERS]) for p in params]))
    return params, tables


def groups(runs: list, lanes: int) -> list[list]:
    """``runs`` in groups of ``lanes``, the last one filled up from the start (cycled)."""
    count = -(-len(runs) // lanes) * lanes
    padded = [runs[i % len(runs)] for i in range(count)]
    return [padded[first:first + lanes] for first in range(0, count, lanes)]


def paired(today, case, pairs: int) -> tuple[list[float], list[float]]:
    """Seconds of ``today()`` and ``case()`` run back to back ``pairs`` times (order swapped
    every pair), so that each ratio compares two calls under the same load."""
    times: tuple[list[float], list[float]] = ([], [])
    for i in range(pairs):
        for which in ((0, 1) if i % 2 == 0 else (1, 0)):
            start = time.perf_counter()
            (today, case)[which]()
            times[which].append(time.perf_counter() - start)
    return times


_REFERENCE: dict[bytes, tuple] = {}


def reference(today, p: np.ndarray, inputs: np.ndarray):
    """``today.run(p, inputs, count_fallbacks=True)``, computed once per run."""
    key = p.tobytes() + inputs.tobytes()[:64] + str(inputs.shape).encode()
    if key not in _REFERENCE:
        _REFERENCE[key] = today.run(p, inputs, count_fallbacks=True)
    return _REFERENCE[key]


def check(engine: Lockstep, today, runs: list[np.ndarray], inputs: np.ndarray):
    """(bit for bit?, largest |difference|) of ``engine`` against ``today`` on ``runs``."""
    same, largest = True, 0.0
    for group in groups(runs, engine.lanes if engine.kind != "one" else len(runs)):
        params, tables = stacked(group)
        z, u, fallbacks = engine.run(params, tables, inputs)
        for lane, p in enumerate(params):
            z0, u0, f0 = reference(today, p, inputs)
            same &= (np.array_equal(z[lane], z0, equal_nan=True)
                     and np.array_equal(u[lane], u0, equal_nan=True) and fallbacks[lane] == f0)
            with np.errstate(invalid="ignore"):
                finite = np.isfinite(z0) & np.isfinite(z[lane])
                largest = max(largest, float(np.abs(z[lane] - z0)[finite].max(initial=0)),
                              float(np.abs(u[lane] - u0).max()))
    return same, largest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=7)
    parser.add_argument("--lanes", type=int, nargs="+", default=[1, 2, 4, 8, 10])
    parser.add_argument("--repeats", type=int, default=1, help="calls per timed block")
    parser.add_argument("--designs", nargs="+",
                        default=["studies/reference_pid.json",
                                 "results/designs/c2_best/controller.json"])
    parser.add_argument("--variants", nargs="+",
                        default=["one -O3 native", "loop -O3 native", "sx -O3 native",
                                 "simd -O2", "simd -O3 native", "simd -O3 clones",
                                 "simd -O3 native fma"])
    parser.add_argument("--threads", type=int, default=2,
                        help="threads of the last part (0: skip it)")
    args = parser.parse_args()
    print(f"{args.pairs} pairs of {args.repeats} call, each variant back to back with today; medians; "
          "today = objectives.loop.rollout(order).run, one run per call")
    for design in args.designs:
        controller = load(ROOT / design)
        order, sensors = controller.order, loop_of(controller.sensors)
        inputs = np.ascontiguousarray(benchmark_inputs(sensors=sensors))
        today = rollout(order, sensors=sensors)
        print(f"\n{design}: controller order {order}, sensors {', '.join(s.output for s in sensors)}"
              f", {inputs.shape[0]} samples per run")
        # Bit for bit: the evaluation's 23 runs, and two gains at which the loop is unstable.
        runs = evaluation_runs(controller)
        wild = [loop_parameters(model_sets()["M2"][3].parameter_vector, controller, gain=g)
                for g in (8.0, 60.0)]
        for g, p in zip((8.0, 60.0), wild):
            z0, _, f0 = today.run(p, inputs, count_fallbacks=True)
            print(f"  a run of M2 model 4 at gain x{g:g} (saturated, unstable): max |z| "
                  f"{np.nanmax(np.abs(z0)) * 1e3:.3g} mm, {f0} RK4 fallbacks")
        engines = {}
        for lanes in args.lanes:
            for variant in args.variants:
                kind, _, flag = variant.partition(" ")
                if kind == "one" and lanes != args.lanes[0]:
                    continue
                engine = Lockstep(kind, order, 1 if kind == "one" else lanes, FLAGS[flag], sensors)
                same, largest = check(engine, today, runs, inputs)
                same_wild, largest_wild = check(engine, today, wild, inputs)
                engines[lanes, variant] = engine
                print(f"  {lanes:>2} lanes, {LABELS[kind] + ' ' + flag:<28} bit for bit with "
                      f"today: 23 runs {'yes' if same else 'NO'}, 2 unstable "
                      f"{'yes' if same_wild else 'NO'} (max |difference| {largest:.3g}, "
                      f"{largest_wild:.3g})")
        # Speed: the 20 runs of M1 and M2, in groups of `lanes`.
        print(f"  {'speed, runs of M1 and M2':<40}{'ms per run':>11}{'runs/s':>9}{'x today':>9}"
              "   (median of the pairs' ratios)")
        for lanes in args.lanes:
            params, tables = stacked(groups(set_runs(controller), lanes)[0])
            base = lambda p=params: [today.run(x, inputs) for x in p]   # noqa: E731
            for (l, variant), engine in engines.items():
                if l != lanes and engine.kind != "one":
                    continue
                case = lambda e=engine, p=params, t=tables: e.run(p, t, inputs)   # noqa: E731
                t0, t1 = paired(lambda: [base() for _ in range(args.repeats)],
                                lambda: [case() for _ in range(args.repeats)], args.pairs)
                ratios = [a / b for a, b in zip(t0, t1)]
                seconds = statistics.median(t1) / (args.repeats * lanes)
                name = f"{LABELS[engine.kind]} {variant.partition(' ')[2]}"
                print(f"  {lanes:>2} lanes, {name:<30}{seconds * 1e3:>11.3f}{1 / seconds:>9.0f}"
                      f"{statistics.median(ratios):>9.2f}   (today "
                      f"{statistics.median(t0) / (args.repeats * lanes) * 1e3:.3f} ms; pairs "
                      f"{min(ratios):.2f}-{max(ratios):.2f})")
        if args.threads:
            both_cores(engines, today, controller, inputs, args)


def both_cores(engines, today, controller, inputs, args) -> None:
    """The 20 set runs on ``args.threads`` threads: today's runs or lockstep groups."""
    pool = StridedExecutor(args.threads, concurrent.futures.ThreadPoolExecutor(args.threads))
    runs = set_runs(controller)
    cases = {"today": lambda: pool.map(lambda p: today.run(p, inputs), runs)}
    for (lanes, variant), engine in engines.items():
        if engine.kind != "simd" or variant.endswith("fma") or lanes == 1:
            continue
        work = [stacked(g) for g in groups(runs, lanes)]
        cases[f"SIMD lanes {lanes}, {variant.partition(' ')[2]}"] = (
            lambda e=engine, w=work: pool.map(lambda pt: e.run(*pt, inputs), w))
    print(f"  {'20 runs of M1, M2 on ' + str(args.threads) + ' threads':<40}"
          f"{'ms per set':>11}{'runs/s':>9}{'x today':>9}")
    today_call = cases.pop("today")
    for name, case in cases.items():
        t0, t1 = paired(lambda: [today_call() for _ in range(args.repeats)],
                        lambda c=case: [c() for _ in range(args.repeats)], args.pairs)
        ratios = [a / b for a, b in zip(t0, t1)]
        seconds = statistics.median(t1) / args.repeats
        print(f"  {name:<40}{seconds * 1e3:>11.2f}{20 / seconds:>9.0f}"
              f"{statistics.median(ratios):>9.2f}   (today "
              f"{statistics.median(t0) / args.repeats * 1e3:.2f} ms; pairs "
              f"{min(ratios):.2f}-{max(ratios):.2f})")
    pool._executor.shutdown()


if __name__ == "__main__":
    main()
