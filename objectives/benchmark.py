"""The benchmark's numbers, in one place.

Everything here is data from the paper (Moberg, Öhr and Gunnarsson) or from its
reconstruction in ``BENCHMARK.md``; the rest of the package reads it from here.
Times are in samples wherever the definition allows it, so no code compares
floating-point times.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from types import MappingProxyType

# --- Plant (paper Table III) -------------------------------------------------

#: Physical parameter names, in the column order of ``data/model_sets.csv``.
PARAMETER_NAMES: tuple[str, ...] = (
    "Jm", "Ja1", "Ja2", "Ja3",          # inertias [kg m^2]
    "k1_high", "k1_low", "k1_pos",      # gear: slopes [Nm/rad], kink [rad]
    "k2", "k3",                         # arm springs [Nm/rad]
    "d1", "d2", "d3",                   # dampers [Nm s/rad]
    "fm", "fa1", "fa2", "fa3",          # viscous frictions [Nm s/rad]
    "n",                                # gear ratio [-]
    "l1", "l2", "l3",                   # mass-to-tool distances [m]
)

#: The plant file ``plants/benchmark.toml`` holds the numbers (read here with
#: tomllib alone, so this module stays the first to import).
_PLANT = tomllib.loads(resources.files("objectives").joinpath("plants/benchmark.toml").read_text("utf-8"))

NOMINAL_PARAMETERS = MappingProxyType({k: float(_PLANT["parameters"][k]) for k in PARAMETER_NAMES})

#: Default width [rad] of the softplus-smoothed gear used for gradients only.
SMOOTH_GEAR_WIDTH = 2e-3

# --- Loop (paper §V-F) --------------------------------------------------------

SAMPLE_TIME = 5e-4            # Ts [s]
N_SAMPLES = 54_000            # 27 s
TORQUE_LIMIT = float(_PLANT["torque_limit"])   # motor torque saturation [Nm]: 20
DELAY_SAMPLES = int(_PLANT["delay_samples"])   # Td = 0.5 ms: 1
ROBUST_DELAY_SAMPLES = 4      # Td = 2 ms for the delay check
ROBUST_GAIN = 2.5             # loop-gain factor for the gain check
#: RK4 substeps per sample (the accuracy floor of BENCHMARK.md §2).
RK4_SUBSTEPS = 2

# --- Disturbances and noise (reconstructed, BENCHMARK.md §3) ----------------
# Each box is (amplitude [Nm], first sample, end sample) over [first, end).

TOOL_BOXES: tuple[tuple[float, int, int], ...] = (
    (10.0, 2000, 26000),      # tool step, 1 s .. 13 s
    (10.0, 14000, 14090),     # tool pulse at 7 s, gear loaded
)
MOTOR_BOXES: tuple[tuple[float, int, int], ...] = (
    (-7.0, 8000, 32000),      # motor step, 4 s .. 16 s
    (10.0, 20000, 20050),     # motor pulse at 10 s
)
#: Static loads: the boxes that u_static holds (T_RMS), steps only.
STATIC_TOOL_BOX = TOOL_BOXES[0]
STATIC_MOTOR_BOX = MOTOR_BOXES[0]

CHIRP_AMPLITUDE = 2.0         # [Nm]
CHIRP_F0 = 1.0                # [Hz]
CHIRP_F1 = 30.0               # [Hz]
CHIRP_SAMPLES = 5000          # T = 2.5 s
TOOL_CHIRP_START = 38500      # 19.25 s
MOTOR_CHIRP_START = 44500     # 22.25 s

NOISE_STD = 3e-4              # measurement noise [rad]
NOISE_SEED = 2008
#: The tool-acceleration sensor of the variant (BENCHMARK.md §9).
TOOL_ACCELERATION_NOISE_STD = 0.05   # [m/s^2]
TOOL_ACCELERATION_NOISE_SEED = 2009

# --- Measures (BENCHMARK.md §4) -----------------------------------------------

WINDOW_STARTS: tuple[int, ...] = tuple(2000 + 6000 * i for i in range(8))
WINDOW_SAMPLES = 6000         # 3 s
SETTLING_WINDOWS = 4          # Ts1..Ts4 use W1..W4
FINAL_VALUE_SAMPLES = 400     # last 0.2 s of a window
SETTLING_BAND_MM = MappingProxyType({"nom": 0.1, "M1": 0.1, "M2": 0.3})
NOISE_WINDOW = (1000, 2000)   # T_NOISE, 0.5 s .. 1.0 s
LIMIT_CYCLE_WINDOW = (52000, 54000)   # 26 s .. 27 s

MEASURE_NAMES: tuple[str, ...] = (
    "e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8",
    "Ts1", "Ts2", "Ts3", "Ts4",
    "T_NOISE", "T_MAX", "T_RMS",
)
MEASURE_UNITS = MappingProxyType(
    {**{f"e{i}": "mm" for i in range(1, 9)},
     **{f"Ts{i}": "s" for i in range(1, 5)},
     "T_NOISE": "Nm", "T_MAX": "Nm", "T_RMS": "Nm"}
)

# --- Cost (paper eq. 16-19; weights reconstructed, BENCHMARK.md §5) ----------

#: gamma * alpha_i, in MEASURE_NAMES order.
WEIGHTS: tuple[float, ...] = (1.25,) * 8 + (3.5,) * 4 + (1.25, 1.25, 1.5)
BETA_NOM = 0.6
BETA_1 = 1.0
BETA_2 = 0.3

# --- Objectives: the costs a study may minimize --------------------------------

#: The costs, in the order they are printed: Mnom's ``V_nom``, M1's ``V1``,
#: M2's ``V2``, the total ``V = BETA_NOM V_nom + V_C2`` and C2's share
#: ``V_C2 = BETA_1 V1 + BETA_2 V2``. Each is also a trial attribute of that name.
V_NOM, V1, V2, V, V_C2 = COSTS = ("V_nom", "V1", "V2", "V", "V_C2")
#: The model sets whose measures enter each cost.
OBJECTIVE_SETS = MappingProxyType({V_NOM: ("nom",), V1: ("M1",), V2: ("M2",), V_C2: ("M1", "M2"),
                                   V: ("nom", "M1", "M2")})
#: The costs a study of each role may minimize; the first is its default.
ROLE_COSTS = MappingProxyType({"C1": (V_NOM,), "C2": (V_C2, V, V_NOM, V1, V2)})
#: A study's objective names per role: a cost, or a measure name (its worst
#: value over the role's scored runs).
OBJECTIVES = MappingProxyType({role: costs + MEASURE_NAMES for role, costs in ROLE_COSTS.items()})
DEFAULT_OBJECTIVE = MappingProxyType({role: costs[0] for role, costs in ROLE_COSTS.items()})

#: The reference PID of the test vector (BENCHMARK.md, reference_pid.json), in
#: the controller-file form; ``studies/reference_pid.json`` is this (tested).
REFERENCE_PID = MappingProxyType({"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37, "Tf": 0.0042})

# --- Constraints (paper §V-F, BENCHMARK.md §6) -------------------------------

SETTLING_LIMIT_S = MappingProxyType({"nom": 3.0, "M1": 3.0, "M2": 4.0})
T_NOISE_LIMIT = 5.0           # [Nm]
Z_BOUND = 0.1                 # a run with |z| >= this [m] has diverged
LIMIT_CYCLE_LIMIT_UM = 10.0   # [um] peak to peak
SPECTRAL_RADIUS_LIMIT = 1.0
