"""The one controller interface as an FMU base class (see controllers/interface.py).

Every controller FMU derives from :class:`ControllerSlave`, which registers the
shared ports and parameters (names from the helpers of :mod:`controllers.interface`)
and the kind's tuning parameters from the fields of its settings dataclass (unit and
description in their metadata, :mod:`controllers.settings`).  A concrete FMU names its
registered kind (``kind = "fl"``, :mod:`controllers.registry`), whose factory builds the
algorithm: any object with ``compute(ControllerInputs) -> ControllerOutputs`` and, for FMU
get/set state, ``get_state() -> dict`` / ``set_state(dict)`` covering all its hidden state
(the adapter itself holds none beyond its variables).  An FMU of no registered kind gives
``settings`` and ``factory`` itself.

A controller samples once per communication step: ``fmi2DoStep`` with a step size other
than its ``step_size`` parameter (up to :data:`fmus.sampling.STEP_RTOL`) is refused (fmi2Discard, logged).
"""
from __future__ import annotations

import time

import numpy as np

from controllers import registry
from controllers.interface import (AVOIDANCE_SLACK, DIAGNOSTICS, FIXED_OBSTACLE_FIELDS, MAX_HORIZON,
                                   MAX_MOVING, MAX_NEIGHBOURS, MAX_OBSTACLES, NO_PLAN, OBSTACLE_SIGNALS, PLAN_T0,
                                   PREVIEW, REF_SIGNALS, REF_UNITS, STATE_SIGNALS, STATE_UNITS, TORQUES,
                                   ControllerInputs, moving_port, nb_plan_array, nb_plan_t0_port, nb_ref_port,
                                   nb_state_port, obstacle_array, plan_array, preview_used, ref_array, std_port)
from controllers.settings import DESCRIPTION, UNIT
from fmus.base import FormationSlave, buffer_slice
from fmus.sampling import STATE_DESCRIPTIONS, add_settings, refuse_other_step, settings_values
from wmr.params import RobotParams

_SIDES = ("right", "left")


def _block(slave, names, n, causality, units, desc):
    """Register arrays ``name[1..n]`` for each name; return an (len(names), n) index array."""
    rows = []
    for name, unit, d in zip(names, units, desc):
        sl = slave.add_real_array(name, n, causality, unit, f"{d} [{unit}]")
        rows.append(np.arange(sl.start, sl.stop))
    return np.array(rows)


class ControllerSlave(FormationSlave):
    """Shared ports and parameters of every controller FMU, and its kind's tuning parameters."""

    #: the registered controller kind this FMU runs (controllers.registry)
    kind: str | None = None
    #: settings dataclass and factory of an FMU of no registered kind
    settings: type | None = None
    factory = None

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._robot = self.add_robot_parameters()
        self._ts = self.add_real("step_size", "parameter", "s", "Controller sample time Ts [s]", 0.05)
        self.add_integer("horizon", "parameter", f"Prediction horizon Np (1..{MAX_HORIZON})", start=10)
        self.add_integer("n_neighbours", "parameter",
                         f"Number of neighbour slots in use (0..{MAX_NEIGHBOURS})", start=0)
        self.add_integer("n_obstacles", "parameter",
                         f"Number of fixed obstacles the avoidance keeps clear of (0..{MAX_OBSTACLES})", start=0)
        self._fixed = np.array([
            np.arange(sl.start, sl.stop) for sl in (
                self.add_real_array(obstacle_array(c), MAX_OBSTACLES, "parameter", "m",
                                    f"Fixed obstacle {d} (avoidance) [m]") for c, d in FIXED_OBSTACLE_FIELDS)])
        self.add_integer("n_moving", "parameter",
                         f"Number of moving-obstacle inputs in use (0..{MAX_MOVING})", start=0)
        self.add_integer("delay_steps", "parameter",
                         "Steps between measurement and application of the command: 1 under "
                         "Jacobi stepping, 0 under Gauss-Seidel", start=1)
        self.add_boolean("formation_cost", "parameter",
                         "Include the formation term (eqs. 56, 70) / formation coupling", start=True)
        margin = registry.common_setting("margin_sigmas")
        self._margin = self.add_real(margin.name, "parameter", margin.metadata[UNIT],
                                     f"{margin.metadata[DESCRIPTION]} (inputs *_std) [{margin.metadata[UNIT]}]",
                                     margin.default)
        entry = registry.get(self.kind) if self.kind is not None else None
        self._settings_cls = entry.settings if entry is not None else type(self).settings
        self._factory = entry.factory if entry is not None else type(self).factory
        self._tuning = self.add_settings(self._settings_cls)
        # inputs: own state, own reference preview, neighbours
        self._state = np.array([self.add_real(s, "input", u, f"Measured (or estimated) {d} [{u}]")
                                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._state_std = np.array([
            self.add_real(std_port(s), "input", u, f"Standard deviation of the estimated {d}; 0 (unconnected): "
                                                   f"exact [{u}]")
            for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._ref = _block(self, [ref_array(s) for s in REF_SIGNALS], PREVIEW, "input", REF_UNITS,
                           [f"Reference {s}, sample k+1 at t + k*step_size" for s in REF_SIGNALS])
        self._nb_state, self._nb_ref, self._nb_t0, self._nb_plan = [], [], [], []
        for j in range(MAX_NEIGHBOURS):
            self._nb_state.append(np.array([
                self.add_real(nb_state_port(j, s), "input", u, f"Neighbour {j + 1} measured {d} [{u}]")
                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)]))
            self._nb_ref.append(np.array([
                self.add_real(nb_ref_port(j, s), "input", u, f"Neighbour {j + 1} current reference {d} [{u}]")
                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)]))
            self._nb_t0.append(self.add_real(nb_plan_t0_port(j), "input", "s",
                                             f"Time of neighbour {j + 1}'s plan sample [1]; negative: no plan [s]",
                                             start=NO_PLAN))
            self._nb_plan.append(_block(
                self, [nb_plan_array(j, s) for s in STATE_SIGNALS], PREVIEW, "input", STATE_UNITS,
                [f"Neighbour {j + 1} predicted tracking error in {s}" for s in STATE_SIGNALS]))
        self._moving = np.array([[self.add_real(moving_port(j, s), "input", u, f"Moving obstacle {j + 1}'s {d} "
                                                                               f"(its Obstacle FMU's output) [{u}]")
                                  for s, u, d in OBSTACLE_SIGNALS] for j in range(MAX_MOVING)])
        self._nb_state, self._nb_ref = np.array(self._nb_state), np.array(self._nb_ref)
        self._nb_t0, self._nb_plan = np.array(self._nb_t0), np.array(self._nb_plan)
        # outputs
        self._tau = np.array([self.add_real(name, "output", "N.m", f"Commanded {d} wheel torque [N.m]",
                                            initial="exact")
                              for name, d in zip(TORQUES, _SIDES)])
        self._plan_t0 = self.add_real(PLAN_T0, "output", "s", "Time of plan sample [1] [s]",
                                      start=NO_PLAN, initial="exact")
        self._plan = _block(self, [plan_array(s) for s in STATE_SIGNALS], PREVIEW, "output", STATE_UNITS,
                            [f"Own predicted tracking error in {s}, sample k+1 at plan_t0 + k*step_size"
                             for s in STATE_SIGNALS])
        solve_time, status, iterations, saturated = DIAGNOSTICS
        self._solve_time = self.add_real(solve_time, "output", "s",
                                         "Wall-clock time of the last control computation [s]",
                                         initial="exact")
        self.add_integer(status, "output",
                         "0 ok, 1 saturated, 2 solver failed (fallback), -1 not started", start=-1,
                         initial="exact")
        self.add_integer(iterations, "output", "Solver iterations of the last step", start=0,
                         initial="exact")
        self.add_boolean(saturated, "output", "The last command was clipped to a limit",
                         start=False, initial="exact")
        self._slack = self.add_real(AVOIDANCE_SLACK, "output", "m",
                                    "Largest slack of the avoidance constraints in the last step; > 0: a "
                                    "clearance was predicted to be violated [m]", initial="exact")
        self.ctrl = None
        self.params: RobotParams | None = None
        self.n_nb = 0
        self.n_obs = self.n_moving = 0
        self._fixed_states = None  #: the fixed obstacles' states (:meth:`obstacles`)

    def add_settings(self, cls) -> dict[str, tuple[str, object]]:
        """Register one parameter per field of the settings dataclass ``cls``
        (:func:`fmus.sampling.add_settings`)."""
        return add_settings(self, cls)

    def settings_values(self):
        """The settings dataclass built from the current values of its parameters."""
        return settings_values(self, self._settings_cls, self._tuning)

    def make_controller(self, params: RobotParams, step_size: float, horizon: int,
                        formation_cost: bool, delay_steps: int):
        """Return the controller algorithm built from this FMU's parameters (the kind's factory)."""
        settings = self.settings_values()
        if hasattr(settings, "check_horizon"):
            settings.check_horizon(horizon)
        return self._factory(params, step_size, settings, horizon=horizon, formation_cost=formation_cost,
                             delay_steps=delay_steps, margin_sigmas=float(self.r[self._margin]),
                             resources=self.resources)

    def setup(self) -> None:
        self.params = self.robot_params(self._robot)
        ts = float(self.r[self._ts])
        if not ts > 0:
            raise ValueError(f"step_size must be > 0, got {ts}")
        horizon = int(self.iv["horizon"])
        if not 1 <= horizon <= MAX_HORIZON:
            raise ValueError(f"horizon must be 1..{MAX_HORIZON}, got {horizon}")
        self.n_nb = int(self.iv["n_neighbours"])
        if not 0 <= self.n_nb <= MAX_NEIGHBOURS:
            raise ValueError(f"n_neighbours must be 0..{MAX_NEIGHBOURS}, got {self.n_nb}")
        self.n_obs = int(self.iv["n_obstacles"])
        self._fixed_states = None
        if not 0 <= self.n_obs <= MAX_OBSTACLES:
            raise ValueError(f"n_obstacles must be 0..{MAX_OBSTACLES}, got {self.n_obs}")
        self.n_moving = int(self.iv["n_moving"])
        if not 0 <= self.n_moving <= MAX_MOVING:
            raise ValueError(f"n_moving must be 0..{MAX_MOVING}, got {self.n_moving}")
        delay = int(self.iv["delay_steps"])
        # preview rows beyond those the controller reads are read as the last of them
        rows = np.minimum(np.arange(PREVIEW), preview_used(horizon) - 1)
        self._ref_read = np.ascontiguousarray(self._ref[:, rows])  # (C order gathers faster)
        self._nb_plan_read = np.ascontiguousarray(self._nb_plan[:, :, rows])
        # the slots in use, cut once (n_neighbours is fixed after initialisation)
        m = self.n_nb
        self._nb_in = (self._nb_state[:m].copy(), self._nb_ref[:m].copy(), self._nb_t0[:m].copy(),
                       np.ascontiguousarray(self._nb_plan_read[:m]))
        # the outputs as views of the buffer (final once registration is over), written in place
        self._tau_out = self.r[buffer_slice(self._tau)].reshape(self._tau.shape)
        self._plan_out = self.r[buffer_slice(self._plan)].reshape(self._plan.shape)
        self.ctrl = self.make_controller(self.params, ts, horizon, bool(self.iv["formation_cost"]), delay)

    def refuse_step(self, t: float, h: float) -> str | None:
        """A step other than the sampling time ``step_size`` (up to :data:`fmus.sampling.STEP_RTOL`) is refused."""
        return refuse_other_step(t, h, float(self.r[self._ts]), "controller")

    def get_hidden_state(self) -> dict:
        return {"controller": self.ctrl.get_state()}

    def set_hidden_state(self, state: dict) -> None:
        self.ctrl.set_state(state["controller"])

    def inputs(self, t: float) -> ControllerInputs:
        """Current input ports as a :class:`ControllerInputs`."""
        r = self.r
        nb_state, nb_ref, nb_t0, nb_plan = self._nb_in
        return ControllerInputs(
            t=t,
            state=r[self._state],
            ref=r[self._ref_read].T,
            nb_state=r[nb_state],
            nb_ref=r[nb_ref],
            nb_plan_t0=r[nb_t0],
            nb_plan=r[nb_plan].transpose(0, 2, 1),
            state_std=r[self._state_std],
            obstacles=self.obstacles(),
        )

    def obstacles(self) -> np.ndarray:
        """Every obstacle's state (K, 5) now: the fixed ones (zero velocity), then the moving inputs
        (read-only; without moving obstacles the same array every step, built at initialisation)."""
        if self._fixed_states is None:  # the fixed obstacles are parameters: fixed after initialisation
            out = np.zeros((self.n_obs, len(OBSTACLE_SIGNALS)))
            out[:, 0], out[:, 1], out[:, 4] = self.r[self._fixed[:, :self.n_obs]]
            out.setflags(write=False)
            self._fixed_states = out
        if not self.n_moving:
            return self._fixed_states
        out = np.concatenate([self._fixed_states, self.r[self._moving[:self.n_moving]]])
        out.setflags(write=False)
        return out

    def step(self, t: float, h: float) -> None:
        start = time.perf_counter()
        out = self.ctrl.compute(self.inputs(t))
        self.r[self._solve_time] = time.perf_counter() - start
        self._tau_out[...] = out.tau
        self.r[self._plan_t0] = out.plan_t0
        self._plan_out[...] = out.plan.T
        _, status, iterations, saturated = DIAGNOSTICS
        self.iv[status] = int(out.status)
        self.iv[iterations] = int(out.iterations)
        self.iv[saturated] = bool(out.saturated)
        self.r[self._slack] = out.slack
