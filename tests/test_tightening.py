"""Constraint tightening: every controller keeps its wheel-speed limit on the state minus
``margin_sigmas`` standard deviations of the state's estimate (controllers/interface.py).

With exact states (standard deviations 0, no estimator) the margin changes nothing, bit for
bit, whatever ``margin_sigmas``; with an uncertain estimate every controller keeps the wheel
speeds within the tightened limit, and reaches it (the limit binds); torques keep their exact
limit.  (The NMPC's two implementations under a per-sample limit: tests/test_nmpc_codegen.py.)
"""
import numpy as np
import pytest

from controllers import registry
from controllers.interface import MIN_LIMIT_FRACTION, tightened_wheel_speed_limit
from controller_cases import P, TS, circle_reference
from controller_cases import controller_inputs as inputs
from wmr import robot


def test_the_tightened_limit():
    assert tightened_wheel_speed_limit(12.0, np.zeros(5), 3.0) == 12.0
    assert tightened_wheel_speed_limit(12.0, [1.0, 1.0, 1.0, 0.1, 0.2], 3.0) == pytest.approx(11.4)
    assert tightened_wheel_speed_limit(12.0, [0.0, 0.0, 0.0, -0.5, 0.1], 2.0) == pytest.approx(11.8)
    assert tightened_wheel_speed_limit(12.0, [0.0, 0.0, 0.0, 5.0, 5.0], 3.0) == MIN_LIMIT_FRACTION * 12.0


def _controller(kind: str, margin: float, delay: int):
    entry = registry.get(kind)
    return entry.factory(P, TS, entry.settings(), horizon=10, formation_cost=False, delay_steps=delay,
                         margin_sigmas=margin)


def _closed_loop(ctrl, std, delay: int, steps: int = 60):
    """From rest 2 m behind a fast circle: the wheel speeds at every sample and the outputs."""
    ref_fn = lambda t: circle_reference(t, 0.55, 4.0)  # noqa: E731
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([-2.0, 0.5, 0.3, 0.0, 0.0])
    x[3:5] = 0.0
    applied, speeds, outs = np.zeros(2), [], []
    for k in range(steps):
        inp = inputs(k * TS, x, ref_fn)
        inp.state_std = np.asarray(std, float)
        out = ctrl.compute(inp)
        outs.append(out)
        if delay == 0:
            applied = out.tau
        x = robot.step(x, applied, TS, P)
        applied = out.tau
        speeds.append(np.max(np.abs(x[3:5])))
    return np.array(speeds), outs


@pytest.mark.parametrize("kind", registry.kind_names())
def test_without_uncertainty_the_margin_changes_nothing(kind):
    a, outs_a = _closed_loop(_controller(kind, 0.0, 1), np.zeros(5), 1, steps=30)
    b, outs_b = _closed_loop(_controller(kind, 3.0, 1), np.zeros(5), 1, steps=30)
    assert np.array_equal(a, b)
    for oa, ob in zip(outs_a, outs_b):
        assert np.array_equal(oa.tau, ob.tau) and np.array_equal(oa.plan, ob.plan) and oa.status == ob.status


@pytest.mark.parametrize("kind", registry.kind_names())
def test_an_uncertain_estimate_tightens_the_wheel_speed_limit(kind):
    """Standard deviation 0.3 rad/s, margin 3: the limit is 11.1 rad/s; the wheels reach it
    (within 0.2 rad/s) and never pass it; the torques stay within their exact limit."""
    std = np.array([0.01, 0.01, 0.01, 0.3, 0.3])
    limit = tightened_wheel_speed_limit(P.max_wheel_speed, std, 3.0)
    speeds, outs = _closed_loop(_controller(kind, 3.0, 0), std, 0)
    assert limit == pytest.approx(11.1)
    assert speeds.max() <= limit * (1.0 + 1e-6), speeds.max()
    assert speeds.max() > limit - 0.2, speeds.max()
    assert max(np.max(np.abs(o.tau)) for o in outs) <= P.max_torque
    free, _ = _closed_loop(_controller(kind, 0.0, 0), std, 0)
    assert free.max() > limit + 0.5  # without the margin the same loop goes faster
