"""Estimator FMU: the extended Kalman filter of one robot's state (controllers/estimation.py)
between the robot's measured outputs and its controller.

A thin adapter on :class:`controllers.estimation.ExtendedKalmanFilter`: inputs the measured
state ``x_meas .. wL_meas`` and the torques ``tauR``, ``tauL`` the robot applies (its
controller's command); outputs the estimate ``x .. wL``, its standard deviations
``x_std .. wL_std`` (:func:`controllers.interface.std_port`), the persistent torque
disturbance's estimate ``dist_tauR``, ``dist_tauL`` with its standard deviations (0 without a
disturbance model) and ``nis``.  Its noise model
is the fields of :class:`controllers.estimation.EKFSettings`; ``x0 .. wL0`` is the prior
mean (covariance: the measurement noise's), ``delay_steps`` the stepping convention (1
Jacobi, 0 Gauss-Seidel, as the controllers').  It samples once per communication step of
``step_size``.

Hidden state (FMU get/set state): the filter's mean, covariance and phase
(:meth:`~controllers.estimation.ExtendedKalmanFilter.get_state`).
"""
from __future__ import annotations

import numpy as np

from controllers.estimation import EKFSettings, ExtendedKalmanFilter
from controllers.interface import STATE_SIGNALS, STATE_UNITS, TORQUES, std_port
from fmus.base import FormationSlave
from fmus.sampling import STATE_DESCRIPTIONS, add_settings, refuse_other_step, settings_values
from wmr.params import parameter_names

#: the robot parameters the filter's model needs (eq. 34; not the limits)
PHYSICAL = parameter_names(limits=False)
_SIDES = ("right", "left")


class Estimator(FormationSlave):
    """Extended Kalman filter of one robot's state on eq. 34, fed the applied torques."""

    description = ("State estimator: extended Kalman filter on eq. 34 (RK4 and its exact Jacobians), fed the "
                   "measured state and the applied torques; estimate, standard deviations and NIS as outputs")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._robot = self.add_robot_parameters(PHYSICAL)
        self._ts = self.add_real("step_size", "parameter", "s", "Sample time Ts of the filter [s]", 0.05)
        self.add_integer("delay_steps", "parameter",
                         "1 (Jacobi stepping): output the estimate of the next communication point, predicted "
                         "with the torque being applied; 0 (Gauss-Seidel, stepping before the controllers): the "
                         "estimate at the measurement's time", start=1)
        self._x0 = np.array([self.add_real(f"{s}0", "parameter", u, f"Prior mean of the {d} [{u}]")
                             for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._tuning = add_settings(self, EKFSettings)
        self._meas = np.array([self.add_real(f"{s}_meas", "input", u, f"Measured {d} [{u}]")
                               for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._tau = np.array([self.add_real(t, "input", "N.m", f"Torque applied to the {side} wheel over the "
                                                                 "step (its controller's command) [N.m]")
                              for t, side in zip(TORQUES, _SIDES)])
        self._est = np.array([self.add_real(s, "output", u, f"Estimated {d} [{u}]")
                              for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._std = np.array([self.add_real(std_port(s), "output", u, f"Standard deviation of the estimated {d} "
                                                                      f"[{u}]")
                              for s, u, d in zip(STATE_SIGNALS, STATE_UNITS, STATE_DESCRIPTIONS)])
        self._dist = np.array([self.add_real(f"dist_{t}", "output", "N.m", f"Estimated persistent torque "
                                                                           f"disturbance on the {side} wheel [N.m]")
                               for t, side in zip(TORQUES, _SIDES)])
        self._dist_std = np.array([self.add_real(std_port(f"dist_{t}"), "output", "N.m",
                                                 f"Standard deviation of the estimated disturbance on the {side} "
                                                 "wheel [N.m]")
                                   for t, side in zip(TORQUES, _SIDES)])
        self._nis = self.add_real("nis", "output", "1", "Normalised innovation squared of the last measurement "
                                                        "(chi-square with 5 degrees of freedom when the filter is "
                                                        "consistent; 0 before the first) [1]")
        self.filter: ExtendedKalmanFilter | None = None

    def setup(self) -> None:
        """The filter from the parameters, and the prior as the first outputs."""
        delay = int(self.iv["delay_steps"])
        self.filter = ExtendedKalmanFilter(self.robot_params(self._robot), float(self.r[self._ts]),
                                           settings_values(self, EKFSettings, self._tuning), self.r[self._x0],
                                           delay_steps=delay)
        self._write_outputs()

    def refuse_step(self, t: float, h: float) -> str | None:
        """A step other than the sampling time ``step_size`` is refused."""
        return refuse_other_step(t, h, float(self.r[self._ts]), "estimator")

    def get_hidden_state(self) -> dict:
        return {"filter": self.filter.get_state()}

    def set_hidden_state(self, state: dict) -> None:
        self.filter.set_state(state["filter"])

    def step(self, t: float, h: float) -> None:
        """One sample of the filter on the current inputs."""
        self.filter.step(self.r[self._meas], self.r[self._tau])
        self._write_outputs()

    def _write_outputs(self) -> None:
        f = self.filter
        self.r[self._est] = f.z[:len(STATE_SIGNALS)]
        self.r[self._std] = f.std
        self.r[self._dist] = f.disturbance
        self.r[self._dist_std] = f.disturbance_sd
        self.r[self._nis] = f.nis
