"""State estimation: an extended Kalman filter on eq. 34, fed the applied torques.

A controller that acts on raw measurements acts on their noise: with 0.1 rad/s
of wheel-speed noise, a controller that holds the measured wheel speed at its
limit lets the true one pass it (12.15 rad/s against 12 on the paper's run).
:class:`ExtendedKalmanFilter` estimates the state ``x = [X, Y, phi, wR, wL]``
[m, m, rad, rad/s, rad/s] of one robot from its noisy measurement of the whole
state and the torques its controller commands, and says how sure it is (the
covariance ``P``); a controller keeps its limits on the estimate minus a margin
of that uncertainty (:func:`controllers.interface.tightened_wheel_speed_limit`).

Model
-----
Prediction: the RK4 map of eq. 34 over one sample, ``x+ = F(x, u + w)``, and
its exact Jacobians ``A = dF/dx``, ``B = dF/du`` (:class:`controllers.discretisation.RK4Map`,
derived from :func:`wmr.robot.eq34`; :data:`MAX_SUBSTEP`).  Measurement:
``y = x + v``, ``v ~ N(0, R)`` with ``R = diag(position_std^2, position_std^2,
heading_std^2, wheel_speed_std^2, wheel_speed_std^2)`` (what the robot FMU's
noise is; the heading innovation is wrapped to [-pi, pi)).

Process noise, two parts, both torques the filter does not know (no block but the robot
knows the scenario's disturbance):

- white: a torque ``w`` on each wheel, constant over a sample, ``w ~ N(0, torque_std^2 I)``;
  to first order it moves the state by ``B w``, so ``Q = torque_std^2 B B'`` (exact for a
  torque held over the sample, as the plant holds its torques): unmodelled torques of a real
  drive, sample to sample;
- persistent (with ``disturbance_std > 0``): a torque ``d`` on each wheel that changes slowly,
  a first-order Gauss-Markov process of standard deviation ``disturbance_std`` and correlation
  time ``disturbance_time`` (``d+ = a d + v``, ``a = exp(-Ts / disturbance_time)``,
  ``v ~ N(0, disturbance_std^2 (1 - a^2) I)``), estimated with the state: the state vector is
  augmented to ``[x, d]`` (7), the model is ``x+ = F(x, u + d)``.  This is the input-disturbance
  model of offset-free estimation: a step of torque such as the paper's +-0.1 N.m on robot 1
  for 2 s is learnt in a few samples instead of biasing the wheel speeds for its whole length
  (docs/choices.md, "State estimator and constraint tightening", has the numbers of both).

One step
--------
Under Jacobi stepping (``delay_steps = 1``) the filter receives at ``t_k`` the
measurement ``y_k`` and the torque ``u_k`` that the robot applies over
``[t_k, t_{k+1}]`` (both read at the same communication point), corrects with
``y_k`` and predicts with ``u_k``: its output is the estimate of ``x(t_{k+1})``,
which the controller reads at ``t_{k+1}`` as the state at ``t_{k+1}``, as it
read the measurement before; no sample is lost.  Under Gauss-Seidel
(``delay_steps = 0``, estimators stepping before the controllers) it receives
``y_k`` and the torque applied over ``[t_{k-1}, t_k]``, predicts with it and
corrects with ``y_k``: its output is the estimate of ``x(t_k)``.  The first
step only corrects: the prior (``x0``, covariance ``R``; no disturbance, with its
stationary covariance) is at ``t_0``.

Update in Joseph form, ``P = (I - K H) P (I - K H)' + K R K'`` with ``H = [I 0]``
(symmetric and positive definite to rounding); ``nis`` is the normalised innovation squared
``nu' S^-1 nu`` of the last correction (chi-square with 5 degrees of freedom
when the filter is consistent).

Hidden state (:meth:`ExtendedKalmanFilter.get_state`, FMU get/set state): the
mean ``z`` (5 or 7), its covariance, whether the mean has taken in the measurement
of its time, and the last ``nis``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wmr import robot
from wmr.formation import wrap_angle
from wmr.params import RobotParams

from . import state as st
from .discretisation import NU, NX, RK4Map
from .settings import NON_NEGATIVE, POSITIVE, gain, setting

#: largest RK4 sub-step [s] of the filter's prediction: one step per 0.05 s sample, whose
#: map differs from the plant's (20 sub-steps) by 5e-7 in a wheel speed, far below any noise
#: the filter is tuned for, at a quarter of the cost of 4 sub-steps
MAX_SUBSTEP = 0.05
#: estimator kinds of a scenario's ``[estimator] kind`` and the FMU model each runs as
#: (``none``: no estimator, the controllers read the measurements)
NONE = "none"
MODELS = {"ekf": "Estimator"}
KINDS = (NONE,) + tuple(MODELS)


@dataclass(frozen=True)
class EKFSettings:
    """The filter's noise model (module docstring): the ``[estimator]`` table's tuning.

    The measurement noise defaults are the noise of ``formation report``'s noise runs (about
    1 cm and 0.6 degree on the pose, 1 % of the wheel-speed limit on the wheel speeds); the
    process noise defaults are chosen by measurement in closed loop (docs/choices.md, "State
    estimator and constraint tightening").
    """

    position_std: float = setting(0.01, "m", "Standard deviation of the x and y measurement noise the filter "
                                             "assumes", POSITIVE)
    heading_std: float = setting(0.01, "rad", "Standard deviation of the heading measurement noise the filter "
                                              "assumes", POSITIVE)
    wheel_speed_std: float = setting(0.1, "rad/s", "Standard deviation of the wheel-speed measurement noise the "
                                                   "filter assumes", POSITIVE)
    torque_std: float = setting(0.005, "N.m", "Process noise: standard deviation of an unknown torque on each "
                                              "wheel, new every sample (unmodelled torques)", POSITIVE)
    disturbance_std: float = setting(0.03, "N.m", "Standard deviation of a persistent unknown torque on each wheel, "
                                                  "estimated with the state (0: none)", NON_NEGATIVE)
    disturbance_time: float = setting(10.0, "s", "Correlation time of the persistent unknown torque",
                                       POSITIVE)

    def __post_init__(self) -> None:
        for name in ("position_std", "heading_std", "wheel_speed_std", "torque_std", "disturbance_std",
                     "disturbance_time"):
            gain(self, name)

    def measurement_covariance(self) -> np.ndarray:
        """``R`` (5, 5) [m^2, m^2, rad^2, (rad/s)^2, (rad/s)^2], diagonal."""
        p, h, w = self.position_std, self.heading_std, self.wheel_speed_std
        return np.diag([p * p, p * p, h * h, w * w, w * w])


class ExtendedKalmanFilter:
    """Extended Kalman filter of one robot's state (module docstring).

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    settings : EKFSettings
    x0 : (5,) array  prior mean at the first measurement's time [m, m, rad, rad/s, rad/s]
    delay_steps : int  1 (Jacobi: output the prediction for the next sample) or 0
        (Gauss-Seidel: output the estimate at the measurement's time)

    The prior covariance of the state is ``R``: the initial state is known as well as one
    measurement would tell it; the disturbance's prior is 0 with its stationary covariance
    ``disturbance_std^2 I``.  The mean ``z`` is ``[x, d]`` (7) with a disturbance model,
    ``x`` (5) without; :attr:`estimate`, :attr:`std`, :attr:`disturbance` and
    :attr:`disturbance_sd` read it.
    """

    def __init__(self, params: RobotParams, step_size: float, settings: EKFSettings = EKFSettings(),
                 x0=(0.0, 0.0, 0.0, 0.0, 0.0), *, delay_steps: int = 1):
        if not step_size > 0:
            raise ValueError(f"step_size must be > 0, got {step_size!r}")
        if delay_steps not in (0, 1):
            raise ValueError(f"delay_steps must be 0 or 1, got {delay_steps!r}")
        self.p = params
        self.ts = float(step_size)
        self.settings = settings
        self.delay = int(delay_steps)
        self.map = RK4Map(params, self.ts, robot.substeps_for(self.ts, MAX_SUBSTEP))
        self.r = settings.measurement_covariance()
        self.q_torque = settings.torque_std ** 2
        self.nd = NU if settings.disturbance_std > 0 else 0  #: disturbance states
        self.nz = NX + self.nd  #: length of the mean
        self.a_d = math.exp(-self.ts / settings.disturbance_time)  #: the disturbance's decay per sample
        self.q_d = settings.disturbance_std ** 2 * (1.0 - self.a_d ** 2)  #: its variance added per sample
        self._f = np.eye(self.nz)  # the augmented Jacobian (workspace)
        self._f[NX:, NX:] *= self.a_d
        self.reset(x0)

    # -- state -----------------------------------------------------------------------------
    def reset(self, x0) -> None:
        """Start again from the prior mean ``x0`` (5,) (covariance ``R``; no disturbance, its
        stationary covariance)."""
        x0 = np.array(x0, dtype=float)
        if x0.shape != (NX,) or not np.isfinite(x0).all():
            raise ValueError(f"x0: expected {NX} finite numbers, got {x0.tolist()}")
        self.z = np.zeros(self.nz)
        self.z[:NX] = x0
        self.cov = np.zeros((self.nz, self.nz))
        self.cov[:NX, :NX] = self.r
        self.cov[NX:, NX:] = self.settings.disturbance_std ** 2 * np.eye(self.nd)
        self.corrected = False  #: the mean has taken in the measurement of its time
        self.nis = 0.0  #: normalised innovation squared of the last correction

    @property
    def estimate(self) -> np.ndarray:
        """The state's estimate (5,) [m, m, rad, rad/s, rad/s] (a copy)."""
        return self.z[:NX].copy()

    @property
    def std(self) -> np.ndarray:
        """Standard deviations (5,) of the state's estimate [m, m, rad, rad/s, rad/s]."""
        return np.sqrt(np.maximum(np.diag(self.cov)[:NX], 0.0))

    @property
    def disturbance(self) -> np.ndarray:
        """The persistent torque's estimate (2,) [N.m] (zeros without a disturbance model)."""
        return self.z[NX:].copy() if self.nd else np.zeros(NU)

    @property
    def disturbance_sd(self) -> np.ndarray:
        """Its standard deviations (2,) [N.m] (zeros without a disturbance model)."""
        return np.sqrt(np.maximum(np.diag(self.cov)[NX:], 0.0)) if self.nd else np.zeros(NU)

    def get_state(self) -> dict:
        """Everything that affects the next outputs, JSON-serialisable."""
        return {"kind": "ExtendedKalmanFilter", "z": st.dump(self.z), "cov": st.dump(self.cov),
                "corrected": bool(self.corrected), "nis": float(self.nis)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result of a filter with the same settings (neither
        mutated nor kept)."""
        st.fields(state, "ExtendedKalmanFilter", ["z", "cov", "corrected", "nis"])
        values = dict(z=st.load(state["z"], (self.nz,), "z"), cov=st.load(state["cov"], (self.nz, self.nz), "cov"),
                      corrected=bool(state["corrected"]), nis=float(state["nis"]))
        for name, value in values.items():
            setattr(self, name, value)

    # -- the filter --------------------------------------------------------------------------
    def correct(self, y) -> float:
        """Take in the measurement ``y`` (5,) of the mean's time; returns its ``nis``."""
        p = self.cov
        s = p[:NX, :NX] + self.r  # H = [I 0]
        nu = np.asarray(y, dtype=float) - self.z[:NX]
        nu[2] = wrap_angle(nu[2])
        k = np.linalg.solve(s, p[:NX]).T  # P H' S^-1 (S and P symmetric)
        self.z = self.z + k @ nu
        i_kh = np.eye(self.nz)
        i_kh[:, :NX] -= k
        p = i_kh @ p @ i_kh.T + k @ self.r @ k.T
        self.cov = 0.5 * (p + p.T)
        self.nis = float(nu @ np.linalg.solve(s, nu))
        self.corrected = True
        return self.nis

    def predict(self, u) -> None:
        """Move the mean and covariance one sample on under the torques ``u`` (2,) [N.m]
        (plus the disturbance's estimate)."""
        x, d = self.z[:NX], self.z[NX:]
        u = np.asarray(u, dtype=float) + d if self.nd else np.asarray(u, dtype=float)
        f, a, b = self.map.linearise(x, u)
        jac = self._f
        jac[:NX, :NX] = a
        if self.nd:
            jac[:NX, NX:] = b
        p = jac @ self.cov @ jac.T
        p[:NX, :NX] += self.q_torque * (b @ b.T)
        p[NX:, NX:] += self.q_d * np.eye(self.nd)
        self.z = np.concatenate([f, self.a_d * d])
        self.cov = 0.5 * (p + p.T)
        self.corrected = False

    def step(self, y, u) -> tuple[np.ndarray, np.ndarray]:
        """One communication step (module docstring, "One step"): the measurement ``y`` (5,)
        and the torques ``u`` (2,) read at the same point; returns the new estimate (5,) and
        its standard deviations (5,)."""
        if self.delay:
            self.correct(y)
            self.predict(u)
        else:
            if self.corrected:
                self.predict(u)
            self.correct(y)
        return self.estimate, self.std


def nees(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e' P^-1 e`` of errors (..., n) with covariances
    (..., n, n) (chi-square with n degrees of freedom for a consistent filter)."""
    error = np.asarray(error, float)
    return np.einsum("...i,...i->...", error, np.linalg.solve(cov, error[..., None])[..., 0])
