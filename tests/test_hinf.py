"""H-infinity warm starts (objectives/hinf.py, tuner/warm_starts.py, ``tuner hinf``):
the designs stabilize the nominal design model, balanced truncation keeps the
order asked, the fit stays in the space and follows the reduced controller,
and a structure that is not cascaded is one line and exit 2."""

import json

import numpy as np
import pytest

from objectives.constraints import spectral_radius
from objectives.controller import load, state_space_controller
from objectives.hinf import HinfDesign, hinf_controller, hinf_realization, reduce
from objectives.models import NOMINAL
from tuner.cli import EXIT_INPUT_ERROR, main
from tuner.search import _params_in_space
from tuner.study import load_study_file
from tuner.warm_starts import FIT_HZ, fit_structure, frequency_response, response_error

C2_BEST = "studies/c2_best.toml"
#: Where the fit is held to the reduced controller: the whole grid but for
#: 3-8 Hz, where the reduced controller has a pole pair at 4.8 Hz and a zero
#: pair in the right half-plane at 5.7 Hz, which no section can represent
#: (docs/hinf.md).
BAND = (FIT_HZ < 3.0) | (FIT_HZ > 8.0)
#: The RMS of the log-magnitude and phase [rad] errors allowed in BAND (the
#: fit reaches about 0.1, the reference PID about 0.7).
TOLERANCE = 0.25

METHODS = [HinfDesign(), HinfDesign(method="mixed_sensitivity")]


@pytest.fixture(scope="module")
def c2_best():
    return load_study_file(C2_BEST)


@pytest.fixture(scope="module")
def target(c2_best):
    return hinf_realization(c2_best.structure.order)


@pytest.mark.parametrize("design", METHODS, ids=lambda d: d.method)
def test_the_design_stabilizes_the_nominal_design_model(design):
    # The linear nominal loop at the design slope (the ZOH plant and the
    # measurement delay line): closed-loop poles inside the unit disk, for the
    # full-order controller and the reduced one.
    full, gamma = hinf_controller(design)
    assert np.isfinite(gamma) and gamma > 0
    for order in (full.nstates, 9):
        A, B, C, D = hinf_realization(order, design)
        controller = state_space_controller(A, B, C, D, "hinf")
        assert spectral_radius(NOMINAL.parameters, controller, "mid") < 1


@pytest.mark.parametrize("order", [3, 6, 9])
def test_balanced_truncation_keeps_the_order_asked(order):
    full, _ = hinf_controller()
    assert full.nstates > 9
    assert reduce(full, order).nstates == order
    assert hinf_realization(order)[0].shape == (order, order)


def test_an_unknown_method_is_a_value_error():
    with pytest.raises(ValueError, match="unknown method"):
        hinf_controller(HinfDesign(method="magic"))


def band_rms(response, target_response):
    error = response_error(response, target_response).reshape(2, -1)[:, BAND]
    return float(np.sqrt(np.mean(np.square(error))))


def test_the_fit_lies_in_the_space_and_follows_the_reduced_controller(c2_best, target):
    structure, space = c2_best.structure, c2_best.space
    fit = fit_structure(structure, space, target)
    for name, distribution in structure.distributions(space).items():
        assert distribution.low <= fit.params[name] <= distribution.high, name
    wanted = frequency_response(*target)
    A, B, C, D = fit.controller.realization()
    assert band_rms(frequency_response(A, B, C, float(np.ravel(D)[0])), wanted) < TOLERANCE
    # The tolerance is not loose: the reference PID misses it.
    pid = load("studies/reference_pid.json")
    A, B, C, D = pid.realization()
    assert band_rms(frequency_response(A, B, C, float(np.ravel(D)[0])), wanted) > 2 * TOLERANCE


def test_the_command_writes_a_warm_start_of_the_study(c2_best, tmp_path, capsys):
    out = tmp_path / "hinf.json"
    assert main(["hinf", C2_BEST, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "V_C2 " in printed and "feasible: " in printed
    controller = load(out)
    assert json.loads(out.read_text())["provenance"]["structure"] == c2_best.structure.name
    # Listed in the study's enqueue, it is a point of the structure in the
    # space, so CMA-ES can start there (tuner.search.warm_start).
    params, why = _params_in_space(c2_best, controller)
    assert params is not None, why
    assert set(params) == set(c2_best.structure.distributions(c2_best.space))
    # A provenance that does not give the file's matrices gives no parameters.
    spec = json.loads(out.read_text())
    spec["D"] *= 1.01
    tampered = tmp_path / "tampered.json"
    tampered.write_text(json.dumps(spec))
    params, why = _params_in_space(c2_best, load(tampered))
    assert params is None and "not a point of the structure" in why


def test_a_structure_that_is_not_cascaded_is_one_line_and_exit_2(tmp_path, capsys):
    out = tmp_path / "hinf.json"
    assert main(["hinf", "studies/lqg.toml", "--out", str(out)]) == EXIT_INPUT_ERROR
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "studies/lqg.toml" in err and "'lqg' is not a cascaded" in err
    assert not out.exists()
