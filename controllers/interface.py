"""The one controller interface shared by every controller FMU.

Every controller FMU (feedback linearisation, linear MPC, Laguerre MPC, NMPC)
has exactly these input and output ports, so that controllers can be swapped
without touching the robot or planner FMUs.  The port names are defined here
once; the FMU adapters, the orchestrator and the tests all use these helpers.

Array ports are FMI scalars named ``name[1]..name[N]`` (FMI 2 has no arrays);
index ``[k+1]`` holds preview sample ``k`` (``k = 0`` is "now").

Inputs
------
- own measured (or estimated) state ``x, y, phi, wR, wL`` [m, m, rad, rad/s, rad/s]
  and the standard deviations of its estimate ``x_std .. wL_std`` (:func:`std_port`;
  unconnected, 0, without an estimator: the state is taken as exact);
- own reference and preview ``ref_<s>[k+1]`` for ``s`` in :data:`REF_SIGNALS`
  and ``k = 0..PREVIEW-1``, sampled every ``step_size`` seconds from now;
- for each neighbour slot ``j = 1..MAX_NEIGHBOURS``:
  measured state ``nb<j>_<s>`` (5 states), current reference
  ``nb<j>_ref_<s>`` (5 states) and the neighbour's latest published plan of
  predicted tracking errors ``nb<j>_plan_e<s>[k+1]`` with its time stamp
  ``nb<j>_plan_t0`` [s] (time of sample ``[1]``);
- for each moving obstacle ``j = 1..MAX_MOVING``: its state ``moving<j>_<s>`` for ``s`` in
  :data:`wmr.obstacles.STATE_SIGNALS` (centre, velocity, radius: the Obstacle FMU's outputs,
  the Planner's input names); the controller predicts it at constant velocity.

Outputs
-------
``tauR, tauL`` [N.m]; the controller's own plan (``plan_t0``,
``plan_e<s>[k+1]``: predicted tracking error, state minus reference);
diagnostics ``solve_time`` [s], ``iterations``, ``status`` (see
:class:`Status`), ``saturated``, and the avoidance's ``avoidance_slack`` [m] (the largest
softening of a clearance constraint in the last step, > 0: a violation predicted).

Parameters common to all controllers: robot parameters, ``step_size`` [s],
``horizon`` (Np), ``n_neighbours``, ``formation_cost`` (Boolean), the fixed obstacles
(``n_obstacles`` and ``obstacle_x[k], obstacle_y[k], obstacle_r[k]`` [m], k up to
MAX_OBSTACLES, as the Planner's), ``n_moving`` (moving-obstacle inputs in use),
``delay_steps`` (0 under Gauss-Seidel stepping, 1 under Jacobi: the torque
computed from the state at t is applied from t + step_size on), ``margin_sigmas``
(the wheel-speed limit is kept on the state minus this many standard deviations of its
estimate, :func:`tightened_wheel_speed_limit`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

# the moving obstacles' inputs are named as the Planner's: moving<j>_<signal> (re-exported)
from wmr.obstacles import MAX_MOVING  # noqa: F401
from wmr.obstacles import STATE_SIGNALS as OBSTACLE_SIGNALS
from wmr.obstacles import planner_port as moving_port  # noqa: F401

#: number of preview samples (k = 0..PREVIEW-1); largest usable horizon is PREVIEW-1
PREVIEW = 21
MAX_HORIZON = PREVIEW - 1
MAX_ROBOTS = 8
MAX_NEIGHBOURS = MAX_ROBOTS - 1
MAX_OBSTACLES = 32
#: value of a ``plan_t0`` port before its controller has published a plan
NO_PLAN = -1.0

STATE_SIGNALS = ("x", "y", "phi", "wR", "wL")
STATE_UNITS = ("m", "m", "rad", "rad/s", "rad/s")
REF_SIGNALS = STATE_SIGNALS + ("tauR", "tauL")
REF_UNITS = STATE_UNITS + ("N.m", "N.m")
#: default of ``margin_sigmas``: the wheel-speed limit is kept this many standard deviations of
#: the wheel-speed estimate inside the limit (docs/choices.md, "Constraint tightening")
DEFAULT_MARGIN_SIGMAS = 3.0
#: the tightened wheel-speed limit is never below this fraction of the limit (an estimator whose
#: uncertainty is that large is not one to drive on; the controllers stay feasible)
MIN_LIMIT_FRACTION = 0.5


class Status(IntEnum):
    """Value of a controller's ``status`` output."""

    OK = 0  #: solved (or control law evaluated) normally
    SATURATED = 1  #: solved, but the command was clipped to the limits
    FALLBACK = 2  #: solver failed; shifted previous plan used, saturated
    NOT_STARTED = -1  #: no step computed yet


def preview_used(horizon: int) -> int:
    """How many leading samples of each preview array input (own reference ``ref_<s>``,
    neighbours' plans ``nb<j>_plan_e<s>``) a controller of prediction horizon ``horizon`` reads:
    rows 0..N + 1.  Own reference: rows 0..N + delay_steps.  A neighbour's plan: rows 1..N + 1,
    since every controller publishes each sample with ``plan_t0 = t + delay_steps * step_size``,
    so a plan is 0 or 1 samples old when read (:func:`nb_plan_rows`: 2..N + 1 when always 1).  The
    controller FMUs read later rows as this last one, and a system connects only the rows read
    (docs/design.md, "Lean transfers")."""
    return min(int(horizon) + 2, PREVIEW)


def nb_plan_rows(horizon: int, min_age: int = 0) -> range:
    """The rows of a neighbour's plan ``nb<j>_plan_e<s>`` a controller of prediction horizon
    ``horizon`` reads when every plan it reads is at least ``min_age`` samples old (0 or 1).

    A plan published at ``t_p`` (``plan_t0 = t_p + delay_steps * step_size``) and read at ``t``
    is ``a = (t - t_p) / step_size`` samples old (0 or 1); the predicted state x_k (at
    ``t + (delay_steps + k) * step_size``) uses its row ``a + k``, k = 1..N (the NMPC's and the
    linear MPCs' formation term and avoidance; the other kinds read no plan).  So rows
    ``1 + min_age`` .. N + 1: under Jacobi stepping every plan is one sample old (rows 2..N + 1),
    under Gauss-Seidel 0 or 1 (rows 1..N + 1).  Row 0 is never read; the rows before these keep
    whatever the host left there (docs/design.md, "Lean transfers")."""
    if min_age not in (0, 1):
        raise ValueError(f"min_age must be 0 or 1, got {min_age!r}")
    return range(1 + min_age, preview_used(horizon))


def check_common_arguments(step_size: float, horizon: int, delay_steps: int) -> None:
    """Raise ValueError unless the arguments every controller takes are valid:
    ``step_size > 0`` [s], ``1 <= horizon <= PREVIEW - 1``, ``delay_steps`` 0 or 1."""
    if delay_steps not in (0, 1):
        raise ValueError(f"delay_steps must be 0 or 1, got {delay_steps!r}")
    if not 1 <= horizon <= PREVIEW - 1:
        raise ValueError(f"horizon must be 1..{PREVIEW - 1}, got {horizon!r}")
    if not step_size > 0:
        raise ValueError(f"step_size must be > 0, got {step_size!r}")


#: the torque outputs, [N.m]
TORQUES = ("tauR", "tauL")
#: output: time of the published plan's first sample [s]
PLAN_T0 = "plan_t0"
#: diagnostic outputs: solve_time [s], status (Status), iterations, saturated (Boolean)
DIAGNOSTICS = ("solve_time", "status", "iterations", "saturated")
#: output: the largest slack of the avoidance constraints in the last step [m] (0: none softened)
AVOIDANCE_SLACK = "avoidance_slack"


def tightened_wheel_speed_limit(max_wheel_speed: float, state_std, margin_sigmas: float) -> float:
    """The wheel-speed limit [rad/s] a controller keeps its (estimated) wheel speeds within, so
    that the true ones stay within ``max_wheel_speed``: ``max_wheel_speed - margin_sigmas *
    max(std_wR, std_wL)`` (``state_std`` (5,) the estimate's standard deviations [m, m, rad,
    rad/s, rad/s]; a negative one counts as 0), at least :data:`MIN_LIMIT_FRACTION` of the limit.
    With exact states (``state_std`` 0) it is ``max_wheel_speed`` itself, bit for bit."""
    std = max(float(state_std[3]), float(state_std[4]), 0.0)
    return max(max_wheel_speed - margin_sigmas * std, MIN_LIMIT_FRACTION * max_wheel_speed)


def check_margin(margin_sigmas: float) -> None:
    """Raise ValueError unless ``margin_sigmas`` is a finite number >= 0."""
    if not (isinstance(margin_sigmas, (int, float)) and math.isfinite(margin_sigmas) and margin_sigmas >= 0):
        raise ValueError(f"margin_sigmas must be a finite number >= 0, got {margin_sigmas!r}")


def std_port(signal: str) -> str:
    """Standard deviation of the own state estimate in ``signal``: an estimator's output and a
    controller's input (``wR_std``)."""
    return f"{signal}_std"


def element(array: str, k: int) -> str:
    """FMI scalar of sample ``k`` (0-based) of the array port ``array``: ``array[k+1]``."""
    return f"{array}[{k + 1}]"


def ref_array(signal: str) -> str:
    """Input array: own reference preview of ``signal``."""
    return f"ref_{signal}"


def plan_array(signal: str) -> str:
    """Output array: own predicted tracking error in ``signal``."""
    return f"plan_e{signal}"


def nb_prefix(j: int) -> str:
    """Prefix of the ports of neighbour slot ``j`` (0-based): ``nb<j+1>_``."""
    return f"nb{j + 1}_"


def nb_state_port(j: int, signal: str) -> str:
    return f"{nb_prefix(j)}{signal}"


def nb_ref_port(j: int, signal: str) -> str:
    return f"{nb_prefix(j)}{ref_array(signal)}"


def nb_plan_array(j: int, signal: str) -> str:
    """Input array: neighbour ``j``'s published plan of ``signal``."""
    return f"{nb_prefix(j)}{plan_array(signal)}"


def nb_plan_t0_port(j: int) -> str:
    return f"{nb_prefix(j)}{PLAN_T0}"


#: the fixed obstacles' parameter arrays ``obstacle_<c>[k]``: centre x, centre y, radius [m]
FIXED_OBSTACLE_FIELDS = (("x", "centre x"), ("y", "centre y"), ("r", "radius"))


def obstacle_array(field_name: str) -> str:
    """Parameter array of the fixed obstacles' ``field_name`` (of :data:`FIXED_OBSTACLE_FIELDS`)."""
    return f"obstacle_{field_name}"


def obstacle_parameter(k: int, field_name: str) -> str:
    """Parameter ``obstacle_<field_name>[k+1]`` of fixed obstacle ``k`` (0-based)."""
    return element(obstacle_array(field_name), k)


def ref_port(signal: str, k: int) -> str:
    return element(ref_array(signal), k)


def nb_plan_port(j: int, signal: str, k: int) -> str:
    return element(nb_plan_array(j, signal), k)


def plan_port(signal: str, k: int) -> str:
    return element(plan_array(signal), k)


def planner_ref_array(robot: int, signal: str) -> str:
    """Planner output array carrying robot ``robot``'s (0-based) reference preview of ``signal``."""
    return f"r{robot + 1}_ref_{signal}"


def planner_ref_port(robot: int, signal: str, k: int) -> str:
    """Planner output carrying robot ``robot`` (0-based) reference sample ``k``."""
    return element(planner_ref_array(robot, signal), k)


@dataclass
class ControllerInputs:
    """What a controller sees at one sampling instant (all SI units).

    Attributes
    ----------
    t : float
        Time [s] of the measurement.
    state : (5,) array
        Own measured state.
    ref : (PREVIEW, 7) array
        Own reference, columns :data:`REF_SIGNALS`, row k at ``t + k * step_size``.
    nb_state, nb_ref : (M, 5) arrays
        Neighbours' measured states and current references (M = n_neighbours).
    nb_plan_t0 : (M,) array
        Time of each neighbour plan's first sample [s]; negative: no plan yet
        (FMI values must be finite, so "no plan" is :data:`NO_PLAN`).
    nb_plan : (M, PREVIEW, 5) array
        Neighbours' predicted tracking errors.
    state_std : (5,) array
        Standard deviations of the own state's estimate [m, m, rad, rad/s, rad/s]; zeros
        (the default) for an exact state.
    obstacles : (K, 5) array
        State at ``t`` of every obstacle, the fixed ones (zero velocity) then the moving ones,
        columns :data:`wmr.obstacles.STATE_SIGNALS` (x, y [m], vx, vy [m/s], radius [m]).
    """

    t: float
    state: np.ndarray
    ref: np.ndarray
    nb_state: np.ndarray
    nb_ref: np.ndarray
    nb_plan_t0: np.ndarray
    nb_plan: np.ndarray
    state_std: np.ndarray = field(default_factory=lambda: np.zeros(len(STATE_SIGNALS)))
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, len(OBSTACLE_SIGNALS))))


@dataclass
class ControllerOutputs:
    """What a controller returns from one step."""

    tau: np.ndarray  #: (2,) wheel torques [N.m], within the limits
    plan_t0: float  #: time of the plan's first sample [s]
    plan: np.ndarray  #: (PREVIEW, 5) predicted tracking error
    status: Status = Status.OK
    iterations: int = 0
    saturated: bool = False
    #: largest slack of the avoidance constraints [m]; > 0: a clearance was predicted to be violated
    slack: float = 0.0
    extra: dict = field(default_factory=dict)
