"""The paper's block diagram as a system of FMU instances.

planner -> every controller (own reference and preview, neighbours' current
references); robot i -> controller i (measured state) and -> every other
controller (neighbour state); controller i -> robot i (torques) and -> every
other controller (its plan); every moving obstacle -> the planner (its centre,
velocity and radius, :data:`wmr.obstacles.STATE_SIGNALS`).  Instance names:
``planner``, the robots' names, ``<robot>_controller``, ``obstacle<k>`` for the
moving ``obstacles[k]`` (docs/design.md).  Fixed obstacles stay the planner's
parameters.

With ``[controller] avoidance`` on, every controller also knows every obstacle: the fixed
ones as parameters (:func:`obstacle_parameters`, as the planner's), the moving ones through
inputs connected from their Obstacle FMUs (:func:`obstacle_connections`, the planner's input
names).  With avoidance off the system is the one without these.

With a state estimator (``[estimator] kind = "ekf"``) an ``<robot>_estimator``
stands between robot i and the controllers: robot i -> estimator i (measured
state), controller i -> estimator i (the torques it commands, which robot i
applies), estimator i -> controller i (estimate and its standard deviations) and
-> every other controller (neighbour state).  Without one the controllers'
standard-deviation inputs stay unconnected (0: exact state); the FMUs are the
same files either way.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from controllers import estimation, registry
from controllers.interface import (AVOIDANCE_SLACK, DIAGNOSTICS, PLAN_T0, REF_SIGNALS, STATE_SIGNALS, TORQUES,
                                   moving_port, nb_plan_port, nb_plan_t0_port, nb_ref_port, nb_state_port,
                                   nb_plan_rows, obstacle_parameter, plan_port, planner_ref_port, preview_used, ref_port,
                                   std_port)
from wmr import obstacles
from wmr.params import parameter_names

from ..scenario import Scenario, obstacle_instance
from .master import ComponentSpec, Connection

PLANNER = "planner"
#: the FMU model of a moving obstacle
OBSTACLE_MODEL = "Obstacle"
MAX_SEED_BASE = 2**31 - 1 - 16
#: robot parameters of the plant (the robot FMU) and of the planner and controllers (with the limits)
ROBOT_PARAMETER_NAMES = parameter_names(limits=False)
SHARED_ROBOT_NAMES = parameter_names()


#: the recorded outputs of an estimator: the estimate, its standard deviations, the disturbance's estimate, the NIS
ESTIMATOR_RECORD = (STATE_SIGNALS + tuple(map(std_port, STATE_SIGNALS)) + tuple(f"dist_{t}" for t in TORQUES)
                    + ("nis",))


def controller_parameters(kind: str) -> tuple[str, ...]:
    """The tuning keys a controller FMU of ``kind`` takes as parameters (its settings' fields)."""
    return tuple(f.name for f in registry.get(kind).tuning())


def controller_name(robot: str) -> str:
    return f"{robot}_controller"


def estimator_name(robot: str) -> str:
    return f"{robot}_estimator"


def has_estimator(s: Scenario) -> bool:
    """Whether the scenario puts a state estimator in front of every controller."""
    return s.estimator.kind != estimation.NONE


@dataclass(frozen=True)
class System:
    """Components, connections and the signals to record for one run."""

    components: tuple[ComponentSpec, ...]
    connections: tuple[Connection, ...]
    record: tuple[tuple[str, str], ...]
    order: tuple[str, ...]  #: Gauss-Seidel order: planner, estimators, controllers, robots, obstacles


def _robot_parameters(s: Scenario, names) -> dict:
    return {n: float(getattr(s.robot, n)) for n in names}


def _planner_component(s: Scenario, fmu: Path) -> ComponentSpec:
    pc = s.planner
    par = _robot_parameters(s, SHARED_ROBOT_NAMES)
    par.update(start_x=pc.start[0], start_y=pc.start[1], start_phi=pc.start[2],
               goal_x=pc.goal[0], goal_y=pc.goal[1], preview_step=s.simulation.step_size,
               n_obstacles=len(s.fixed_obstacles()), n_robots=len(s.robots))
    for f in fields(pc):
        if f.name not in ("start", "goal"):
            par[f.name] = float(getattr(pc, f.name))
    for k, (_, ob) in enumerate(s.fixed_obstacles(), start=1):
        par[f"obs_x[{k}]"], par[f"obs_y[{k}]"] = ob.center
        par[f"obs_r[{k}]"] = ob.radius
    for i, rs in enumerate(s.robots, start=1):
        par[f"offset_x[{i}]"], par[f"offset_y[{i}]"] = rs.offset
    return ComponentSpec(PLANNER, fmu, par)


def _robot_component(s: Scenario, index: int, fmu: Path) -> ComponentSpec:
    rs = s.robots[index]
    par = _robot_parameters(s, ROBOT_PARAMETER_NAMES)
    par.update(x0=rs.initial_pose[0], y0=rs.initial_pose[1], phi0=rs.initial_pose[2], wR0=0.0, wL0=0.0,
               position_std=s.noise.position_std, heading_std=s.noise.heading_std,
               wheel_speed_std=s.noise.wheel_speed_std,
               noise_seed=(s.noise.seed % MAX_SEED_BASE) + index)
    windows = [d for d in s.disturbances if d.robot == rs.name]
    par["n_disturbances"] = len(windows)
    for k, d in enumerate(windows, start=1):
        par[f"dist_start[{k}]"], par[f"dist_stop[{k}]"] = d.start, d.stop
        par[f"dist_amp_tauR[{k}]"], par[f"dist_amp_tauL[{k}]"] = d.torque
    return ComponentSpec(rs.name, fmu, par)




def _obstacle_component(k: int, ob: obstacles.Obstacle, fmu: Path) -> ComponentSpec:
    """Moving ``obstacles[k]`` (0-based) as an Obstacle FMU instance."""
    par = {"x0": ob.center[0], "y0": ob.center[1], "radius": ob.radius}
    if ob.velocity is not None:
        par["velocity_x"], par["velocity_y"] = ob.velocity
    if ob.waypoints is not None:
        par.update(n_waypoints=len(ob.waypoints), speed=ob.speed, closed=ob.closed)
        for i, (x, y) in enumerate(ob.waypoints, start=1):
            par[f"waypoint_x[{i}]"], par[f"waypoint_y[{i}]"] = x, y
    return ComponentSpec(obstacle_instance(k), fmu, par)


def avoiding(s: Scenario) -> bool:
    """Whether the scenario's controllers avoid obstacles and neighbours (``[controller] avoidance``; a
    kind whose settings have no such key does not)."""
    return bool(getattr(s.controller.settings_for(s.controller.kind), "avoidance", False))


def n_neighbours(s: Scenario) -> int:
    """Neighbour slots each controller uses: every other robot under the formation term or with
    avoidance on (it keeps clear of each neighbour), none otherwise (no controller reads its
    neighbours then)."""
    return len(s.robots) - 1 if s.controller.formation_cost or avoiding(s) else 0


def obstacle_parameters(s: Scenario) -> dict:
    """A controller's obstacle parameters: the fixed obstacles (``n_obstacles``, centre and radius
    of each, in the order of :meth:`Scenario.fixed_obstacles`) and ``n_moving``, its moving-obstacle
    inputs in use (:func:`obstacle_connections`)."""
    fixed = s.fixed_obstacles()
    par: dict = {"n_obstacles": len(fixed), "n_moving": len(s.moving_obstacles())}
    for k, (_, ob) in enumerate(fixed):
        par[obstacle_parameter(k, "x")], par[obstacle_parameter(k, "y")] = ob.center
        par[obstacle_parameter(k, "r")] = ob.radius
    return par


def obstacle_connections(instance: str, slot: int, controllers) -> list[Connection]:
    """Wire the Obstacle FMU instance ``instance`` (outputs :data:`wmr.obstacles.STATE_SIGNALS`) to the
    moving-obstacle inputs ``slot`` (0-based among the moving ones) of each of the ``controllers``."""
    return [Connection(instance, sig, ctrl, moving_port(slot, sig))
            for ctrl in controllers for sig, _, _ in obstacles.STATE_SIGNALS]


def _controller_component(s: Scenario, index: int, fmu: Path) -> ComponentSpec:
    c = s.controller
    par = _robot_parameters(s, SHARED_ROBOT_NAMES)
    par.update(step_size=s.simulation.step_size, horizon=c.horizon, n_neighbours=n_neighbours(s),
               formation_cost=c.formation_cost, margin_sigmas=c.margin_sigmas, delay_steps=_delay_steps(s))
    settings = c.settings_for(c.kind)
    for name in controller_parameters(c.kind):
        value = getattr(settings, name)
        if isinstance(value, tuple):
            for k, v in enumerate(value, start=1):
                par[f"{name}[{k}]"] = float(v)
        else:
            par[name] = value
    if avoiding(s):
        par.update(obstacle_parameters(s))
    return ComponentSpec(controller_name(s.robots[index].name), fmu, par)


def _delay_steps(s: Scenario) -> int:
    """Steps between measurement and application of a command: 1 under Jacobi stepping, 0 under Gauss-Seidel."""
    return 1 if s.simulation.stepping == "jacobi" else 0


def _estimator_component(s: Scenario, index: int, fmu: Path) -> ComponentSpec:
    rs = s.robots[index]
    par = _robot_parameters(s, ROBOT_PARAMETER_NAMES)
    par.update(step_size=s.simulation.step_size, delay_steps=_delay_steps(s))
    par.update({f"{sig}0": v for sig, v in zip(STATE_SIGNALS, tuple(rs.initial_pose) + (0.0, 0.0))})
    settings = s.estimator.settings()
    par.update({f.name: float(getattr(settings, f.name)) for f in fields(settings)})
    return ComponentSpec(estimator_name(rs.name), fmu, par)


def _state_source(s: Scenario, robot: str) -> tuple[str, str]:
    """The component and the output suffix the controllers read robot ``robot``'s state from:
    its estimator's estimate, or its measurement."""
    return (estimator_name(robot), "") if has_estimator(s) else (robot, "_meas")


def _estimator_connections(s: Scenario, name: str) -> list[Connection]:
    est, ctrl = estimator_name(name), controller_name(name)
    conns = [Connection(name, f"{sig}_meas", est, f"{sig}_meas") for sig in STATE_SIGNALS]
    conns += [Connection(ctrl, tau, est, tau) for tau in TORQUES]
    conns += [Connection(est, std_port(sig), ctrl, std_port(sig)) for sig in STATE_SIGNALS]
    return conns


def _connections(s: Scenario) -> list[Connection]:
    """Every input a controller reads, and nothing else: the used neighbour slots, of each own
    reference preview the samples :func:`controllers.interface.preview_used` names, and of each
    neighbour's plan the rows :func:`controllers.interface.nb_plan_rows` names (under Jacobi
    stepping every plan is one sample old when read, under Gauss-Seidel 0 or 1)."""
    names = [r.name for r in s.robots]
    samples = range(preview_used(s.controller.horizon))
    plan_rows = nb_plan_rows(s.controller.horizon, min_age=1 if s.simulation.stepping == "jacobi" else 0)
    conns: list[Connection] = []
    for i, name in enumerate(names):
        ctrl = controller_name(name)
        src, suffix = _state_source(s, name)
        conns += [Connection(PLANNER, planner_ref_port(i, sig, k), ctrl, ref_port(sig, k))
                  for sig in REF_SIGNALS for k in samples]
        conns += [Connection(src, f"{sig}{suffix}", ctrl, sig) for sig in STATE_SIGNALS]
        conns += [Connection(ctrl, tau, name, tau) for tau in TORQUES]
        if has_estimator(s):
            conns += _estimator_connections(s, name)
        neighbours = [j for j in range(len(names)) if j != i]
        for m, j in enumerate(neighbours[:n_neighbours(s)]):
            other = controller_name(names[j])
            nb_src, nb_suffix = _state_source(s, names[j])
            conns += [Connection(nb_src, f"{sig}{nb_suffix}", ctrl, nb_state_port(m, sig)) for sig in STATE_SIGNALS]
            conns += [Connection(PLANNER, planner_ref_port(j, sig, 0), ctrl, nb_ref_port(m, sig))
                      for sig in STATE_SIGNALS]
            conns.append(Connection(other, PLAN_T0, ctrl, nb_plan_t0_port(m)))
            conns += [Connection(other, plan_port(sig, k), ctrl, nb_plan_port(m, sig, k))
                      for sig in STATE_SIGNALS for k in plan_rows]
    for j, (k, _) in enumerate(s.moving_obstacles()):
        conns += [Connection(obstacle_instance(k), sig, PLANNER, obstacles.planner_port(j, sig))
                  for sig, _, _ in obstacles.STATE_SIGNALS]
        if avoiding(s):
            conns += obstacle_connections(obstacle_instance(k), j, [controller_name(n) for n in names])
    return conns


def _record(s: Scenario) -> list[tuple[str, str]]:
    """What trajectories.csv holds: every trajectory signal of the diagram (preview
    and plan samples beyond the current one are predictions and are not recorded)."""
    rec = [(PLANNER, v) for v in ("vc_x", "vc_y", "vc_phi", "vc_v", "vc_omega")]
    for i, rs in enumerate(s.robots):
        rec += [(PLANNER, planner_ref_port(i, sig, 0)) for sig in REF_SIGNALS]
        rec += [(rs.name, v) for v in STATE_SIGNALS + ("v", "omega")]
        rec += [(rs.name, f"{v}_meas") for v in STATE_SIGNALS]
        ctrl = controller_name(rs.name)
        rec += [(ctrl, v) for v in TORQUES + DIAGNOSTICS]
        if has_estimator(s):
            rec += [(estimator_name(rs.name), v) for v in ESTIMATOR_RECORD]
        if avoiding(s):
            rec.append((ctrl, AVOIDANCE_SLACK))
    rec += [(obstacle_instance(k), v) for k, _ in s.moving_obstacles() for v in ("x", "y")]
    return rec


def build_system(s: Scenario, fmus: dict[str, Path]) -> System:
    """The block diagram of scenario ``s`` from built FMU files ``fmus`` (model name -> path)."""
    kind = s.controller.kind
    model = registry.get(kind).model
    if model not in fmus:
        raise ValueError(f"controller {kind!r} needs the {model} FMU, which is not built")
    moving = s.moving_obstacles()
    if moving and OBSTACLE_MODEL not in fmus:
        raise ValueError(f"moving obstacles need the {OBSTACLE_MODEL} FMU, which is not built")
    components = [_planner_component(s, fmus["Planner"])]
    components += [_robot_component(s, i, fmus["Robot"]) for i in range(len(s.robots))]
    components += [_controller_component(s, i, fmus[model]) for i in range(len(s.robots))]
    estimators: tuple[str, ...] = ()
    if has_estimator(s):
        est_model = estimation.MODELS[s.estimator.kind]
        if est_model not in fmus:
            raise ValueError(f"estimator {s.estimator.kind!r} needs the {est_model} FMU, which is not built")
        components += [_estimator_component(s, i, fmus[est_model]) for i in range(len(s.robots))]
        estimators = tuple(estimator_name(r.name) for r in s.robots)
    components += [_obstacle_component(k, ob, fmus[OBSTACLE_MODEL]) for k, ob in moving]
    # the obstacles step last under Gauss-Seidel: the planner sees their state at the start of each step,
    # as under Jacobi (and as the stop time's rollout assumes, orchestrator.planning.online_arrival)
    order = ((PLANNER,) + estimators + tuple(controller_name(r.name) for r in s.robots)
             + tuple(r.name for r in s.robots) + tuple(obstacle_instance(k) for k, _ in moving))
    return System(tuple(components), tuple(_connections(s)), tuple(_record(s)), order)
