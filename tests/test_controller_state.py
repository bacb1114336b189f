"""Controller algorithms' hidden state: ``get_state() -> dict`` / ``set_state(dict)``.

A state taken at some sample, serialised to JSON and restored (into the same
controller later, or into a fresh one with the same parameters) gives
bit-identical outputs from there on; ``set_state`` neither mutates nor keeps
the dict, and refuses a malformed one without changing the controller.
"""
import copy
import json

import numpy as np
import pytest

from controllers.feedback_linearization import FeedbackLinearization
from controllers.interface import PREVIEW, ControllerInputs
from controllers.laguerre_mpc import LaguerreMPC
from controllers.linear_mpc import LinearMPC
from controllers.nmpc import NMPCTuning, NonlinearMPC
from wmr import robot
from wmr.params import RobotParams

P = RobotParams()
TS = 0.05


def reference(t, v=0.3, rho=1.5, th0=0.3):
    """Reference rows (len(t), 7): the centre of mass on a circle."""
    t = np.asarray(t, float)
    w = v / rho
    th = th0 + w * t
    wr, wl = robot.wheel_speeds(v, w, P)
    tr, tl = robot.torques_for(v, w, 0.0, 0.0, P)
    d = P.com_offset
    one = np.ones_like(t)
    return np.stack([rho * np.sin(th) + d * np.cos(th), -rho * np.cos(th) + d * np.sin(th), th,
                     wr * one, wl * one, tr * one, tl * one], axis=1)


def inputs(t, x):
    """Own state and reference, and two neighbours (one with a plan, one without)."""
    ref = reference(t + TS * np.arange(PREVIEW))
    nb_ref = np.stack([ref[0, :5] + [0.3, -0.2, 0, 0, 0], ref[0, :5] + [-0.2, 0.3, 0, 0, 0]])
    nb_state = nb_ref + 0.02 * np.array([np.sin(3 * t), np.cos(2 * t), 0.1, 0.5, -0.5])
    nb_plan = np.zeros((2, PREVIEW, 5))
    nb_plan[0] = 0.01 * np.sin(t + np.arange(PREVIEW))[:, None]
    return ControllerInputs(t=t, state=x, ref=ref, nb_state=nb_state, nb_ref=nb_ref,
                            nb_plan_t0=np.array([t, -1.0]), nb_plan=nb_plan)


def outputs(out):
    return (out.tau.tolist(), float(out.plan_t0), out.plan.tolist(), int(out.status),
            int(out.iterations), bool(out.saturated))


def run(ctrl, x, k0, k1):
    """Closed loop over samples k0..k1-1 (Jacobi delay, a torque disturbance from sample 8 on)."""
    outs, u = [], ctrl.u_prev.copy()
    for k in range(k0, k1):
        t = k * TS
        out = ctrl.compute(inputs(t, x))
        outs.append(outputs(out))
        dist = np.array([0.05, -0.05]) if k >= 8 else np.zeros(2)
        x = robot.step(x, u + dist, TS, P)
        u = out.tau
    return outs, x


FACTORIES = {
    "fl": lambda d: FeedbackLinearization(P, TS, delay_steps=d),
    "mpc": lambda d: LinearMPC(P, TS, delay_steps=d),
    "laguerre": lambda d: LaguerreMPC(P, TS, delay_steps=d),
    "nmpc": lambda d: NonlinearMPC(P, TS, NMPCTuning(), delay_steps=d),
    "nmpc-converge": lambda d: NonlinearMPC(P, TS, NMPCTuning(sqp_converge=True), delay_steps=d),
}


@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("name", list(FACTORIES))
def test_restored_state_reproduces_the_outputs_bit_for_bit(name, delay):
    make = FACTORIES[name]
    ctrl = make(delay)
    x0 = reference(np.array([0.0]))[0, :5] + [0.1, -0.05, 0.1, 0.0, 0.0]
    _, x1 = run(ctrl, x0, 0, 12)
    state = ctrl.get_state()
    text = json.dumps(state)
    if name in ("mpc", "laguerre"):  # OSQP's adapted rho is part of the state (NMPC's DAQP keeps none)
        assert '"rho"' in text
    first, _ = run(ctrl, x1, 12, 30)
    # restore into the same controller, from the JSON text
    ctrl.set_state(json.loads(text))
    again, _ = run(ctrl, x1, 12, 30)
    assert again == first
    # restore into a fresh controller (its OSQP solver does not exist yet)
    fresh = make(delay)
    kept = copy.deepcopy(state)
    fresh.set_state(state)
    assert state == kept  # not mutated
    other, _ = run(fresh, x1, 12, 30)
    assert other == first
    assert json.dumps(state) == text  # nor aliased: the fresh controller's steps did not change it


@pytest.mark.parametrize("name", ["mpc"])
def test_state_carries_an_adapted_rho(name):
    """The saved rho is the solver's current one (adaptive rho changes it while solving)."""
    ctrl = FACTORIES[name](1)
    far = np.array([-0.5, 0.4, 1.2, 0.0, 0.0])  # far off the reference: long, hard solves
    rhos = set()
    x = far
    for k in range(40):
        out = ctrl.compute(inputs(k * TS, x))
        x = robot.step(x, out.tau, TS, P)
        rhos.add(ctrl.get_state()["qp"]["rho"])
    assert len(rhos) > 1


def test_malformed_state_is_refused_and_changes_nothing():
    ctrl = LinearMPC(P, TS)
    x = reference(np.array([0.0]))[0, :5]
    run(ctrl, x, 0, 3)
    before = json.dumps(ctrl.get_state())
    bad = ctrl.get_state()
    bad["u_plan"] = [[0.0, 0.0]]  # wrong shape
    with pytest.raises(ValueError, match="u_plan"):
        ctrl.set_state(bad)
    with pytest.raises(ValueError, match="not a NonlinearMPC state"):
        NonlinearMPC(P, TS).set_state(ctrl.get_state())
    with pytest.raises(ValueError, match="not a LaguerreMPC state"):
        LaguerreMPC(P, TS).set_state(ctrl.get_state())
    bad = ctrl.get_state()
    bad["qp"]["rho"] = -1.0
    with pytest.raises(ValueError, match="rho"):
        ctrl.set_state(bad)
    assert json.dumps(ctrl.get_state()) == before
