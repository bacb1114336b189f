"""Planning a scenario, and its stop time on the communication-step grid: one rule, used by
``formation run`` and ``system``, the report, the sweep, the bench and the SSP reader.

:func:`plan_scenario` plans once (cached in this process, so that a Planner FMU loaded in
it reuses the plan) and reports every failure as bad input; :func:`steps_for` is the one
step-grid rule for computed times (a time ``t`` takes ``ceil(t / h)`` steps of ``h``, up to
:data:`~orchestrator.scenario.GRID_TOLERANCE`); a stop time the user gives must lie on the
grid (:func:`orchestrator.scenario.grid_problem`, checked with the scenario);
:func:`stop_time_for` gives the stop time of a run: the scenario's, or the planned arrival
plus the settle time, on the grid and at most :data:`~orchestrator.scenario.MAX_STEPS`
steps.  With moving obstacles the arrival is that of the online planner
(:func:`online_arrival`): its rollout against the obstacles' known motion, step by step as the
Planner FMU replans in the co-simulation.
"""
from __future__ import annotations

import math
import re
import warnings

import numpy as np

from controllers.interface import PREVIEW
from wmr import replan
from wmr.path import PlanningError
from wmr.planner import plan_cached

from .scenario import GRID_TOLERANCE, MAX_STEPS, Scenario, ScenarioError

#: with moving obstacles, a run waits for them at most this many times the static plan's arrival, and at
#: least :data:`MIN_WAIT` [s]: the automatic stop time is then the end of that wait
WAIT_FACTOR = 2.0
MIN_WAIT = 60.0


def steps_for(t: float, h: float) -> int:
    """Number of communication steps of ``h`` [s] that reach time ``t`` [s]: ``ceil(t / h)``,
    a ``t`` within :data:`GRID_TOLERANCE` steps above a grid point counting as on it."""
    return math.ceil(t / h - GRID_TOLERANCE)


def plan_scenario(s: Scenario):
    """Plan once (cached in-process, so the Planner FMU reuses it) and return the plan.

    Every failure is bad input (ScenarioError): the plan depends on the scenario
    only.  A goal the virtual centre cannot reach at its top speed within
    :data:`~orchestrator.scenario.MAX_STEPS` steps is refused before planning.
    """
    h = s.simulation.step_size
    distance = math.dist(s.planner.start[:2], s.planner.goal)
    if distance / s.planner.cruise_speed > MAX_STEPS * h:
        raise ScenarioError(s.source, "planner.goal", f"a goal the virtual centre can reach within {MAX_STEPS} steps "
                            f"of {h:g} s at its cruise_speed {s.planner.cruise_speed:g} m/s (it is {distance:.4g} m "
                            "from the start)", s.planner.goal)
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # overflow on extreme values: the result says it
            return plan_cached(*s.planner_arguments())
    except PlanningError as exc:
        raise ScenarioError(s.source, "planner", f"a reachable goal ({_renumbered(str(exc), s)})") from None
    except Exception as exc:  # noqa: BLE001 -- extreme [robot] or [planner] values break the planner
        raise ScenarioError(s.source, "planner", "[robot] and [planner] values the planner can handle (planning "
                            f"failed with {type(exc).__name__}: {exc})") from None


def _renumbered(message: str, s: Scenario) -> str:
    """A planner message's ``obstacles[k]`` (the k-th fixed obstacle, the planner's numbering) as the scenario's."""
    fixed = [k for k, _ in s.fixed_obstacles()]
    return re.sub(r"obstacles\[(\d+)\]", lambda m: f"obstacles[{fixed[int(m.group(1)) - 1] + 1}]", message)


def moving_states(s: Scenario):
    """``at(t) -> wmr.replan.Moving``: every moving obstacle's state at time t [s], as the Obstacle FMUs output it."""
    moving = [o for _, o in s.moving_obstacles()]
    radius = np.array([o.radius for o in moving])

    def at(t: float) -> replan.Moving:
        state = np.array([o.state(t) for o in moving]).reshape(-1, 4)
        return replan.Moving.of(state[:, :2], state[:, 2:], radius)

    return at


def online_planner(s: Scenario, plan=None) -> replan.ReactivePlanner:
    """The online planner the Planner FMU runs for ``s`` (commit: the preview of PREVIEW samples)."""
    plan = plan_scenario(s) if plan is None else plan
    cfg, centers, radii, _, _ = s.planner_arguments()
    return replan.ReactivePlanner(plan, cfg, centers, radii, (PREVIEW - 1) * s.simulation.step_size)


def online_arrival(s: Scenario, plan=None) -> float:
    """When the virtual centre reaches the goal among the moving obstacles [s]: :func:`wmr.replan.rollout` of the
    online planner against their motion, at most ``WAIT_FACTOR`` static arrivals (and :data:`MIN_WAIT`) later than
    the static plan (then that time: the run ends waiting)."""
    plan = plan_scenario(s) if plan is None else plan
    limit = plan.arrival_time + max(WAIT_FACTOR * plan.arrival_time, MIN_WAIT)
    arrival = replan.rollout(online_planner(s, plan), moving_states(s), s.simulation.step_size, limit)
    return min(arrival, limit)


def stop_time_for(s: Scenario, plan=None) -> float:
    """The scenario's stop time, or the arrival time plus the settle time, on the step grid [s].

    Parameters
    ----------
    s : Scenario
    plan : Plan, optional
        The scenario's plan (:func:`plan_scenario`); planned here when the stop time is
        automatic and no plan is given.  Unused when ``simulation.stop_time`` is set.

    Raises
    ------
    ScenarioError
        Key ``simulation.stop_time`` when the automatic stop time is more than
        :data:`~orchestrator.scenario.MAX_STEPS` steps; the errors of :func:`plan_scenario`.
    """
    h = s.simulation.step_size
    if s.simulation.stop_time is not None:
        return steps_for(s.simulation.stop_time, h) * h
    plan = plan_scenario(s) if plan is None else plan
    arrival = online_arrival(s, plan) if s.moving_obstacles() else plan.arrival_time
    t = arrival + s.simulation.settle_time
    steps = steps_for(t, h)
    if steps > MAX_STEPS:
        raise ScenarioError(s.source, "simulation.stop_time", f"a run of at most {MAX_STEPS} steps: the automatic stop "
                            f"time (arrival {arrival:g} s + settle_time {s.simulation.settle_time:g} s) "
                            f"is {steps} steps of {h:g} s; set stop_time")
    return steps * h
