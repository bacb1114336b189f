"""The NMPC's generated C path against its NumPy path, the library's naming, loading and
fallbacks, and the NonlinearMPC FMU with and without its bundled library."""
import zipfile

import numpy as np
import scipy.linalg
import pytest

from controllers import nmpc_codegen
from wmr import codegen
from controllers.interface import NO_PLAN, PREVIEW, Status
from controllers.nmpc import NMPCTuning, NonlinearMPC, generated_spec
from wmr import robot
from wmr.params import RobotParams
from controller_cases import circle_reference
from controller_cases import controller_inputs as inputs

P = RobotParams()
TS = 0.05

needs_compiler = pytest.mark.skipif(nmpc_codegen.find_compiler() is None, reason="no C compiler here")


def pair(**kwargs):
    """The same controller on the generated C path and on the NumPy path."""
    c = NonlinearMPC(P, TS, codegen="auto", **kwargs)
    assert c.backend == "generated C", c.backend_note
    return c, NonlinearMPC(P, TS, codegen="off", **kwargs)


def assert_same_output(a, b, tol=1e-12):
    for name in ("xbar", "ubar"):
        scale = max(1.0, float(np.max(np.abs(b.extra[name]))))
        np.testing.assert_allclose(a.extra[name], b.extra[name], rtol=0, atol=tol * scale)
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=tol)
    np.testing.assert_allclose(a.plan, b.plan, rtol=0, atol=tol * max(1.0, float(np.max(np.abs(b.plan)))))
    assert (a.status, a.iterations, a.saturated) == (b.status, b.iterations, b.saturated)
    assert a.extra["qp_iterations"] == b.extra["qp_iterations"]


def neighbour_inputs(t, x, ref_fn, k):
    """Three neighbours: plans published now and at the previous exchange, whose predicted
    heading errors differ from ours by more than pi (the formation term wraps them), and
    one without a plan yet."""
    plan = np.tile(np.array([0.05, -0.04, 2.9 + 0.2 * np.sin(0.1 * k), 0.1, -0.1]), (PREVIEW, 1))
    plan[:, 0] += 0.01 * np.arange(PREVIEW)
    plans = np.stack([plan, -plan, plan])
    return inputs(t, x, ref_fn, nb_state=[[1.0, 1.0, 0.3, 6.0, 6.0], [0.0, 2.0, 3.1, 5.0, 5.5], [0, 0, 3.1, 0, 0]],
                  nb_ref=[[1.0, 1.0, 0.3, 6.0, 6.0], [0.1, 2.05, -3.1, 5.0, 5.0], [0, 0, -3.1, 0, 0]],
                  nb_t0=[t, t - TS, NO_PLAN], nb_plan=plans)


@needs_compiler
@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("tuning", [NMPCTuning(), NMPCTuning(terminal_cost=False), NMPCTuning(sqp_iterations=3),
                                    NMPCTuning(wheel_speed_constraint=False)])
def test_generated_path_equals_numpy_path_in_closed_loop(delay, tuning):
    """Start at rest 2.5 m behind a fast curved reference given with its heading 2 pi up,
    three neighbours (:func:`neighbour_inputs`): the torque and wheel-speed limits bind,
    the terminal weight is re-solved and rotated, the guard acts, every heading error is
    wrapped; both paths give the same outputs to 1e-12 at every sample."""
    ref_fn = lambda t: circle_reference(t, 0.5, 3.0, heading=0.3 + 2 * np.pi)  # noqa: E731
    gen, num = pair(tuning=tuning, delay_steps=delay, horizon=10)
    x, applied = np.array([-2.0, 1.5, 2.5, 0.0, 0.0]), np.zeros(2)
    seen = set()
    for k in range(120):
        inp = neighbour_inputs(k * TS, x, ref_fn, k)
        a, b = gen.compute(inp), num.compute(inp)
        assert_same_output(a, b)
        seen.add(a.status)
        seen.update(name for name in ("guard", "terminal_updated") if a.extra.get(name))
        if delay == 0:
            applied = b.tau
        x = robot.step(x, applied, TS, P)  # (Jacobi: the command applies one sample later)
        applied = b.tau
        assert np.max(np.abs(x[3:5])) <= P.max_wheel_speed + 1e-6 or not tuning.wheel_speed_constraint
    assert Status.SATURATED in seen and Status.FALLBACK not in seen
    if tuning.terminal_cost:
        assert "terminal_updated" in seen
        np.testing.assert_allclose(gen.terminal_weight, num.terminal_weight, rtol=1e-12)


@needs_compiler
@pytest.mark.parametrize("delay", [0, 1])
def test_tightened_wheel_speed_limit_reaches_both_paths_per_sample(delay):
    """The state's estimate with a standard deviation that changes every sample (0 to 0.4 rad/s,
    margin 3): the QP's wheel-speed bound and the guard follow the tightened limit on both paths,
    which give the same outputs to 1e-12; the wheels stay within the tightened limit of each
    sample and reach it (the limit binds)."""
    ref_fn = lambda t: circle_reference(t, 0.5, 3.0, heading=0.3)  # noqa: E731
    gen, num = pair(delay_steps=delay, horizon=10, margin_sigmas=3.0)
    x, applied = np.array([-2.0, 1.5, 2.5, 0.0, 0.0]), np.zeros(2)
    closest = np.inf
    for k in range(100):
        inp = neighbour_inputs(k * TS, x, ref_fn, k)
        inp.state_std = np.array([0.01, 0.01, 0.01, 0.2 + 0.2 * np.sin(0.3 * k), 0.2 + 0.2 * np.cos(0.3 * k)])
        limit = P.max_wheel_speed - 3.0 * max(inp.state_std[3:])
        a, b = gen.compute(inp), num.compute(inp)
        assert_same_output(a, b)
        assert gen._w_max == num._w_max == limit and gen._gen.qp.arg["lim"][1] == limit
        if delay == 0:
            applied = b.tau
        x_next = robot.step(x, applied, TS, P)
        if delay == 0:  # the command computed now is applied now: the next wheel speeds obey this limit
            assert np.max(np.abs(x_next[3:5])) <= limit + 1e-6
            closest = min(closest, limit - np.max(np.abs(x_next[3:5])))
        x, applied = x_next, b.tau
    assert delay == 1 or closest < 1e-3


@needs_compiler
def test_converged_sqp_equal_on_both_paths():
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)  # noqa: E731
    gen, num = pair(tuning=NMPCTuning(sqp_converge=True), delay_steps=1, horizon=5)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([-0.6, 0.4, 0.5, 0.0, 0.0])
    a, b = gen.compute(inputs(0.0, x, ref_fn)), num.compute(inputs(0.0, x, ref_fn))
    assert a.iterations > 2 and a.extra["step_norm"] < 1e-8
    assert_same_output(a, b, tol=1e-11)


@needs_compiler
def test_generated_functions_against_the_model():
    """predict is PREDICTION_SUBSTEPS RK4 steps of eq. 34, stage the RK4 map and its Jacobians."""
    from controllers.discretisation import RK4Map
    from controllers.nmpc import PREDICTION_SUBSTEPS

    ctrl = NonlinearMPC(P, TS, codegen="auto")
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = np.r_[rng.normal(size=2), rng.uniform(-4, 4), rng.uniform(-12, 12, 2)]
        u = rng.uniform(-0.25, 0.25, 2)
        np.testing.assert_allclose(ctrl._predict(x, u), robot.step(x, u, TS, P, substeps=PREDICTION_SUBSTEPS),
                                   rtol=1e-13, atol=1e-13)
        a, b = ctrl._linearise(x, u)
        _, a_ref, b_ref = RK4Map(P, TS).linearise(x, u)
        np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=1e-13)


@needs_compiler
def test_libraries_are_named_by_hash_and_coexist_in_one_process():
    specs = [generated_spec(3), generated_spec(4)]
    names = [nmpc_codegen.library_name(s) for s in specs]
    assert len(set(names)) == 2 and all(n.startswith("formation_nmpc_") for n in names)
    assert nmpc_codegen.library_name(generated_spec(3)) == names[0]  # deterministic
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)  # noqa: E731
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, -0.1, 0.05, 0.0, 0.0])
    for n in (3, 4, 3):
        gen, num = pair(horizon=n)
        assert gen._gen.path.name == nmpc_codegen.library_name(generated_spec(n))
        assert_same_output(gen.compute(inputs(0.0, x, ref_fn)), num.compute(inputs(0.0, x, ref_fn)))


def test_without_a_compiler_the_numpy_path_runs_and_says_why(monkeypatch, tmp_path):
    monkeypatch.setenv(nmpc_codegen.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)  # (where the compiling is)
    ctrl = NonlinearMPC(P, TS, horizon=7)
    assert ctrl.backend == "numpy" and "no C compiler" in ctrl.backend_note
    assert list(tmp_path.iterdir()) == []  # nothing half-made left in the cache
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)  # noqa: E731
    out = ctrl.compute(inputs(0.0, ref_fn(np.array([0.0]))[0, :5], ref_fn))
    assert out.status in (Status.OK, Status.SATURATED)


@needs_compiler
def test_an_unwritable_cache_gives_the_numpy_path(monkeypatch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(nmpc_codegen.CACHE_ENV, str(blocker / "cache"))
    ctrl = NonlinearMPC(P, TS, horizon=6)
    assert ctrl.backend == "numpy" and ctrl.backend_note.startswith(f"cache folder {blocker / 'cache'}: ")


def test_a_folder_without_the_library_gives_the_numpy_path(tmp_path):
    ctrl = NonlinearMPC(P, TS, codegen=tmp_path)
    assert ctrl.backend == "numpy" and nmpc_codegen.library_name(generated_spec(10)) in ctrl.backend_note
    off = NonlinearMPC(P, TS, codegen="off")
    assert off.backend == "numpy" and off.backend_note == "code generation off"


def test_a_failing_compiler_is_reported_with_its_message(monkeypatch, tmp_path):
    monkeypatch.setenv(nmpc_codegen.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(codegen, "find_compiler", lambda: ["false"])
    pytest.importorskip("casadi")
    gen, note = nmpc_codegen.load(generated_spec(2))
    assert gen is None and "false failed (status 1)" in note
    assert not any(p.suffix in (".so", ".dll", ".dylib") for p in tmp_path.rglob("*"))


def test_compiler_search_order(monkeypatch):
    import shutil

    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: "found-gcc" if name == "gcc" else None)
    assert nmpc_codegen.find_compiler() == ["found-gcc"]
    monkeypatch.setenv("CC", "mycc")
    monkeypatch.setattr(shutil, "which", lambda name: f"found-{name}" if name == "mycc" else None)
    assert nmpc_codegen.find_compiler() == ["found-mycc"]
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.setattr(codegen.importlib.util, "find_spec", lambda name: object() if name == "ziglang" else None)
    assert nmpc_codegen.find_compiler()[1:] == ["-m", "ziglang", "cc", "-mcpu=baseline"]
    monkeypatch.setattr(codegen.importlib.util, "find_spec", lambda name: None)
    assert nmpc_codegen.find_compiler() is None


# -- the FMU -------------------------------------------------------------------------------------
def _first_step_values():
    ref = circle_reference(TS * np.arange(PREVIEW), 0.3, 2.0)
    values = {f"ref_{s}[{k + 1}]": float(ref[k, i]) for i, s in enumerate(("x", "y", "phi", "wR", "wL", "tauR", "tauL"))
              for k in range(PREVIEW)}
    values.update(dict(zip(("x", "y", "phi", "wR", "wL"), (ref[0, :5] + [0.1, -0.1, 0.05, 0, 0]).tolist())))
    return values


def _slave_step(resources):
    """One step of the NonlinearMPC slave class (no build) with its resources folder:
    (tau, generated_code, log messages)."""
    from fmus.nmpc_fmu import NonlinearMPC as Slave

    slave = Slave(instance_name="nmpc", resources=str(resources))
    vr = {v.name: k for k, v in slave.vars.items()}
    slave.enter_initialization_mode()
    values = _first_step_values()
    slave.set_real([vr[k] for k in values], list(values.values()))
    slave.exit_initialization_mode()
    assert slave.do_step(0.0, TS)
    tau = slave.get_real([vr["tauR"], vr["tauL"]])
    return np.array(tau), slave.get_boolean([vr["generated_code"]])[0], [(m.status, m.msg) for m in slave.log_queue]


@needs_compiler
def test_fmu_slave_loads_the_library_from_its_resources_or_says_it_runs_numpy(tmp_path):
    from pythonfmu.enums import Fmi2Status

    empty, bundled = tmp_path / "empty", tmp_path / "bundled"
    empty.mkdir()
    bundled.mkdir()
    gen, _ = nmpc_codegen.load(generated_spec(10))
    (bundled / gen.path.name).write_bytes(gen.path.read_bytes())
    tau_c, generated, log = _slave_step(bundled)
    assert generated and not any("NumPy path" in m for _, m in log)
    tau_py, generated, log = _slave_step(empty)
    assert not generated
    warnings = [m for s, m in log if s == Fmi2Status.warning]
    assert len(warnings) == 1 and "NMPC runs its NumPy path: no generated library" in warnings[0]
    np.testing.assert_allclose(tau_c, tau_py, rtol=0, atol=1e-12)


@pytest.mark.integration
@needs_compiler
def test_built_fmu_bundles_and_runs_its_library(built_fmus, tmp_path):
    from fmi_driver import Instance
    from fmus import build

    fmu = built_fmus["NonlinearMPC"]
    with zipfile.ZipFile(fmu) as zf:
        bundled = [n for n in zf.namelist() if n.startswith("resources/formation_nmpc_")]
    assert bundled == [f"resources/{nmpc_codegen.library_name(generated_spec(h))}" for h in build.NMPC_HORIZONS]
    inst = Instance(fmu, tmp_path, "nmpc")
    inst.initialise(_first_step_values())
    inst.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=TS)
    assert inst.fmu.getBoolean([inst.vr["generated_code"]]) == [True]
    tau = inst.reals(["tauR", "tauL"])
    assert not any("NumPy path" in m for _, m in inst.messages)
    inst.free()
    tau_py, _, _ = _slave_step(tmp_path)  # the NumPy path in-process
    np.testing.assert_allclose(tau, tau_py, rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.integration
def test_build_without_a_compiler_says_so_once_and_bundles_no_library(tmp_path, monkeypatch):
    from fmus import build

    monkeypatch.setenv(nmpc_codegen.CACHE_ENV, str(tmp_path / "empty_cache"))
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)  # (where the compiling is)
    notices = []
    plain = build.build_fmus(tmp_path / "plain", names=["NonlinearMPC", "Robot"], progress=notices.append)
    why = "no C compiler found ($CC, cc, gcc, clang on PATH, or the ziglang package: pip install ziglang)"
    assert [m for m in notices if "generated" in m] == [
        f"NonlinearMPC.fmu: no generated code ({why}): its NMPC runs the NumPy path",
        f"Robot.fmu: no generated code ({why}): the float path integrates"]
    with zipfile.ZipFile(plain["NonlinearMPC"]) as zf:
        assert not [n for n in zf.namelist() if "formation_nmpc_" in n]
    with zipfile.ZipFile(plain["Robot"]) as zf:
        assert not [n for n in zf.namelist() if "formation_plant_" in n]


@needs_compiler
def test_the_generated_newton_step_equals_the_numpy_one_and_declines_a_slow_series():
    """At the paper robot's linearisations the generated DARE Newton step gives the NumPy step's P
    and Acl to 1e-12; the DARE from a perturbed guess then converges to the same solution (its
    residual 1e-10 relative).  For a closed loop whose spectral radius is 0.99999 the doubled
    series has not converged, and the generated step declines (the NumPy step runs)."""
    from controllers.nmpc import newton_step, solve_dare

    gen, _ = pair()
    q, r = np.diag(gen.qd), np.diag(gen.rd)
    rng = np.random.default_rng(3)
    for v in (0.05, 0.3, 0.6):
        x = np.array([0.0, 0.0, rng.uniform(-3, 3), v / P.wheel_radius, v / P.wheel_radius])
        a, b = gen._linearise(x, np.zeros(2))
        exact = scipy.linalg.solve_discrete_are(a, b, q, r)
        guess = exact * (1.0 + 0.05 * rng.standard_normal((5, 5)))
        guess = 0.5 * (guess + guess.T)
        p_num, acl_num = newton_step(guess, a, b, q, r)
        p_gen, acl_gen = gen._newton_generated(guess, a, b, q, r)
        np.testing.assert_allclose(p_gen, p_num, rtol=0, atol=1e-12 * np.abs(p_num).max())
        np.testing.assert_allclose(acl_gen, acl_num, rtol=0, atol=1e-12)
        p = solve_dare(a, b, q, r, guess, gen._newton_generated)
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        residual = a.T @ p @ a - a.T @ p @ b @ k + q - p
        assert np.abs(residual).max() <= 1e-10 * np.abs(p).max()
    slow = 0.99999 * np.eye(5)  # B = 0: Acl = A, the series converges like 0.99999^j
    assert gen._newton_generated(np.eye(5), slow, np.zeros((5, 2)), q, r) is None
