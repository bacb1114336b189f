"""Robot FMU: one differential-drive robot, eq. 34 (see docs/design.md).

A thin adapter on :func:`wmr.robot.step`: the wheel torques applied over a
communication step are the commanded plus the disturbance torques, held
constant and not clipped (the controllers respect the limits).  The true state
and a noisy measurement of it (seeded Gaussian noise, drawn once per
communication point) are outputs.

Hidden state (FMU get/set state): the true state vector and the noise
generator's bit-generator state; the rest derives from the parameters.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from fmus.base import FormationSlave, buffer_slice
from wmr import codegen, robot
from wmr.params import RobotParams, parameter_names

#: the robot parameters the plant needs (the limits belong to the controllers)
PHYSICAL = parameter_names(limits=False)

#: the generated step bundled into the FMU's resources (fmus/build.py): the RK4 sub-steps of
#: the default communication step; a step of another sub-step count runs the float path
PLANT_SPEC = codegen.PlantSpec(robot.substeps_for(FormationSlave.default_experiment.step_size))

#: scheduled disturbance windows per robot (parameters); more can come through the dist_* inputs
MAX_DISTURBANCES = 4

#: (state name, unit, description) in the order of wmr.robot.STATE_NAMES
_STATE = (
    ("x", "m", "x position of the centre of mass [m]"),
    ("y", "m", "y position of the centre of mass [m]"),
    ("phi", "rad", "heading [rad]"),
    ("wR", "rad/s", "right wheel speed [rad/s]"),
    ("wL", "rad/s", "left wheel speed [rad/s]"),
)

#: (parameter name, unit, description) of the measurement noise standard deviations
_NOISE = (
    ("position_std", "m", "Standard deviation of the x and y measurement noise [m]"),
    ("heading_std", "rad", "Standard deviation of the heading measurement noise [rad]"),
    ("wheel_speed_std", "rad/s", "Standard deviation of the wheel-speed measurement noise [rad/s]"),
)


class Robot(FormationSlave):
    """Differential-drive robot with torque inputs and true and measured state outputs."""

    description = "Differential-drive wheeled mobile robot, dynamics of eq. 34 (RK4, torques held)"

    #: largest communication step [s]: 24 000 RK4 sub-steps of 2.5 ms, about 0.1 s of computing
    #: (a huge step would integrate for ever)
    max_step_size = 60.0

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._physical = self.add_robot_parameters(PHYSICAL)
        self._x0 = np.array([self.add_real(f"{n}0", "parameter", u, f"Initial {d}")
                             for n, u, d in _STATE])
        self._std = np.array([self.add_real(n, "parameter", u, d) for n, u, d in _NOISE])
        self.add_integer("noise_seed", "parameter", "Seed of the measurement-noise generator")
        self._tau = np.array([
            self.add_real(f"tau{s}", "input", "N.m", f"Commanded {side} wheel torque [N.m]")
            for s, side in (("R", "right"), ("L", "left"))])
        self._dist = np.array([
            self.add_real(f"dist_tau{s}", "input", "N.m",
                          f"Disturbance torque added to the {side} wheel torque [N.m]")
            for s, side in (("R", "right"), ("L", "left"))])
        self.add_integer("n_disturbances", "parameter",
                         f"Number of scheduled disturbance windows in use (0..{MAX_DISTURBANCES})")
        self._sched = [self.add_real_array(f"dist_{n}", MAX_DISTURBANCES, "parameter", u, d)
                       for n, u, d in (("start", "s", "Start time of each scheduled disturbance window [s]"),
                                       ("stop", "s", "Stop time of each scheduled disturbance window [s]"),
                                       ("amp_tauR", "N.m", "Right-wheel torque added during each window [N.m]"),
                                       ("amp_tauL", "N.m", "Left-wheel torque added during each window [N.m]"))]
        self._true = np.array([self.add_real(n, "output", u, f"True {d}") for n, u, d in _STATE])
        self._v = self.add_real("v", "output", "m/s",
                                "True linear speed of the wheel-axle midpoint [m/s]")
        self._omega = self.add_real("omega", "output", "rad/s", "True yaw rate [rad/s]")
        self._meas = np.array([self.add_real(f"{n}_meas", "output", u, f"Measured {d}")
                               for n, u, d in _STATE])
        #: the true-state, (v, omega) and measured outputs, each a block of the buffer (declared
        #: in a row above): ``self.r[block]`` is a view, which the generated step writes into
        self._true_out, self._vel_out, self._meas_out = (
            buffer_slice(i) for i in (self._true, [self._v, self._omega], self._meas))
        #: the torque inputs: commanded then disturbance (right, left)
        self._torques = np.concatenate([self._tau, self._dist])
        self.params: RobotParams | None = None
        #: the true state (this array throughout: the generated step reads it)
        self.x = np.zeros(robot.NX)
        self.rng: np.random.Generator | None = None
        self._meas_std = np.zeros(robot.NX)
        self._windows: list[tuple[float, float, float, float]] = []
        self._model = None
        self._noisy = False
        #: the generated step (:data:`PLANT_SPEC`) from the resources, or None: the float path
        self._plant = None
        #: why there is no generated step ("" with one)
        self.plant_note = "not loaded yet"
        self._plant_par = np.zeros(len(robot.MODEL_PARAMETERS) + 1)
        self._plant_u = np.zeros(robot.NU)
        self._bound_to = None  # the variable buffer the generated step writes its outputs into
        self._substeps = (None, 0)  # (communication step, its RK4 sub-steps) of the last step

    def setup(self) -> None:
        """Robot parameters, initial state, noise generator and initial outputs."""
        self.params = self.robot_params(self._physical)
        std = self.r[self._std]
        if (std < 0).any():
            raise ValueError(f"noise standard deviations must be >= 0, got {std.tolist()}")
        self._meas_std = std[[0, 0, 1, 2, 2]]
        self.rng = np.random.default_rng(self.iv["noise_seed"])
        self.x[:] = self.r[self._x0]
        k = int(self.iv["n_disturbances"])
        if not 0 <= k <= MAX_DISTURBANCES:
            raise ValueError(f"n_disturbances must be 0..{MAX_DISTURBANCES}, got {k}")
        start, stop, amp_r, amp_l = (self.r[sl][:k].copy() for sl in self._sched)
        if (stop < start).any():
            raise ValueError("every disturbance window needs stop >= start")
        #: (start, stop, tauR, tauL) per window, floats (the step reads them every step)
        self._windows = list(zip(start.tolist(), stop.tolist(), amp_r.tolist(), amp_l.tolist()))
        self._model = robot.scalar_model(self.params)
        if self._plant is None and self.resources is not None:
            self._plant, self.plant_note = codegen.load_plant(PLANT_SPEC, Path(self.resources))
        self._plant_par[:] = robot.model_parameters(self.params) + (0.0,)
        self._noisy = bool(self._meas_std.any())
        if self._plant is not None:
            call = self._plant.call
            call.bind("x", self.x)
            call.bind("u", self._plant_u)
            call.bind("par", self._plant_par)
        self._write_state_outputs()
        self._write_measurement()

    def get_hidden_state(self) -> dict:
        """True state and the noise generator's state (a new dict)."""
        return {"x": self.x.tolist(), "rng": self.rng.bit_generator.state}

    def set_hidden_state(self, state: dict) -> None:
        x = np.array(state["x"], dtype=float)
        if x.shape != (robot.NX,):
            raise ValueError(f"x: expected {robot.NX} values, got shape {x.shape}")
        rng = np.random.default_rng()
        rng.bit_generator.state = copy.deepcopy(state["rng"])  # checks it; keeps nothing of it
        self.x[:] = x
        self.rng = rng

    def step(self, t: float, h: float) -> None:
        """Integrate eq. 34 over [t, t + h] with the input torques held (:func:`wmr.robot.step`'s
        float path for one robot, on the torques as floats), or with the generated step, which
        reads :attr:`x` and writes the true-state and (v, omega) outputs itself."""
        tr, tl, dr, dl = self.r[self._torques].tolist()
        sr, sl = self.scheduled_disturbance(t) if self._windows else (0.0, 0.0)
        ur, ul = tr + dr + sr, tl + dl + sl
        if self._substeps[0] != h:
            self._substeps = (h, robot.substeps_for(h))
        n = self._substeps[1]
        if self._plant is not None and n == PLANT_SPEC.substeps:  # generated C (equal to 1e-12)
            u, par = self._plant_u, self._plant_par
            u[0], u[1], par[-1] = ur, ul, h
            if self._bound_to is not self.r:  # its outputs straight into theirs
                self._plant.call.bind_output("x", self.r[self._true_out])
                self._plant.call.bind_output("vel", self.r[self._vel_out])
                self._bound_to = self.r
            self._plant.call()  # the new state and (v, omega) into the outputs, from self.x
            self.x[:] = self.r[self._true_out]
        else:
            self.x[:] = self._model.step(tuple(self.x.tolist()), ur, ul, h, n)
            self._write_state_outputs()
        self._write_measurement()

    def scheduled_disturbance(self, t: float) -> tuple[float, float]:
        """Sum of the scheduled disturbance torques active over the step starting at ``t`` [N.m]
        (right, left).  A window [start, stop) is active for the steps whose start time lies in it."""
        active = [(ar, al) for start, stop, ar, al in self._windows if start <= t + 1e-9 < stop]
        if not active:
            return 0.0, 0.0
        sr, sl = active[0]
        for ar, al in active[1:]:
            sr, sl = sr + ar, sl + al
        return sr, sl

    def _write_state_outputs(self) -> None:
        """True state and body velocity."""
        self.r[self._true_out] = self.x
        self.r[self._vel_out] = robot.body_velocity(self.x, self.params)

    def _write_measurement(self) -> None:
        """One fresh noisy measurement of the true state."""
        if self._noisy:
            self.r[self._meas_out] = self.x + self.rng.normal(0.0, self._meas_std)
        else:
            self.r[self._meas_out] = self.x
