"""The controller adapter (fmus.controller_base) hands the controller its input ports as arrays of
the documented shapes and layouts, fresh each step, and writes every output of the controller's
result to its port (issue 18: the per-step work is cut once at initialisation)."""
import numpy as np
import pytest

from controllers.interface import (AVOIDANCE_SLACK, DIAGNOSTICS, MAX_HORIZON, MAX_NEIGHBOURS, PLAN_T0, PREVIEW, STATE_SIGNALS,
                                   TORQUES, ControllerOutputs, Status, nb_plan_port, nb_plan_t0_port, nb_ref_port,
                                   nb_state_port, plan_port, std_port)
from controllers.interface import REF_SIGNALS, preview_used, ref_port
from fmus.hold_fmu import HoldTorque


def _slave(n_nb, horizon):
    s = HoldTorque(instance_name="c", resources=None)
    vr = {v.name: k for k, v in s.vars.items()}
    s.enter_initialization_mode()
    s.set_integer([vr["horizon"], vr["n_neighbours"]], [horizon, n_nb])
    s.exit_initialization_mode()
    assert not s._pending and s._failure is None
    assert preview_used(horizon) == PREVIEW  # every preview row is read
    return s, vr


def _get(s, vr, names, shape):
    return np.array(s.get_real([vr[n] for n in names])).reshape(shape)


@pytest.mark.parametrize("n_nb", sorted({0, 1, 2, MAX_NEIGHBOURS}))
def test_inputs_are_the_ports_in_their_shapes_as_fresh_arrays(n_nb):
    s, vr = _slave(n_nb, horizon=MAX_HORIZON)
    rng = np.random.default_rng(n_nb)
    inputs = [vr[v.name] for v in s.vars.values() if v.causality.name == "input" and s._vr_to_index[vr[v.name]] >= 0]
    s.set_real(inputs, rng.normal(size=len(inputs)).tolist())
    assert not s._pending
    n_s = len(STATE_SIGNALS)
    want = {
        "state": _get(s, vr, STATE_SIGNALS, (n_s,)),
        "state_std": _get(s, vr, [std_port(x) for x in STATE_SIGNALS], (n_s,)),
        "ref": _get(s, vr, [ref_port(x, k) for x in REF_SIGNALS for k in range(PREVIEW)], (len(REF_SIGNALS), PREVIEW)).T,
        "nb_state": _get(s, vr, [nb_state_port(j, x) for j in range(n_nb) for x in STATE_SIGNALS], (n_nb, n_s)),
        "nb_ref": _get(s, vr, [nb_ref_port(j, x) for j in range(n_nb) for x in STATE_SIGNALS], (n_nb, n_s)),
        "nb_plan_t0": _get(s, vr, [nb_plan_t0_port(j) for j in range(n_nb)], (n_nb,)),
        "nb_plan": _get(s, vr, [nb_plan_port(j, x, k) for j in range(n_nb) for x in STATE_SIGNALS
                                for k in range(PREVIEW)], (n_nb, n_s, PREVIEW)).transpose(0, 2, 1),
    }
    got = s.inputs(1.25)
    assert got.t == 1.25
    for name, value in want.items():
        array = getattr(got, name)
        assert array.dtype == np.float64 and array.shape == value.shape, name
        assert array.tobytes() == value.tobytes(), name
        # the layout of a gather (then transposed), as the controllers were written and tested against
        assert array.strides == value.strides or not array.size, name
        assert not np.shares_memory(array, s.r), name
    before = {name: getattr(got, name).copy() for name in want}
    s.set_real(inputs, rng.normal(size=len(inputs)).tolist())  # the next step's inputs
    for name in want:
        assert getattr(got, name).tobytes() == before[name].tobytes(), name  # unchanged: a copy


def test_step_writes_every_output_of_the_result():
    s, vr = _slave(2, horizon=MAX_HORIZON)
    rng = np.random.default_rng(5)
    for _ in range(3):
        out = ControllerOutputs(tau=rng.normal(size=2), plan_t0=float(rng.normal()),
                                plan=rng.normal(size=(PREVIEW, len(STATE_SIGNALS))), status=Status.SATURATED,
                                iterations=int(rng.integers(50)), saturated=bool(rng.integers(2)),
                                slack=float(rng.normal()))
        s.ctrl.compute = lambda inputs, out=out: out
        assert s.do_step(0.0, 0.05) is True
        assert s.get_real([vr[n] for n in TORQUES]) == out.tau.tolist()
        assert s.get_real([vr[PLAN_T0], vr[AVOIDANCE_SLACK]]) == [out.plan_t0, out.slack]
        plan = _get(s, vr, [plan_port(x, k) for x in STATE_SIGNALS for k in range(PREVIEW)], (len(STATE_SIGNALS), PREVIEW))
        assert plan.T.tolist() == out.plan.tolist()
        solve_time, status, iterations, saturated = DIAGNOSTICS
        assert s.get_integer([vr[status], vr[iterations]]) == [int(out.status), out.iterations]
        assert s.get_boolean([vr[saturated]]) == [out.saturated]
        assert s.get_real([vr[solve_time]])[0] >= 0.0
    assert not s._pending
