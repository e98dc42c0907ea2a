"""The ``lqg`` structure: an LQG controller of the nominal plant, realized as an
order-10 ``ss`` controller; stable loops at its design point, a finite V, and
bad spaces as one line."""

import math

import numpy as np
import pytest

from objectives import lqg
from objectives.constraints import spectral_radii, spectral_radius
from objectives.controller import Provenance, from_dict
from objectives.evaluate import Evaluator
from objectives.models import NOMINAL
from tuner.spaces import SpaceError, get_structure

#: A feasible point found by studies/lqg.toml (V_C2 about 96.7, docs/lqg.md).
GOOD = {"tool_weight": 0.2252, "velocity_weight": 0.0245, "motor_noise": 0.01926,
        "tool_noise": 2.659, "drift_noise": 0.101}
#: A point whose controller is stable (V_C2 about 122, feasible). Not every LQG
#: controller is: GOOD's has a pair at |z| = 1.004, the default middle's at 1.0002
#: (their closed loops are stable).
STABLE = {"tool_weight": 0.0179, "velocity_weight": 0.1728, "motor_noise": 0.0222,
          "tool_noise": 0.5052, "drift_noise": 0.0096}


def middle(space):
    structure = get_structure("lqg")
    return {key: math.sqrt(space[key][0] * space[key][1]) for key in structure.PARAMETERS}


def test_controller_has_the_augmented_order_and_an_integrator():
    structure = get_structure("lqg")
    space = structure.validate_space({})
    assert structure.controller(middle(space), space).order == 10
    controller = structure.controller(STABLE, space)
    assert structure.order == lqg.ORDER == 10 == controller.order
    assert controller.structure == "ss"
    poles = np.linalg.eigvals(controller.A)
    # Stable as a discrete system, but for the disturbance estimate's integrator
    # at z = 1 (integral action); no pole outside the unit disk.
    assert np.max(np.abs(poles)) <= 1 + 1e-9
    assert np.min(np.abs(poles - 1)) < 1e-6
    assert np.sum(np.abs(poles) > 1 - 1e-9) == 1
    # The integrator: the gain from e to u grows as 1/f toward DC.
    A, B, C, D = controller.A, controller.B, controller.C, controller.D

    def gain(hz):
        z = np.exp(1j * 2 * np.pi * hz * 5e-4)
        return abs(C @ np.linalg.solve(z * np.eye(10) - A, B) + D)

    assert gain(1e-4) / gain(1e-3) == pytest.approx(10, rel=0.01)


@pytest.mark.parametrize("slope", ["low", "mid", "high"])
def test_nominal_loop_is_stable_at_the_design_slope(slope):
    structure = get_structure("lqg")
    space = structure.validate_space({"slope": slope})
    controller = structure.controller(middle(space), space)
    assert spectral_radius(NOMINAL.parameters, controller, slope) < 1


def test_default_middle_is_stable_at_every_slope():
    structure = get_structure("lqg")
    space = structure.validate_space({})
    radii = spectral_radii(NOMINAL.parameters, structure.controller(middle(space), space))
    assert max(radii.values()) < 1, radii


def test_evaluation_of_a_good_point_is_finite_and_feasible():
    controller = get_structure("lqg").controller(GOOD)
    evaluation = Evaluator().evaluate(controller)
    assert evaluation.V_C2 is not None and math.isfinite(evaluation.V_C2)
    assert evaluation.feasible, [str(v) for v in evaluation.violations]
    assert 90 < evaluation.V_C2 < 100


def test_controller_file_round_trip_and_params_of():
    structure = get_structure("lqg")
    space = structure.validate_space({})
    controller = structure.controller(GOOD, space)
    spec = {**controller.to_dict(),
            "provenance": Provenance("lqg", GOOD, space).to_dict()}
    loaded = from_dict(spec)
    np.testing.assert_array_equal(loaded.A, controller.A)
    assert structure.params_of(loaded, space) == GOOD
    # Not an LQG of this space, or not an LQG at all: no parameters.
    assert structure.params_of(loaded, {"slope": "high"}) is None
    assert structure.params_of(from_dict({"type": "pid", "Kp": 22.9, "Ki": 97.7, "Kd": 2.37,
                                          "Tf": 0.0042}), space) is None


def test_distributions_are_log_uniform_in_the_space():
    distributions = get_structure("lqg").distributions({"drift_noise": [1e-3, 0.1]})
    assert list(distributions) == list(get_structure("lqg").PARAMETERS)
    assert all(d.log for d in distributions.values())
    assert (distributions["drift_noise"].low, distributions["drift_noise"].high) == (1e-3, 0.1)


@pytest.mark.parametrize("space, field, fragment", [
    ({"tool_weight": [0.0, 1.0]}, "tool_weight", "log scale"),
    ({"motor_noise": [10.0, 1.0]}, "motor_noise", "inverted"),
    ({"drift_noise": 0.1}, "drift_noise", "range [low, high]"),
    ({"slope": "medium"}, "slope", '"low" or "mid" or "high"'),
    ({"input_weight": [1.0, 2.0]}, "input_weight", "unknown key"),
])
def test_bad_space_is_one_line(space, field, fragment):
    with pytest.raises(SpaceError) as info:
        get_structure("lqg").validate_space(space)
    assert info.value.field == field
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_bad_parameters_are_one_line():
    structure = get_structure("lqg")
    with pytest.raises(SpaceError, match="missing parameter 'drift_noise'") as info:
        structure.controller({k: v for k, v in GOOD.items() if k != "drift_noise"})
    assert "\n" not in str(info.value)
    with pytest.raises(SpaceError, match="'tool_noise' of structure 'lqg' must be > 0"):
        structure.controller({**GOOD, "tool_noise": -1.0})
