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

Process noise: an unknown torque ``w`` on each wheel, constant over a sample,
``w ~ N(0, torque_std^2 I)``; to first order it moves the state by ``B w``, so
``Q = torque_std^2 B B'`` (exact for a torque held over the sample, as the
plant holds its torques).  Everything the filter does not know about the
torques goes there: the unmodelled torques of a real drive and the scenario's
disturbance (the paper's +-0.1 N.m on robot 1 for 2 s, which no block but the
robot knows).  A disturbance larger than a few ``torque_std`` is not white
noise: while it acts the estimate lags it (docs/choices.md, "State estimator",
has the numbers); a larger ``torque_std`` follows it sooner and filters less.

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
step only corrects: the prior (``x0``, ``P0 = R``) is at ``t_0``.

Update in Joseph form, ``P = (I - K) P (I - K)' + K R K'`` (symmetric and
positive definite to rounding); ``nis`` is the normalised innovation squared
``nu' S^-1 nu`` of the last correction (chi-square with 5 degrees of freedom
when the filter is consistent).

Hidden state (:meth:`ExtendedKalmanFilter.get_state`, FMU get/set state): the
mean, the covariance, whether the mean has taken in the measurement of its
time, and the last ``nis``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmr import robot
from wmr.formation import wrap_angle
from wmr.params import RobotParams

from . import state as st
from .discretisation import NX, RK4Map
from .settings import gain, setting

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
    torque noise default is chosen by measurement (docs/choices.md, "State estimator").
    """

    position_std: float = setting(0.01, "m", "Standard deviation of the x and y measurement noise the filter "
                                             "assumes")
    heading_std: float = setting(0.01, "rad", "Standard deviation of the heading measurement noise the filter "
                                              "assumes")
    wheel_speed_std: float = setting(0.1, "rad/s", "Standard deviation of the wheel-speed measurement noise the "
                                                   "filter assumes")
    torque_std: float = setting(0.005, "N.m", "Process noise: standard deviation of an unknown torque on each "
                                              "wheel, constant over a sample (unmodelled torques, disturbances)")

    def __post_init__(self) -> None:
        for name in ("position_std", "heading_std", "wheel_speed_std", "torque_std"):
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

    The prior covariance is ``R``: the initial state is known as well as one measurement
    would tell it.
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
        self.reset(x0)

    # -- state -----------------------------------------------------------------------------
    def reset(self, x0, cov: np.ndarray | None = None) -> None:
        """Start again from the prior mean ``x0`` (5,) with covariance ``cov`` (default ``R``)."""
        x0 = np.array(x0, dtype=float)
        if x0.shape != (NX,) or not np.isfinite(x0).all():
            raise ValueError(f"x0: expected {NX} finite numbers, got {x0.tolist()}")
        self.mean = x0
        self.cov = self.r.copy() if cov is None else np.array(cov, dtype=float)
        self.corrected = False  #: the mean has taken in the measurement of its time
        self.nis = 0.0  #: normalised innovation squared of the last correction

    @property
    def std(self) -> np.ndarray:
        """Standard deviations (5,) of the estimate [m, m, rad, rad/s, rad/s]."""
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    def get_state(self) -> dict:
        """Everything that affects the next outputs, JSON-serialisable."""
        return {"kind": "ExtendedKalmanFilter", "mean": st.dump(self.mean), "cov": st.dump(self.cov),
                "corrected": bool(self.corrected), "nis": float(self.nis)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result (neither mutated nor kept)."""
        st.fields(state, "ExtendedKalmanFilter", ["mean", "cov", "corrected", "nis"])
        values = dict(mean=st.load(state["mean"], (NX,), "mean"), cov=st.load(state["cov"], (NX, NX), "cov"),
                      corrected=bool(state["corrected"]), nis=float(state["nis"]))
        for name, value in values.items():
            setattr(self, name, value)

    # -- the filter --------------------------------------------------------------------------
    def correct(self, y) -> float:
        """Take in the measurement ``y`` (5,) of the mean's time; returns its ``nis``."""
        p = self.cov
        s = p + self.r  # H = I
        nu = np.asarray(y, dtype=float) - self.mean
        nu[2] = wrap_angle(nu[2])
        k = np.linalg.solve(s, p).T  # P S^-1 (S and P symmetric)
        self.mean = self.mean + k @ nu
        i_k = np.eye(NX) - k
        p = i_k @ p @ i_k.T + k @ self.r @ k.T
        self.cov = 0.5 * (p + p.T)
        self.nis = float(nu @ np.linalg.solve(s, nu))
        self.corrected = True
        return self.nis

    def predict(self, u) -> None:
        """Move the mean and covariance one sample on under the torques ``u`` (2,) [N.m]."""
        f, a, b = self.map.linearise(self.mean, np.asarray(u, dtype=float))
        p = a @ self.cov @ a.T + self.q_torque * (b @ b.T)
        self.mean = f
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
        return self.mean.copy(), self.std


def nees(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e' P^-1 e`` of errors (..., n) with covariances
    (..., n, n) (chi-square with n degrees of freedom for a consistent filter)."""
    error = np.asarray(error, float)
    return np.einsum("...i,...i->...", error, np.linalg.solve(cov, error[..., None])[..., 0])
