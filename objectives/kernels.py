"""The loop's zero-order-hold sample as a plain C kernel, from CasADi's own code.

CasADi generates ``zoh_function`` (:mod:`objectives.loop`) as C that reads
its arguments through pointer tables with a null check per element and calls
its own ``fmin``/``fmax``. :func:`zoh_kernel` keeps that generated body as it
is and only re-addresses it: element ``j`` of argument ``i`` becomes
``a{i}_[j * L + l]`` of lane ``l`` (the inputs, shared by all lanes, stay
``[j]``), results likewise, the null checks go (the driver passes every
argument), and ``fmin``/``fmax`` become CasADi's pre-C99 form ``x<y ? x : y``
(the same value here: the second arguments are the finite torque limits). A
compiler turns the result into straight-line, vectorizable code: measured
about twice as fast per run with one lane (``bench/lockstep.py``,
``docs/speed.md``). No dynamics are written here; any other form of the
generated code raises :class:`KernelError`, and the caller falls back to the
generated function.

Built with :data:`KERNEL_FLAGS` the kernel gives CasADi's function's values
bit for bit: no contraction into FMA, and ``-fno-trapping-math`` only lets
the compiler if-convert the comparisons (no value changes).
"""

from __future__ import annotations

import os
import platform
import re
import tempfile
from pathlib import Path

import casadi as ca

__all__ = ["KERNEL_FLAGS", "KernelError", "zoh_kernel"]

#: Optimization flags of a library holding a kernel (values as CasADi's, bit for bit).
KERNEL_FLAGS = ("-O3", "-fopenmp-simd", "-ffp-contract=off", "-fno-trapping-math")


class KernelError(RuntimeError):
    """CasADi's generated code is not of the form :func:`zoh_kernel` re-addresses."""


def zoh_kernel(zoh: ca.Function, name: str, lanes: int = 1, shared: tuple[int, ...] = (1,)) -> str:
    """C source of ``static void name(a0_, .., r0_, ..)``: ``zoh`` over ``lanes`` lanes.

    Arguments and results are lane-minor arrays (element ``j`` of lane ``l``
    at ``j * lanes + l``) except the inputs numbered in ``shared``, which all
    lanes read at ``[j]``. On x86-64 the kernel is built for x86-64-v3 (AVX2)
    and for the baseline (``target_clones``), the loader choosing the clone
    for the CPU it runs on, so a cached library runs on any x86-64 machine.
    """
    with tempfile.TemporaryDirectory() as tmp:
        generator = ca.CodeGenerator("kernel.c", {"with_header": False})
        generator.add(zoh)
        generator.generate(tmp + os.sep)
        code = Path(tmp, "kernel.c").read_text()
    found = re.search(r"static int casadi_f0\(const casadi_real\*\* arg, casadi_real\*\* res, "
                      r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n(.*?)\n  return 0;\n\}",
                      code, re.S)
    if found is None:
        raise KernelError(f"no single body in CasADi's code for {zoh.name()}")
    body = re.sub(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0",
                  lambda m: (f"a{m[1]}_[{m[2]}]" if int(m[1]) in shared
                             else f"a{m[1]}_[{m[2]} * L + l]"), found.group(1))
    body = re.sub(r"if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=",
                  lambda m: f"r{m[1]}_[{m[2]} * L + l]=", body)
    body = body.replace("casadi_fmin(", "kernel_fmin(").replace("casadi_fmax(", "kernel_fmax(")
    if re.search(r"\b(arg|res|w|iw)\[|casadi_\w+\(", body):
        raise KernelError(f"unexpected CasADi code in {zoh.name()}: cannot be re-addressed")
    arguments = ", ".join([f"const double* restrict a{i}_" for i in range(zoh.n_in())]
                          + [f"double* restrict r{i}_" for i in range(zoh.n_out())])
    clones = platform.machine() in ("x86_64", "AMD64")
    return ("static inline double kernel_fmin(double x, double y) { return x<y ? x : y; }\n"
            "static inline double kernel_fmax(double x, double y) { return x>y ? x : y; }\n"
            + ('__attribute__((target_clones("arch=x86-64-v3", "default")))\n' if clones else "")
            + f"static void {name}({arguments}) {{\n  enum {{ L = {lanes} }};\n"
            f"  #pragma omp simd\n  for (long l = 0; l < L; ++l) {{\n{body}\n  }}\n}}\n")
