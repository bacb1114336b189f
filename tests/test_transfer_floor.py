"""The transfer-floor benchmark: its arithmetic, its measurement and its refusals."""
import json

import pytest

from orchestrator.bench import transfer_floor as tf


def test_the_floor_share_is_the_c_layer_over_itself_plus_the_rest():
    """Per value and per call costs, summed over a step and divided by the FMUs, give the C layer's
    time per FMU and step; the floor is that over itself plus the FMU steps and the master."""
    fits = {"set": {"per_call_us": 2.0, "per_value_us": 0.05}, "get": {"per_call_us": 1.0, "per_value_us": 0.04}}
    bench = {"master": {"fmus": 4, "do_step_us_per_fmu_step": 30.0, "us_per_fmu_step": 5.0,
                        "transfer_share": 0.3, "transfer_us_per_fmu_step": 15.0}}
    out = tf.floor_share(fits, bench, sets=400, gets=200, calls={"set": 3, "get": 4})
    c_layer = (400 * 0.05 + 3 * 2.0 + 200 * 0.04 + 4 * 1.0) / 4  # 9.5 us per FMU and step
    assert out["c_layer_us_per_fmu_step"] == pytest.approx(c_layer)
    assert out["share_floor"] == pytest.approx(c_layer / (c_layer + 35.0))
    assert out["measured_share"] == 0.3


def test_the_paper_step_moves_the_values_the_bench_counts(built_fmus):
    """The values set and got in one step are the master section's ``values_per_step``; every
    FMU with inputs is set once and every one with outputs is read once."""
    sets, gets, calls = tf.paper_transfers(built_fmus)
    from orchestrator.bench.bench import hold_system
    from orchestrator.scenario import load_scenario

    system = hold_system(load_scenario("paper"), built_fmus)
    assert sets > gets > 0
    assert calls["get"] == len(system.components)  # (every component has a connected output)
    assert 0 < calls["set"] < len(system.components)  # (the planner has no connected input here)


@pytest.mark.slow
def test_the_c_layer_costs_time_per_value(built_fmus):
    """Through the binary a call costs more than our Python alone, and more values cost more."""
    result = tf.measure(built_fmus["HoldTorque"], repeat=200)
    for kind in ("set", "get"):
        rows = [r for r in result["rows"] if r["kind"] == kind]
        assert len(rows) >= 4 and all(r["binary_us"] > 0 and r["python_us"] > 0 for r in rows)
        assert rows[-1]["binary_us"] > rows[0]["binary_us"]
        assert result["c_layer"][kind]["per_value_us"] > 0


@pytest.mark.parametrize("content", ["not json", json.dumps({"controllers": {}})])
def test_a_file_that_is_no_bench_result_is_refused_in_one_line(tmp_path, capsys, content):
    bad = tmp_path / "bench.json"
    bad.write_text(content)
    assert tf.main(["--bench", str(bad), "--fmu-dir", str(tmp_path / "fmus")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a formation bench JSON" in err
    assert not (tmp_path / "fmus").exists()  # refused before building anything


def test_a_repeat_below_one_is_refused(tmp_path, capsys):
    assert tf.main(["--repeat", "0", "--fmu-dir", str(tmp_path / "fmus")]) == 2
    assert "--repeat" in capsys.readouterr().err
