"""``hosm-sweep`` on the run engine: its table, its JSON, its controller options, bad options.
Small workloads (the paper plant, a few short runs), no timing."""

import json

import pytest

from hosm_ros.cli import sweep
from hosm_ros.core.control import ControllerParams

SMALL = ["--plant", "paper", "--mode", "siso", "--draws", "2", "--no-corners", "--duration", "0.2",
         "--scheduler", "processes", "--workers", "1", "--no-progress"]


def test_table_has_the_metrics_per_set(capsys):
    assert sweep.main(SMALL) == 0
    out = capsys.readouterr().out
    c = ControllerParams()
    # The header names every knob of the law and of the source, with its unit.
    assert "plant paper" in out and (f"siso: implicit (h={c.implicit_horizon * 1e3:g} ms) law, alpha={c.alpha:g} "
                                     f"m/s^3, acceleration model {c.model_cutoff:g} Hz, epsilon 30 ms") in out
    for head in ("runs", "diverged", "worst err", "median err", "chattering", "reversals", "travel"):
        assert head in out
    assert "siso  monte carlo" in out


def test_controller_options_reach_the_runs(capsys):
    argv = SMALL + ["--law", "implicit", "--implicit-horizon", "0.002", "--acceleration", "levant",
                    "--levant-lipschitz", "300", "--alpha", "400", "--force", "--json"]
    assert sweep.main(argv) in (0, 1)
    report = json.loads(capsys.readouterr().out)
    c = report["settings"]["controllers"]["siso"]
    assert (c["law"], c["implicit_horizon"], c["acceleration_source"], c["levant_lipschitz"], c["alpha"]) == \
        ("implicit", 0.002, "levant", 300.0, 400.0)
    assert len(report["runs"]) == 2 and report["summary"][0]["runs"] == 2
    assert report["settings"]["run_set"]["valve_range"] == [0.0, 0.0]


def test_bench_plant_is_the_default_and_its_draws_run(capsys):
    argv = ["--mode", "mimo", "--draws", "2", "--no-corners", "--duration", "0.2", "--scheduler", "processes",
            "--workers", "1", "--no-progress", "--json"]
    assert sweep.main(argv) in (0, 1)
    report = json.loads(capsys.readouterr().out)
    assert report["settings"]["run_set"]["preset"] == "bench"
    assert report["settings"]["run_set"]["valve_range"] == [50.0, 150.0]
    assert len(report["runs"]) == 2 and all(r["spool_travel_v"] > 0 for r in report["runs"])


def test_modes_and_default_controller():
    args = sweep.build_parser().parse_args([])
    controllers = sweep.controllers_from_args(args)
    assert list(controllers) == ["siso", "mimo"]
    assert controllers["mimo"][0] == ControllerParams(mode="mimo")
    assert controllers["siso"][1].epsilon == 0.03  # gains_default.csv


@pytest.mark.parametrize("argv, name", [
    (["--scheduler", "udp://x:1"], "--scheduler"),
    (["--workers", "0"], "--workers"),
    (["--chunk", "0"], "--chunk"),
    (["--valve-range", "150,50"], "--valve-range"),
    (["--valve-range", "0,100"], "--valve-range"),
    (["--delay-range", "one"], "--delay-range"),
    (["--draws", "-1"], "--draws"),
    (["--draws", "0", "--no-corners"], "--draws"),
    (["--duration", "0"], "--duration"),
    (["--seed", "-1"], "--seed"),
    (["--tuning", "/nonexistent/tuning.yaml"], "--tuning"),
    (["--implicit-horizon", "1e-5"], "--implicit-horizon"),
    (["--alpha", "-1"], "--alpha"),
    (["--alpha2", "0"], "--alpha2"),
    (["--levant-lipschitz", "0"], "--levant-lipschitz"),
])
def test_bad_option_exits_2_naming_it(argv, name, capsys):
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err
    assert f"hosm-sweep: error: {name}" in err and "Traceback" not in err
