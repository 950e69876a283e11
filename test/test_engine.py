"""The run engine (:mod:`hosm_ros.engine`): results against direct simulations, the
resumable results file, Ctrl-C, an existing Dask scheduler. Small workloads, no timing."""

import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from hosm_ros.cli import json_text
from hosm_ros.cli.sim import gains_path
from hosm_ros.core.batch import simulate_batch
from hosm_ros.core.closedloop import simulate
from hosm_ros.core.control import ControllerParams
from hosm_ros.core.errors import ParameterError
from hosm_ros.core.gains import load_gain_table
from hosm_ros.core.trajectory import Trajectory
from hosm_ros.engine import (
    Engine, ResultsFile, RunSet, Setup, bench_engine, extended_draws, make_chunks, parse_range, plant_runs,
)

DURATION = 0.2  # s per run
RUN_SET = RunSet(preset="paper", valve_range=(0.0, 0.0), delay_range=(0, 0), corners=False, draws=5, seed=3)


@pytest.fixture(scope="module")
def setup():
    # The controller hosm-sweep runs on the paper's plant: its check assumes that plant's ideal valves.
    return Setup(ControllerParams(valve_bandwidth=0.0, loop_delay=0), load_gain_table(gains_path("default")),
                 DURATION)


@pytest.fixture(scope="module")
def chunks(setup):
    return make_chunks(setup, plant_runs(RUN_SET, "siso"), size=2)


def canonical(rows: dict) -> dict:
    """Rows as JSON text (NaN == NaN), for comparisons."""
    return {key: json_text(row) for key, row in rows.items()}


def test_chunks_cover_the_runs_once_with_distinct_keys(chunks):
    runs = [r for c in chunks for r in c.runs]
    assert [len(c.runs) for c in chunks] == [2, 1, 2]
    assert len({key for key, _, _ in runs}) == 5
    assert [label for _, label, _ in runs] == [f"siso/monte carlo/{i:03d}" for i in range(5)]


@pytest.mark.parametrize("scheduler", ["processes", "local"])
def test_a_workers_refusal_reaches_the_client_naming_the_parameter(setup, scheduler):
    """simulate_batch refuses a negative duration in the worker; the client gets that
    ParameterError, name and message, back through pickle (Dask's and the pool's)."""
    bad = make_chunks(replace(setup, duration=-1.0), plant_runs(RUN_SET, "siso")[:1])
    with Engine(scheduler, workers=1, progress=False) as engine:
        with pytest.raises(ParameterError, match="^duration: ") as caught:
            engine.run(bad)
    assert caught.value.name == "duration" and "-1" in caught.value.message


def test_key_changes_with_what_the_run_depends_on(setup):
    label, plant = plant_runs(RUN_SET, "siso")[0]
    key = make_chunks(setup, [(label, plant)])[0].runs[0][0]
    for other_setup, other_plant in ((replace(setup, duration=0.3), plant),
                                     (replace(setup, controller=ControllerParams(alpha=500.0)), plant),
                                     (setup, replace(plant, seed=plant.seed + 1))):
        assert make_chunks(other_setup, [(label, other_plant)])[0].runs[0][0] != key


def test_process_pool_equals_direct_batches_and_the_scalar_loop(setup, chunks):
    with Engine("processes", workers=2, progress=False) as engine:
        rows, computed = engine.run(chunks)
    assert computed == 5 and len(rows) == 5
    for chunk in chunks:
        direct = simulate_batch([p for _, _, p in chunk.runs], setup.controller, setup.table, Trajectory(),
                                duration=DURATION)
        for (key, _, plant), metrics in zip(chunk.runs, direct.metrics):
            assert json_text({name: rows[key][name] for name in metrics.to_dict()}) == json_text(metrics.to_dict())
            scalar = simulate(plant, setup.controller, setup.table, Trajectory(), duration=DURATION).metrics
            assert rows[key]["max_error_m"] == pytest.approx(scalar.max_error_m, rel=1e-9)
            assert rows[key]["chattering_v"] == pytest.approx(scalar.chattering_v, rel=1e-9)


def test_resume_computes_only_the_missing_runs_and_equals_one_pass(tmp_path, chunks):
    whole = ResultsFile(tmp_path / "whole.jsonl")
    part = ResultsFile(tmp_path / "part.jsonl")
    with Engine("processes", workers=1, progress=False) as engine:
        uninterrupted, _ = engine.run(chunks, whole)
        _, first = engine.run(chunks[:1], part)
        with open(part.path, "a") as f:
            f.write('{"key": "torn')  # the write a kill cut short
        resumed, computed = engine.run(chunks, part)
        again, nothing = engine.run(chunks, part)
    assert first == len(chunks[0].runs) and computed == 5 - first and nothing == 0
    assert canonical(resumed) == canonical(uninterrupted) == canonical(again)
    assert canonical(part.load()) == canonical(whole.load())
    assert len(open(part.path).read().splitlines()) == 5


def test_results_file_not_of_runs_is_refused(tmp_path):
    path = tmp_path / "other.jsonl"
    path.write_text("[1, 2]\n")
    with pytest.raises(ParameterError, match="--results.*line 1"):
        ResultsFile(path).load()


def test_existing_dask_scheduler_and_local_cluster_equal_the_pool(setup, chunks, capsys):
    from dask.distributed import LocalCluster

    with Engine("processes", workers=2, progress=False) as engine:
        reference, _ = engine.run(chunks)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with Engine(cluster.scheduler_address, progress=False) as engine:
            remote, computed = engine.run(chunks)
    assert computed == 5 and canonical(remote) == canonical(reference)
    capsys.readouterr()
    timing = bench_engine(chunks[:1], workers=1, progress=False)
    assert timing["runs"] == len(chunks[0].runs) and timing["repeats"] == 1 and math.isfinite(timing["overhead"])
    assert "bench" not in capsys.readouterr().err  # no progress bar
    bench_engine(chunks[:1], workers=1)
    assert "bench local:" in capsys.readouterr().err


SWEEP_DRAWS = 4


def sweep_command(results, scheduler="local"):
    return [sys.executable, "-m", "hosm_ros.cli.sweep", "--plant", "paper", "--mode", "siso",
            "--draws", str(SWEEP_DRAWS), "--no-corners", "--duration", str(DURATION), "--chunk", "1",
            "--workers", "1", "--scheduler", scheduler, "--results", str(results), "--json"]


def test_ctrl_c_keeps_a_readable_file_and_the_same_command_resumes(tmp_path, setup):
    results = tmp_path / "sweep.jsonl"
    # SIGINT as the default action: a shell's background job would inherit it ignored.
    proc = subprocess.Popen(sweep_command(results), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    while not (results.exists() and results.read_text().count("\n") >= 1) and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    if proc.returncode == 0:
        pytest.skip("the sweep finished before the interrupt reached it")
    assert proc.returncode == 130, err
    assert f"runs kept in {results}" in err and "resumes" in err and "Traceback" not in err
    kept = ResultsFile(results).load()
    assert 1 <= len(kept) < SWEEP_DRAWS
    resumed = subprocess.run(sweep_command(results, "processes"), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    runs = {r["key"]: r for r in json.loads(resumed.stdout)["runs"]}
    assert canonical({k: kept[k] for k in kept}) == canonical({k: runs[k] for k in kept})
    run_set = replace(RUN_SET, draws=SWEEP_DRAWS, seed=1)
    with Engine("processes", workers=1, progress=False) as engine:
        direct, _ = engine.run(make_chunks(setup, plant_runs(run_set, "siso"), size=1))
    assert canonical(direct) == canonical(runs)


def test_extended_draws_are_reproducible_and_inside_their_ranges():
    draws = extended_draws(40, seed=5, valve_range=(50.0, 150.0), delay_range=(0, 2))
    assert draws == extended_draws(40, seed=5, valve_range=(50.0, 150.0), delay_range=(0, 2))
    assert all(50.0 <= d["valve_bandwidth"] <= 150.0 and d["delay"] in (0, 1, 2) for d in draws)
    assert {d["delay"] for d in draws} == {0, 1, 2}
    bench = plant_runs(RunSet(draws=3), "mimo")
    corners = [p for label, p in bench if "/corners/" in label]
    assert len(corners) == 32 and {(p.valve_bandwidth, p.delay) for p in corners} == {(100.0, 1)}  # the preset's
    hardest = plant_runs(RunSet(draws=0, corners_at="hardest"), "mimo")
    assert {(p.valve_bandwidth, p.delay) for _, p in hardest} == {(50.0, 2)}
    assert [label for label, _ in bench[-3:]] == [f"mimo/monte carlo/{i:03d}" for i in range(3)]
    assert all(p.valve_rate_limit > 0 for _, p in bench)  # the bench preset's


@pytest.mark.parametrize("text, kind, expected", [("50,150", float, (50.0, 150.0)), ("1", int, (1, 1))])
def test_parse_range(text, kind, expected):
    assert parse_range("--x", text, kind) == expected


@pytest.mark.parametrize("text", ["5,1", "a,b", "1,2,3", "-1,2"])
def test_parse_range_refuses(text):
    with pytest.raises(ParameterError, match="--x"):
        parse_range("--x", text)


@pytest.mark.parametrize("scheduler, workers, name", [("nowhere", 2, "--scheduler"), ("tcp://host", 2, "--scheduler"),
                                                      ("local", 0, "--workers")])
def test_engine_refuses_bad_settings(scheduler, workers, name):
    with pytest.raises(ParameterError, match=name):
        Engine(scheduler, workers)


def test_unreachable_scheduler_names_the_option(monkeypatch):
    monkeypatch.setattr("hosm_ros.engine.CONNECT_TIMEOUT", 1.0)
    with pytest.raises(ParameterError, match="--scheduler"):
        with Engine(f"tcp://127.0.0.1:{_free_port()}", progress=False):
            pass


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
