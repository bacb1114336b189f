"""The extended Kalman filter of controllers/estimation.py against what a filter must do.

- noise-free measurements: from a wrong prior the estimate converges to the true state (the
  plant's own integration, 20 RK4 sub-steps, against the filter's one);
- consistency (Monte Carlo, the truth drawn from the filter's own noise model: a random
  torque on each wheel held over each sample, a Gauss-Markov torque disturbance, Gaussian
  measurement noise, the initial state drawn from the prior): the normalised estimation error
  squared (NEES) of the state (and disturbance) averaged over M independent runs at each
  sample, times M, is chi-square with n M degrees of freedom; it must lie in its two-sided
  95 % band at most samples, and its mean over the samples near n; the innovations' NIS
  likewise; with and without the disturbance model;
- the two stepping conventions (Jacobi: correct then predict; Gauss-Seidel: predict then
  correct) are the same filter, bit for bit;
- the hidden state round-trips through JSON exactly; bad arguments are refused.
"""
import json
import math

import numpy as np
import pytest
from scipy import stats

from controllers.estimation import EKFSettings, ExtendedKalmanFilter, nees
from wmr import robot
from wmr.config import ConfigError
from wmr.params import RobotParams

P = RobotParams()
TS = 0.05
SETTINGS = EKFSettings()
PLAIN = EKFSettings(disturbance_std=0.0)
STD = np.sqrt(np.diag(SETTINGS.measurement_covariance()))


def torques(k: int, x: np.ndarray) -> np.ndarray:
    """Torques [N.m] at sample ``k`` in state ``x`` that make the wheels follow speeds between
    2 and 10 rad/s that turn the robot left and right (within the torque limits)."""
    w_d = 6.0 + 4.0 * np.sin(0.04 * k + np.array([0.0, 1.5]))
    return np.clip(0.02 * (w_d - x[3:5]), -P.max_torque, P.max_torque)


def truth(x0, n: int, rng=None, settings: EKFSettings | None = None):
    """States x_0..x_n of the plant (wmr.robot.step) under :func:`torques`, the torques, and the
    persistent disturbance d_0..d_n (n + 1, 2).  With ``rng`` and ``settings``, the filter's own
    noise model acts: a random torque of ``torque_std`` on each wheel held over each sample,
    and a Gauss-Markov disturbance of ``disturbance_std`` and ``disturbance_time`` (its first
    value drawn from its stationary distribution)."""
    xs, us, ds = [np.asarray(x0, float)], [], [np.zeros(2)]
    if rng is not None and settings.disturbance_std > 0:
        a = math.exp(-TS / settings.disturbance_time)
        ds[0] = rng.normal(0.0, settings.disturbance_std, 2)
    for k in range(n):
        u = torques(k, xs[-1])
        w = rng.normal(0.0, settings.torque_std, 2) if rng is not None else 0.0
        xs.append(robot.step(xs[-1], u + w + ds[-1], TS, P))
        us.append(u)
        if rng is not None and settings.disturbance_std > 0:
            ds.append(a * ds[-1] + rng.normal(0.0, settings.disturbance_std * math.sqrt(1.0 - a * a), 2))
        else:
            ds.append(ds[-1])
    return np.array(xs), np.array(us), np.array(ds)


def test_noise_free_measurements_converge_to_the_true_state():
    """From a prior several of its standard deviations off, exact measurements: the error falls
    from centimetres and 1 rad/s to the filter's one-step model (one RK4 step of 0.05 s) against
    the plant's.  The position converges slowest (the model trusts its kinematics: no process
    noise enters the position directly)."""
    x0 = np.array([0.3, -0.2, 0.4, 0.0, 0.0])
    xs, us, _ = truth(x0, 300)
    prior = x0 + np.array([0.05, -0.04, 0.1, 1.0, -1.0])
    f = ExtendedKalmanFilter(P, TS, SETTINGS, prior)
    errors = []
    for k in range(300):
        estimate, _ = f.step(xs[k], us[k])  # Jacobi: the estimate of x_{k+1}
        errors.append(np.abs(estimate - xs[k + 1]))
    errors = np.array(errors)
    assert np.all(errors[0] > 1e-2)
    assert np.all(errors[250:].max(axis=0) < 1e-4), errors[250:].max(axis=0)
    assert np.all(np.isfinite(f.cov)) and np.all(np.linalg.eigvalsh(f.cov) > 0)


def _monte_carlo(settings: EKFSettings, runs: int, samples: int, seed: int, process_noise: bool = True):
    """NEES of the filter's output (its prediction of z_{k+1} = [x, d]) and NIS, (runs, samples)
    each; the truth drawn from the filter's own model (without its process noise unless
    ``process_noise``)."""
    rng = np.random.default_rng(seed)
    x_nominal = np.array([0.0, 0.0, 0.2, 0.0, 0.0])
    out_nees, out_nis = np.empty((runs, samples)), np.empty((runs, samples))
    for i in range(runs):
        x0 = x_nominal + rng.normal(0.0, STD)  # the prior N(x_nominal, R) is the truth's distribution
        xs, us, ds = truth(x0, samples, rng if process_noise else None, settings)
        f = ExtendedKalmanFilter(P, TS, settings, x_nominal)
        for k in range(samples):
            y = xs[k] + rng.normal(0.0, STD)
            f.step(y, us[k])
            out_nis[i, k] = f.nis
            true_z = np.concatenate([xs[k + 1], ds[k + 1]])[:f.nz]
            out_nees[i, k] = nees(f.z - true_z, f.cov)
    return out_nees, out_nis


@pytest.mark.slow
@pytest.mark.parametrize("settings", [SETTINGS, PLAIN], ids=["with disturbance model", "white torque noise only"])
def test_covariance_matches_the_errors_over_many_noisy_runs(settings):
    """Bar-Shalom's NEES test.  With M = 40 runs, M times the mean NEES at a sample is
    chi-square(n M) if the filter is consistent (n = 7 states with the disturbance model, 5
    without): its 95 % band for the mean is [5.89, 8.21] (n = 7) or [4.07, 6.03] (n = 5).  The
    samples of one run are correlated, so the fraction inside the band over 200 samples is not
    binomial; 0.85 is asserted (0.95 expected).  The mean over all 8000 (run, sample) pairs is
    asserted within n +- 10 % (its standard error with independent samples would be 0.5 %; the
    correlation over samples widens it).  The NIS (5 degrees of freedom) likewise.  Measured with
    seed 7 (and 1): with the disturbance model NEES inside at 98 % (97 %) of the samples, mean
    6.94 (6.83), NIS 98 % (96 %), 5.05 (5.00); white torque noise only NEES 96.5 % (96.5 %), 5.31
    (4.85), NIS 93 % (94.5 %), 4.99 (4.99)."""
    runs, samples = 40, 200
    e, nis = _monte_carlo(settings, runs, samples, seed=7)
    n = 5 + (2 if settings.disturbance_std > 0 else 0)
    for name, values, dof in (("NEES", e, n), ("NIS", nis, 5)):
        lo, hi = (stats.chi2.ppf(q, dof * runs) / runs for q in (0.025, 0.975))
        mean_at_sample = values.mean(axis=0)
        inside = np.mean((mean_at_sample >= lo) & (mean_at_sample <= hi))
        assert inside >= 0.85, f"{name}: {inside:.2f} of the samples in [{lo:.2f}, {hi:.2f}]"
        assert abs(values.mean() - dof) < 0.1 * dof, f"{name}: mean {values.mean():.3f}, {dof} expected"


@pytest.mark.parametrize("settings", [SETTINGS, PLAIN], ids=["with disturbance model", "white torque noise only"])
def test_covariance_is_conservative_without_process_noise(settings):
    """The truth without the unknown torques the filter assumes: the errors are smaller than the
    filter says (mean NEES below its degrees of freedom), never much larger."""
    e, _ = _monte_carlo(settings, runs=4, samples=150, seed=3, process_noise=False)
    n = 5 + (2 if settings.disturbance_std > 0 else 0)
    assert e.mean() < n
    assert np.quantile(e, 0.99) < stats.chi2.ppf(0.999, n)


def test_the_estimate_is_better_than_the_measurement():
    """Position and heading errors well below the measurement noise, wheel speeds below it."""
    rng = np.random.default_rng(5)
    x0 = np.array([0.0, 0.0, 0.2, 0.0, 0.0])
    xs, us, _ = truth(x0, 300)
    f = ExtendedKalmanFilter(P, TS, SETTINGS, x0)
    errors = []
    for k in range(300):
        estimate, _ = f.step(xs[k] + rng.normal(0.0, STD), us[k])
        errors.append(estimate - xs[k + 1])
    rms = np.sqrt(np.mean(np.array(errors[50:]) ** 2, axis=0))
    assert np.all(rms[:3] < 0.5 * STD[:3]) and np.all(rms[3:] < 0.8 * STD[3:]), rms


def test_jacobi_and_gauss_seidel_steps_are_one_filter():
    """Gauss-Seidel's estimate at t_k (predict with the torque of [t_{k-1}, t_k], correct with
    y_k), predicted with u_k, is Jacobi's output at t_k (correct with y_k, predict with u_k)."""
    rng = np.random.default_rng(1)
    xs, us, _ = truth(np.array([0.1, 0.2, 0.3, 0.0, 0.0]), 40)
    ys = xs + rng.normal(0.0, STD, xs.shape)
    jacobi = ExtendedKalmanFilter(P, TS, SETTINGS, xs[0], delay_steps=1)
    gauss = ExtendedKalmanFilter(P, TS, SETTINGS, xs[0], delay_steps=0)
    u_before = np.zeros(2)
    for k in range(40):
        out_j = jacobi.step(ys[k], us[k])
        gauss.step(ys[k], u_before)
        u_before = us[k]
        ahead = ExtendedKalmanFilter(P, TS, SETTINGS, xs[0], delay_steps=0)
        ahead.set_state(gauss.get_state())
        ahead.predict(us[k])
        assert np.array_equal(ahead.estimate, out_j[0]) and np.array_equal(ahead.std, out_j[1])


def test_state_round_trips_exactly_through_json():
    rng = np.random.default_rng(2)
    xs, us, _ = truth(np.array([0.0, 0.0, 0.0, 0.0, 0.0]), 30)
    ys = xs + rng.normal(0.0, STD, xs.shape)
    f = ExtendedKalmanFilter(P, TS, SETTINGS, xs[0])
    for k in range(10):
        f.step(ys[k], us[k])
    saved = f.get_state()
    text = json.dumps(saved)
    first = [f.step(ys[k], us[k]) for k in range(10, 30)]
    other = ExtendedKalmanFilter(P, TS, SETTINGS, xs[5] + 1.0)
    other.set_state(json.loads(text))
    assert json.dumps(saved) == text  # not mutated
    again = [other.step(ys[k], us[k]) for k in range(10, 30)]
    for (m1, s1), (m2, s2) in zip(first, again):
        assert np.array_equal(m1, m2) and np.array_equal(s1, s2)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="delay_steps"):
        ExtendedKalmanFilter(P, TS, SETTINGS, np.zeros(5), delay_steps=2)
    with pytest.raises(ValueError, match="step_size"):
        ExtendedKalmanFilter(P, 0.0, SETTINGS, np.zeros(5))
    with pytest.raises(ValueError, match="x0"):
        ExtendedKalmanFilter(P, TS, SETTINGS, [0.0, 1.0])
    with pytest.raises(ConfigError, match="torque_std"):
        EKFSettings(torque_std=0.0)
    with pytest.raises(ValueError, match="not a ExtendedKalmanFilter state"):
        ExtendedKalmanFilter(P, TS).set_state({"kind": "other"})
