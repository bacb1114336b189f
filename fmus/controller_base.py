"""The one controller interface as an FMU base class (see controllers/interface.py).

Every controller FMU derives from :class:`ControllerSlave`, which registers the
shared ports and parameters; a concrete FMU only adds its own tuning
parameters and returns its algorithm from :meth:`ControllerSlave.make_controller`.
The algorithm is any object with ``compute(ControllerInputs) -> ControllerOutputs``
and, for FMU get/set state, ``get_state() -> dict`` / ``set_state(dict)`` covering
all its hidden state (the adapter itself holds none beyond its variables).
"""
from __future__ import annotations

import time
from abc import abstractmethod

import numpy as np

from controllers.interface import (MAX_HORIZON, MAX_NEIGHBOURS, NO_PLAN, PREVIEW, REF_SIGNALS,
                                   REF_UNITS, STATE_SIGNALS, STATE_UNITS, ControllerInputs)
from fmus.base import FormationSlave
from wmr.params import RobotParams

_STATE_DESC = ("x position of the centre of mass", "y position of the centre of mass", "heading",
               "right wheel speed", "left wheel speed")


def _block(slave, names, n, causality, units, desc):
    """Register arrays ``name[1..n]`` for each name; return an (len(names), n) index array."""
    rows = []
    for name, unit, d in zip(names, units, desc):
        sl = slave.add_real_array(name, n, causality, unit, f"{d} [{unit}]")
        rows.append(np.arange(sl.start, sl.stop))
    return np.array(rows)


class ControllerSlave(FormationSlave):
    """Shared ports and parameters of every controller FMU."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._robot = self.add_robot_parameters()
        self._ts = self.add_real("step_size", "parameter", "s", "Controller sample time Ts [s]", 0.05)
        self.add_integer("horizon", "parameter", f"Prediction horizon Np (1..{MAX_HORIZON})", start=10)
        self.add_integer("n_neighbours", "parameter",
                         f"Number of neighbour slots in use (0..{MAX_NEIGHBOURS})", start=0)
        self.add_integer("delay_steps", "parameter",
                         "Steps between measurement and application of the command: 1 under "
                         "Jacobi stepping, 0 under Gauss-Seidel", start=1)
        self.add_boolean("formation_cost", "parameter",
                         "Include the formation term (eqs. 56, 70) / formation coupling", start=True)
        # inputs: own state, own reference preview, neighbours
        self._state = np.array([self.add_real(s, "input", u, f"Measured {d} [{u}]")
                                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, _STATE_DESC)])
        self._ref = _block(self, [f"ref_{s}" for s in REF_SIGNALS], PREVIEW, "input", REF_UNITS,
                           [f"Reference {s}, sample k+1 at t + k*step_size" for s in REF_SIGNALS])
        self._nb_state, self._nb_ref, self._nb_t0, self._nb_plan = [], [], [], []
        for j in range(MAX_NEIGHBOURS):
            self._nb_state.append(np.array([
                self.add_real(f"nb{j + 1}_{s}", "input", u, f"Neighbour {j + 1} measured {d} [{u}]")
                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, _STATE_DESC)]))
            self._nb_ref.append(np.array([
                self.add_real(f"nb{j + 1}_ref_{s}", "input", u, f"Neighbour {j + 1} current reference {d} [{u}]")
                for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, _STATE_DESC)]))
            self._nb_t0.append(self.add_real(f"nb{j + 1}_plan_t0", "input", "s",
                                             f"Time of neighbour {j + 1}'s plan sample [1]; negative: no plan [s]",
                                             start=NO_PLAN))
            self._nb_plan.append(_block(
                self, [f"nb{j + 1}_plan_e{s}" for s in STATE_SIGNALS], PREVIEW, "input", STATE_UNITS,
                [f"Neighbour {j + 1} predicted tracking error in {s}" for s in STATE_SIGNALS]))
        self._nb_state, self._nb_ref = np.array(self._nb_state), np.array(self._nb_ref)
        self._nb_t0, self._nb_plan = np.array(self._nb_t0), np.array(self._nb_plan)
        # outputs
        self._tau = np.array([self.add_real(f"tau{s}", "output", "N.m", f"Commanded {d} wheel torque [N.m]",
                                            initial="exact")
                              for s, d in (("R", "right"), ("L", "left"))])
        self._plan_t0 = self.add_real("plan_t0", "output", "s", "Time of plan sample [1] [s]",
                                      start=NO_PLAN, initial="exact")
        self._plan = _block(self, [f"plan_e{s}" for s in STATE_SIGNALS], PREVIEW, "output", STATE_UNITS,
                            [f"Own predicted tracking error in {s}, sample k+1 at plan_t0 + k*step_size"
                             for s in STATE_SIGNALS])
        self._solve_time = self.add_real("solve_time", "output", "s",
                                         "Wall-clock time of the last control computation [s]",
                                         initial="exact")
        self.add_integer("status", "output",
                         "0 ok, 1 saturated, 2 solver failed (fallback), -1 not started", start=-1,
                         initial="exact")
        self.add_integer("iterations", "output", "Solver iterations of the last step", start=0,
                         initial="exact")
        self.add_boolean("saturated", "output", "The last command was clipped to a limit",
                         start=False, initial="exact")
        self.ctrl = None
        self.params: RobotParams | None = None
        self.n_nb = 0

    def add_mpc_weights(self, defaults) -> None:
        """Register the MPCs' shared tuning: ``q[1..5]``, ``p[1..5]``, ``r[1..2]`` and
        ``wheel_speed_constraint``, with defaults from ``defaults`` (any object with those fields)."""
        self._q = self.add_real_array("q", 5, "parameter", "1",
                                      "Tracking weight Q = diag(q) on the error [x, y, phi, wR, wL] (eq. 70) [1]",
                                      defaults.q)
        self._p = self.add_real_array("p", 5, "parameter", "1",
                                      "Formation weight P = diag(p) on e_i - e_j (eq. 70; the paper's L) [1]",
                                      defaults.p)
        self._r = self.add_real_array("r", 2, "parameter", "1",
                                      "Weight R = diag(r) on the torque increments [tauR, tauL] (eq. 70) [1]",
                                      defaults.r)
        self.add_boolean("wheel_speed_constraint", "parameter",
                         "Constrain the predicted wheel speeds to |w| <= max_wheel_speed (eqs. 74, 76)",
                         start=defaults.wheel_speed_constraint)

    def mpc_weights(self) -> dict:
        """Values of the parameters registered by :meth:`add_mpc_weights`: q, p, r as tuples of
        floats and wheel_speed_constraint as a bool."""
        return {"q": tuple(float(v) for v in self.r[self._q]), "p": tuple(float(v) for v in self.r[self._p]),
                "r": tuple(float(v) for v in self.r[self._r]),
                "wheel_speed_constraint": bool(self.iv["wheel_speed_constraint"])}

    @abstractmethod
    def make_controller(self, params: RobotParams, step_size: float, horizon: int,
                        formation_cost: bool, delay_steps: int):
        """Return the controller algorithm built from this FMU's parameters."""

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
        delay = int(self.iv["delay_steps"])
        self.ctrl = self.make_controller(self.params, ts, horizon, bool(self.iv["formation_cost"]), delay)

    def get_hidden_state(self) -> dict:
        return {"controller": self.ctrl.get_state()}

    def set_hidden_state(self, state: dict) -> None:
        self.ctrl.set_state(state["controller"])

    def inputs(self, t: float) -> ControllerInputs:
        """Current input ports as a :class:`ControllerInputs`."""
        m = self.n_nb
        return ControllerInputs(
            t=t,
            state=self.r[self._state],
            ref=self.r[self._ref].T,
            nb_state=self.r[self._nb_state[:m]],
            nb_ref=self.r[self._nb_ref[:m]],
            nb_plan_t0=self.r[self._nb_t0[:m]],
            nb_plan=np.transpose(self.r[self._nb_plan[:m]], (0, 2, 1)),
        )

    def step(self, t: float, h: float) -> None:
        start = time.perf_counter()
        out = self.ctrl.compute(self.inputs(t))
        self.r[self._solve_time] = time.perf_counter() - start
        self.r[self._tau] = out.tau
        self.r[self._plan_t0] = out.plan_t0
        self.r[self._plan] = out.plan.T
        self.iv["status"] = int(out.status)
        self.iv["iterations"] = int(out.iterations)
        self.iv["saturated"] = bool(out.saturated)
