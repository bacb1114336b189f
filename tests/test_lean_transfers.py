"""Lean transfers (issue 18): a system connects only the inputs its controllers read, the
controller FMUs read preview rows beyond those as the last one, and a run with the lean
connections equals one with every preview sample connected, bit for bit."""
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controllers.interface import (MAX_NEIGHBOURS, PREVIEW, REF_SIGNALS, STATE_SIGNALS, moving_port,
                                   nb_plan_port, nb_plan_rows, plan_port, preview_used, ref_port)
from fmus.hold_fmu import HoldTorque
from orchestrator.cosim import system as system_module
from orchestrator.cosim.master import Master
from orchestrator.cosim.recorder import MemoryRecorder
from orchestrator.cosim.system import build_system, controller_name
from orchestrator.scenario import BUILTIN_DIR, Scenario, load_scenario, obstacle_instance, scenario_from_dict
from wmr.obstacles import STATE_SIGNALS as OBSTACLE_SIGNALS

FAKE = {m: Path(f"{m}.fmu") for m in ("Planner", "Robot", "FeedbackLinearization", "LinearMPC", "LaguerreMPC",
                                      "NonlinearMPC", "Obstacle")}
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _inputs_of(system, component):
    return [c.dst_var for c in system.connections if c.dst == component]


@pytest.mark.parametrize("horizon", [1, 10, PREVIEW - 2, PREVIEW - 1])
def test_preview_used_covers_the_rows_a_controller_reads(horizon):
    """Rows 0..N+1: own reference up to N + delay_steps, a neighbour's plan up to N + 1;
    never more than the preview holds."""
    assert preview_used(horizon) == min(horizon + 2, PREVIEW)


def test_the_paper_system_connects_only_the_preview_samples_and_neighbours_in_use():
    s = load_scenario("paper")
    used = preview_used(s.controller.horizon)
    assert used < PREVIEW
    system = build_system(s, FAKE)
    ctrl = controller_name(s.robots[0].name)
    inputs = set(_inputs_of(system, ctrl))
    assert {ref_port(sig, k) for sig in REF_SIGNALS for k in range(used)} <= inputs
    assert not any(ref_port(sig, k) in inputs for sig in REF_SIGNALS for k in range(used, PREVIEW))
    # Jacobi: every neighbour's plan is one sample old when read, rows 2..N+1
    assert {nb_plan_port(j, sig, k) for j in (0, 1) for sig in STATE_SIGNALS for k in range(2, used)} <= inputs
    assert not any(nb_plan_port(j, sig, k) in inputs for j in range(MAX_NEIGHBOURS) for sig in STATE_SIGNALS
                   for k in (0, 1, *range(used, PREVIEW)))
    assert not any(v.startswith("nb3_") for v in inputs)  # two neighbours: slot 3 unused
    # nothing reads a controller's plan rows 0 and 1, so the master does not read them either
    outputs = {c.src_var for c in system.connections if c.src == ctrl}
    assert not any(plan_port(sig, k) in outputs for sig in STATE_SIGNALS for k in (0, 1))
    assert {plan_port(sig, k) for sig in STATE_SIGNALS for k in range(2, used)} <= outputs


@pytest.mark.parametrize("horizon", [1, 4, 10, PREVIEW - 2, PREVIEW - 1])
def test_nb_plan_rows_are_those_the_formation_term_reads(horizon):
    """x_k of a plan a samples old uses its row a + k (k = 1..N, clamped to the preview): a in
    {0, 1} under Gauss-Seidel, 1 under Jacobi."""
    for min_age, ages in ((0, (0, 1)), (1, (1,))):
        read = {min(a + k, PREVIEW - 1) for a in ages for k in range(1, horizon + 1)}
        assert set(nb_plan_rows(horizon, min_age)) == read
    with pytest.raises(ValueError):
        nb_plan_rows(horizon, 2)


def test_gauss_seidel_connects_plan_row_1_too():
    s = _scenario(BUILTIN_DIR / "paper.toml", ("simulation", "stepping", "gauss-seidel"))
    used = preview_used(s.controller.horizon)
    inputs = set(_inputs_of(build_system(s, FAKE), controller_name(s.robots[0].name)))
    assert {nb_plan_port(j, sig, k) for j in (0, 1) for sig in STATE_SIGNALS for k in range(1, used)} <= inputs
    assert not any(nb_plan_port(j, sig, 0) in inputs for j in range(MAX_NEIGHBOURS) for sig in STATE_SIGNALS)


def _scenario(path: Path, *changes) -> Scenario:
    """The scenario file ``path`` with each (table, key, value) of ``changes`` set."""
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    for table, key, value in changes:
        doc.setdefault(table, {})[key] = value
    return scenario_from_dict(doc, path.name)


def test_without_the_formation_term_or_avoidance_no_neighbour_is_connected():
    s = _scenario(BUILTIN_DIR / "paper.toml", ("controller", "formation_cost", False),
                  ("controller", "avoidance", False))
    system = build_system(s, FAKE)
    for rs in s.robots:
        ctrl = controller_name(rs.name)
        assert not any(v.startswith("nb") for v in _inputs_of(system, ctrl))
        spec = next(c for c in system.components if c.name == ctrl)
        assert spec.parameters["n_neighbours"] == 0


def test_with_avoidance_the_neighbours_are_connected_without_the_formation_term():
    """Avoidance keeps each body clear of its neighbours' predicted positions: it reads them."""
    s = _scenario(BUILTIN_DIR / "paper.toml", ("controller", "formation_cost", False))
    assert system_module.avoiding(s)
    system = build_system(s, FAKE)
    used = preview_used(s.controller.horizon)
    for rs in s.robots:
        ctrl = controller_name(rs.name)
        inputs = set(_inputs_of(system, ctrl))
        assert {nb_plan_port(j, sig, k) for j in (0, 1) for sig in STATE_SIGNALS for k in range(2, used)} <= inputs
        spec = next(c for c in system.components if c.name == ctrl)
        assert spec.parameters["n_neighbours"] == len(s.robots) - 1


@pytest.mark.parametrize("avoidance", [True, False])
def test_every_moving_obstacle_is_wired_to_every_controller_when_avoiding(avoidance):
    """The corridor's two moving discs: with avoidance each one's every output reaches every
    controller's moving-obstacle inputs of its slot (n_moving of them in use); without, only the planner."""
    s = _scenario(EXAMPLES / "corridor.toml", ("controller", "avoidance", avoidance))
    moving = s.moving_obstacles()
    assert len(moving) == 2
    system = build_system(s, FAKE)
    for rs in s.robots:
        ctrl = controller_name(rs.name)
        wired = {(c.src, c.src_var, c.dst_var) for c in system.connections if c.dst == ctrl
                 and c.src.startswith("obstacle")}
        want = {(obstacle_instance(k), sig, moving_port(j, sig)) for j, (k, _) in enumerate(moving)
                for sig, _, _ in OBSTACLE_SIGNALS}
        assert wired == (want if avoidance else set())
        spec = next(c for c in system.components if c.name == ctrl)
        assert spec.parameters.get("n_moving", 0) == (len(moving) if avoidance else 0)
    to_planner = {(c.src, c.src_var) for c in system.connections if c.dst == "planner" and c.src.startswith("obstacle")}
    assert to_planner == {(obstacle_instance(k), sig) for k, _ in moving for sig, _, _ in OBSTACLE_SIGNALS}


def test_controller_fmu_reads_preview_rows_beyond_those_in_use_as_the_last_one():
    """Whatever a host sets in the rows after preview_used(horizon), the controller sees
    the last used row there: a host that connects every sample and the lean system agree."""
    s = HoldTorque(instance_name="c", resources=None)
    vr = {v.name: k for k, v in s.vars.items()}
    horizon = 4
    used = preview_used(horizon)
    s.enter_initialization_mode()
    s.set_integer([vr["horizon"], vr["n_neighbours"]], [horizon, 2])
    s.exit_initialization_mode()
    refs = [vr[ref_port(sig, k)] for sig in REF_SIGNALS for k in range(PREVIEW)]
    plans = [vr[nb_plan_port(j, sig, k)] for j in (0, 1) for sig in STATE_SIGNALS for k in range(PREVIEW)]
    rng = np.random.default_rng(18)
    s.set_real(refs + plans, rng.normal(size=len(refs) + len(plans)).tolist())
    assert not s._pending
    inp = s.inputs(0.0)
    ref = np.array(s.get_real(refs)).reshape(len(REF_SIGNALS), PREVIEW).T
    plan = np.array(s.get_real(plans)).reshape(2, len(STATE_SIGNALS), PREVIEW).transpose(0, 2, 1)
    np.testing.assert_array_equal(inp.ref[:used], ref[:used])
    np.testing.assert_array_equal(inp.ref[used:], np.repeat(ref[used - 1:used], PREVIEW - used, axis=0))
    np.testing.assert_array_equal(inp.nb_plan[:, :used], plan[:, :used])
    np.testing.assert_array_equal(inp.nb_plan[:, used:], np.repeat(plan[:, used - 1:used], PREVIEW - used, axis=1))


def test_set_real_takes_ints_and_numpy_floats_like_floats():
    """The packed fast path and NumPy's conversion store the same doubles."""
    s = HoldTorque(instance_name="c", resources=None)
    vr = {v.name: k for k, v in s.vars.items()}
    vrs = [vr[ref_port("x", k)] for k in range(3)]
    s.set_real(vrs, [1, np.float64(0.1), 2.5])
    assert s.get_real(vrs) == [1.0, 0.1, 2.5] and not s._pending


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("kind, stepping", [("nmpc", "jacobi"), ("fl", "gauss-seidel"), ("mpc", "jacobi")])
def test_lean_connections_give_the_run_of_full_connections_bit_for_bit(built_fmus, monkeypatch, kind, stepping):
    s = load_scenario("paper").with_overrides(controller_kind=kind, stop_time=4.0)
    s = replace(s, simulation=replace(s.simulation, stepping=stepping))
    lean = build_system(s, built_fmus)
    monkeypatch.setattr(system_module, "preview_used", lambda horizon: PREVIEW)
    monkeypatch.setattr(system_module, "nb_plan_rows", lambda horizon, min_age=0: range(PREVIEW))
    full = build_system(s, built_fmus)
    assert len(full.connections) > len(lean.connections)
    runs = []
    for system in (lean, full):
        rec = MemoryRecorder()
        Master(system.components, system.connections, s.simulation.step_size, 4.0, stepping=stepping,
               order=system.order, record=system.record).run(rec)
        runs.append(dict(zip(rec.columns, rec.data.T)))
    compared = [c for c in runs[0] if not c.endswith("solve_time")]  # (the full run exports more)
    assert len(compared) > 50 and len(runs[0]["time"]) == 81
    for column in compared:
        np.testing.assert_array_equal(runs[0][column], runs[1][column], err_msg=column)
