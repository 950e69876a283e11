"""``hosm-tune``: the winner of a tiny search against a direct evaluation, the files it
writes, the refinement's determinism, bad options. Small workloads, no timing."""

import random
from dataclasses import replace

import numpy as np
import pytest
import yaml

from hosm_ros.cli import sweep, tune
from hosm_ros.core.batch import simulate_batch
from hosm_ros.core.control import PAPER_LAW, ControllerParams
from hosm_ros.core.gains import PRESETS, compute_gain_table, load_gain_table
from hosm_ros.core.plant import plant_preset
from hosm_ros.core.trajectory import Trajectory
from hosm_ros.engine import RunSet, plant_runs
from hosm_ros.paths import config_file

DURATION = 0.2  # s per run


def EXPLICIT(**fields) -> ControllerParams:
    """The controller TINY searches around: the explicit law with the backward difference."""
    return ControllerParams(law="explicit", acceleration_source="derivative", **fields)


# Without the paper-model bound, screened on the first draws.
TINY = ["--plant", "paper", "--mode", "siso", "--no-corners", "--draws", "2", "--screen-draws", "2",
        "--laws", "explicit", "--sources", "derivative", "--refine", "0", "--duration", str(DURATION),
        "--scheduler", "processes", "--workers", "1", "--no-progress", "--paper-ratio", "0", "--screen", "first"]


def direct_metrics(epsilon: float, controller: ControllerParams, plants) -> list:
    """The metrics of ``controller`` with the table of ``epsilon`` on ``plants``, by simulate_batch alone."""
    p = PRESETS["default"]
    table = compute_gain_table(3, p["Q"], p["t_F"], epsilon)
    return simulate_batch(list(plants), controller, table, Trajectory(), duration=DURATION).metrics


def tiny_draws(draws: int) -> list:
    """The plants of TINY's runs (its first ``draws`` draws)."""
    runs = plant_runs(RunSet(preset="paper", valve_range=(0.0, 0.0), delay_range=(0, 0), corners=False, draws=draws,
                             seed=1), "siso")
    return [plant for _, plant in runs]


def direct_cost(epsilon: float, alpha: float, draws: int = 2) -> float:
    """m, the worst max error of a candidate on TINY's runs (or the first ``draws``), by
    simulate_batch alone."""
    return max(m.max_error_m for m in direct_metrics(epsilon, EXPLICIT(alpha=alpha), tiny_draws(draws)))


def test_tiny_search_picks_the_directly_best_candidate_and_writes_its_files(tmp_path, capsys):
    argv = TINY + ["--epsilons", "0.05,0.08", "--gain-factors", "0.5,1", "--max-chattering", "100",
                   "--out", str(tmp_path)]
    assert tune.main(argv) == 0
    out = capsys.readouterr().out
    alpha = ControllerParams().alpha
    costs = {(eps, f * alpha): direct_cost(eps, f * alpha) for eps in (0.05, 0.08) for f in (0.5, 1.0)}
    (eps, best_alpha), best = min(costs.items(), key=lambda item: item[1])
    doc = yaml.safe_load((tmp_path / "tuning_siso.yaml").read_text())
    params = doc["controller"]["ros__parameters"]
    assert params["alpha"] == best_alpha and params["law"] == "explicit"
    assert params["acceleration_source"] == "derivative" and params["mode"] == "siso"
    assert load_gain_table(params["gains_file"]).epsilon == eps
    assert f"cost {best * 1e3:.3f} mm" in out and "winner: explicit, derivative" in out
    # The file names the command that wrote it, without the options of where the runs went.
    command = (tmp_path / "tuning_siso.yaml").read_text().splitlines()[1]
    assert command.startswith("# hosm-tune --plant paper --mode siso") and "--epsilons 0.05,0.08" in command
    assert "--out" not in command and "--scheduler" not in command and "--no-progress" not in command
    controller, gains = tune.read_tuning(tmp_path / "tuning_siso.yaml")
    assert controller == EXPLICIT(alpha=best_alpha) and gains == params["gains_file"]
    # hosm-sweep runs the tuning it wrote.
    assert sweep.main(["--tuning", str(tmp_path / "tuning_siso.yaml"), "--plant", "paper", "--draws", "2",
                       "--no-corners", "--duration", str(DURATION), "--scheduler", "processes", "--workers", "1",
                       "--no-progress", "--json"]) == 0
    report = yaml.safe_load(capsys.readouterr().out)  # JSON is YAML
    assert report["settings"]["controllers"]["siso"]["alpha"] == best_alpha
    assert report["summary"][0]["worst_max_error_m"] == pytest.approx(best, rel=1e-12)


def test_the_winner_is_the_finalist_best_on_the_full_set(tmp_path, capsys):
    """Screened on one draw, verified on three: the winner is the best of the finalists on
    the full set (here all four candidates are finalists), not the best of the screen."""
    assert tune.FINALISTS >= 4
    argv = [a for a in TINY]
    argv[argv.index("--draws") + 1], argv[argv.index("--screen-draws") + 1] = "3", "1"
    argv += ["--epsilons", "0.05,0.08", "--gain-factors", "0.5,1", "--max-chattering", "100", "--out", str(tmp_path)]
    assert tune.main(argv) == 0
    out = capsys.readouterr().out
    alpha = ControllerParams().alpha
    full = {(eps, f * alpha): direct_cost(eps, f * alpha, draws=3) for eps in (0.05, 0.08) for f in (0.5, 1.0)}
    screen = {key: direct_cost(*key, draws=1) for key in full}
    assert min(screen, key=screen.get) != min(full, key=full.get)  # the case the verification is for
    (eps, best_alpha), best = min(full.items(), key=lambda item: item[1])
    params = yaml.safe_load((tmp_path / "tuning_siso.yaml").read_text())["controller"]["ros__parameters"]
    assert (load_gain_table(params["gains_file"]).epsilon, params["alpha"]) == (eps, best_alpha)
    assert f"verification on the full set: cost {best * 1e3:.3f} mm" in out
    assert "the 4 best, on the full set:" in out


def test_both_modes_are_searched_jointly_for_the_smallest_share_of_the_papers_figures(tmp_path, capsys):
    """--mode both: each point of the grid is one epsilon and gain factor for both modes; the
    winner minimizes the larger of SISO's worst error over 1.38 mm and MIMO's over 1.84 mm."""
    argv = [a if a != "siso" else "both" for a in TINY]
    argv += ["--epsilons", "0.05,0.08", "--gain-factors", "0.5,1", "--max-chattering", "100", "--out", str(tmp_path)]
    assert tune.main(argv) == 0
    out = capsys.readouterr().out
    c = ControllerParams()
    cost = {}
    for eps in (0.05, 0.08):
        for f in (0.5, 1.0):
            mimo = max(m.max_error_m for m in direct_metrics(eps, EXPLICIT(mode="mimo", alpha_1=f * c.alpha_1),
                                                              tiny_draws(2)))
            cost[eps, f] = max(direct_cost(eps, f * c.alpha) / 1.38e-3, mimo / 1.84e-3)
    (eps, f), best = min(cost.items(), key=lambda item: item[1])
    siso, mimo = (yaml.safe_load((tmp_path / f"tuning_{m}.yaml").read_text())["controller"]["ros__parameters"]
                  for m in ("siso", "mimo"))
    assert (siso["alpha"], mimo["alpha_1"]) == (f * c.alpha, f * c.alpha_1)
    assert load_gain_table(siso["gains_file"]).epsilon == load_gain_table(mimo["gains_file"]).epsilon == eps
    assert f"verification on the full set: cost {best:.3f}" in out


def test_yaml_names_are_controller_node_parameters(tmp_path):
    from hosm_ros.nodes.controller import SPECS

    candidate = tune.grid("mimo", ("implicit",), ("model",), (0.02,), (1.0,))[0]
    p = PRESETS["default"]
    table_path, path = tune.write_tuning(tmp_path, candidate, compute_gain_table(3, p["Q"], p["t_F"], 0.02))
    params = yaml.safe_load(path.read_text())["controller"]["ros__parameters"]
    assert set(params) <= {spec.name for spec in SPECS}
    assert {"law", "implicit_horizon", "pressure_horizon", "acceleration_source", "model_cutoff", "alpha_1",
            "alpha_2", "gains_file"} <= set(params)
    assert tune.read_tuning(path) == (candidate.controller, str(table_path.resolve()))


def test_a_winner_at_the_default_epsilon_names_the_shipped_table_and_writes_no_copy(tmp_path):
    candidate = tune.grid("siso", ("implicit",), ("model",), (PRESETS["default"]["epsilon"],), (1.0,))[0]
    shipped = load_gain_table(config_file("gains_default.csv"))
    (path,) = tune.write_tuning(tmp_path, candidate, shipped)
    assert sorted(tmp_path.iterdir()) == [path]
    controller, gains = tune.read_tuning(path)
    assert controller == candidate.controller and gains == str(config_file("gains_default.csv"))


def test_the_paper_model_bound_picks_the_best_of_the_quiet_and_accurate(tmp_path, capsys):
    """With --paper-ratio, a candidate counts only if, on the paper's model, it is as accurate as
    the paper's law and RATIO times quieter (seed means), both laws run here by simulate_batch."""
    ratio, seeds = 1.5, 2
    argv = TINY + ["--epsilons", "0.05,0.08", "--gain-factors", "0.5,1", "--max-chattering", "100",
                   "--paper-ratio", str(ratio), "--paper-seeds", str(seeds), "--out", str(tmp_path)]
    assert tune.main(argv) == 0
    out = capsys.readouterr().out
    papers = [replace(plant_preset("paper", noise=True), seed=i) for i in range(seeds)]
    ref = direct_metrics(0.03, ControllerParams(**PAPER_LAW), papers)
    ref_error, ref_chattering = np.mean([m.max_error_m for m in ref]), np.mean([m.chattering_v for m in ref])
    alpha = ControllerParams().alpha
    bench, feasible = {}, {}
    for eps in (0.05, 0.08):
        for f in (0.5, 1.0):
            bench[eps, f * alpha] = direct_cost(eps, f * alpha)
            paper = direct_metrics(eps, EXPLICIT(alpha=f * alpha), papers)
            feasible[eps, f * alpha] = (np.mean([m.chattering_v for m in paper]) <= ref_chattering / ratio
                                        and np.mean([m.max_error_m for m in paper]) <= ref_error)
    best = min(bench, key=bench.get)
    quiet = min((k for k in bench if feasible[k]), key=bench.get)
    assert quiet != best and not all(feasible.values())  # the bound decides here
    params = yaml.safe_load((tmp_path / "tuning_siso.yaml").read_text())["controller"]["ros__parameters"]
    assert (load_gain_table(params["gains_file"]).epsilon, params["alpha"]) == quiet
    assert (f"mean max error <= {ref_error * 1e3:.3f} mm and mean chattering <= {ref_chattering / ratio:.2f} V"
            in out)


def test_the_hardest_screen_is_the_draws_of_the_bases_largest_errors(tmp_path, capsys):
    base = tune.grid("siso", ("explicit",), ("derivative",), (0.05,), (0.5,))[0]
    p = PRESETS["default"]
    *_, base_file = tune.write_tuning(tmp_path / "base", base, compute_gain_table(3, p["Q"], p["t_F"], 0.05))
    draws, screened = 4, 2
    argv = TINY + ["--draws", str(draws), "--screen-draws", str(screened), "--screen", "hardest",
                   "--base", str(base_file), "--epsilons", "0.08", "--gain-factors", "1", "--max-chattering", "100",
                   "--out", str(tmp_path), "--json"]
    assert tune.main(argv) == 0
    report = yaml.safe_load(capsys.readouterr().out)["siso"]
    errors = [m.max_error_m for m in direct_metrics(0.05, base.controller, tiny_draws(draws))]
    hardest = sorted(sorted(range(draws), key=errors.__getitem__)[-screened:])
    assert report["screen"] == [f"siso/monte carlo/{i:03d}" for i in hardest]
    assert hardest != list(range(screened))  # not the first draws
    assert report["verification"][-1]["runs"] == draws


def test_held_knobs_stay_at_the_parents():
    parents = [(c,) for c in tune.grid("mimo", ("implicit",), ("model",), (0.03, 0.05), (1.0,))]
    hold = ("epsilon", "implicit_horizon", "model_cutoff")
    out = tune.refine(parents, 8, random.Random(2), set(parents), hold)
    assert len(out) == 8
    for (c,) in out:
        (parent,) = next(p for p in parents if p[0].epsilon == c.epsilon)
        assert all(getattr(c.controller, n) == getattr(parent.controller, n) for n in hold[1:])
        assert any(getattr(c.controller, n) != getattr(parent.controller, n)
                   for n in ("alpha_1", "alpha_2", "pressure_horizon"))


def test_no_feasible_candidate_writes_nothing_and_exits_1(tmp_path, capsys):
    assert tune.main(TINY + ["--epsilons", "0.03", "--gain-factors", "1", "--max-chattering", "0.001",
                             "--out", str(tmp_path)]) == 1
    assert "nothing written" in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_refinement_is_deterministic_from_the_seed_and_stays_in_range():
    parents = [(c,) for c in tune.grid("mimo", ("implicit",), ("levant", "derivative"), (0.03,), (1.0,))]
    a = tune.refine(parents, 8, random.Random(4), set(parents))
    assert a == tune.refine(parents, 8, random.Random(4), set(parents))
    assert a != tune.refine(parents, 8, random.Random(5), set(parents))
    assert len(a) == 8 and not set(a) & set(parents)
    for (c,) in a:
        (ref,) = parents[0] if c.controller.acceleration_source == "levant" else parents[1]
        assert c.controller.sampling_period <= c.epsilon <= 0.03 * tune.SPREAD + 1e-4
        for name in ref.knobs():
            ratio = getattr(c.controller, name) / getattr(ref.controller, name)
            assert 1 / tune.SPREAD - 1e-3 <= ratio <= tune.SPREAD + 1e-3
        assert c.controller.implicit_horizon >= c.controller.sampling_period


def test_a_joint_refinement_gives_both_modes_the_same_shared_knobs():
    """Both modes' controllers read one implicit_horizon and one model_cutoff: a joint draws
    them once, and each mode's own gains apart."""
    parents = list(zip(*(tune.grid(m, ("implicit",), ("model",), (0.03,), (0.5, 1.0)) for m in ("siso", "mimo"))))
    out = tune.refine(parents, 8, random.Random(3), set(parents))
    assert len(out) == 8
    for siso, mimo in out:
        assert siso.controller.mode == "siso" and mimo.controller.mode == "mimo" and siso.epsilon == mimo.epsilon
        for name in tune.SHARED_KNOBS + ("law", "acceleration_source"):
            assert getattr(siso.controller, name) == getattr(mimo.controller, name), name
        parent = next(p for p in parents if p[0].controller.alpha / siso.controller.alpha < tune.SPREAD + 1e-3
                      and siso.controller.alpha / p[0].controller.alpha < tune.SPREAD + 1e-3)
        assert siso.controller.alpha_1 == parent[0].controller.alpha_1  # a MIMO gain: not SISO's to vary
    assert len({(s.controller.alpha / p.controller.alpha) for (s, p) in out}) > 1


def test_cost_is_worst_error_under_the_bound_and_infinite_above():
    candidate = tune.grid("siso", ("explicit",), ("derivative",), (0.03,), (1.0,))[0]
    row = {"key": "k", "label": "siso/monte carlo/000", "diverged": False, "within_limits": True,
           "max_error_m": 1e-4, "rest_max_error_m": 1e-5, "pressure_error_max_pa": np.nan, "chattering_v": 1.0,
           "spool_reversals_per_s": 1.0, "spool_travel_v": 1.0}
    worse = {**row, "key": "j", "max_error_m": 3e-4, "chattering_v": 3.0}
    assert tune.score(candidate, [row, worse], 2.0).cost == 3e-4  # median chattering 2.0 V
    over = tune.score(candidate, [worse], 2.0)
    assert over.cost == np.inf and over.excess == pytest.approx(0.5)
    assert tune.score(candidate, [{**row, "diverged": True}], 2.0).excess == 1.0
    # The paper-model target: the paper's law's 0.2 mm and 8 V / 4, on seed means of the paper rows only.
    target = tune.PaperTarget(tune.PaperFigures(2, 0, 2e-4, 8.0), 4.0)
    paper = {**row, "key": "p", "label": "siso/paper model/000", "max_error_m": 1e-4, "chattering_v": 1.5}
    assert tune.score(candidate, [row, paper], 2.0, target).cost == 1e-4
    loud = tune.score(candidate, [row, paper, {**paper, "key": "q", "chattering_v": 3.5}], 2.0, target)
    assert loud.cost == np.inf and loud.excess == pytest.approx(0.25) and loud.paper.chattering_v == 2.5
    coarse = tune.score(candidate, [row, {**paper, "max_error_m": 3e-4}], 2.0, target)
    assert coarse.cost == np.inf and coarse.excess == pytest.approx(0.5)
    # The hardest corners: their worst max error within the bound, or no cost.
    hard = {**row, "key": "h", "label": "siso/hardest corners/000", "max_error_m": 3e-3}
    assert tune.score(candidate, [row, hard], 2.0, stress_bound=4e-3).cost == 1e-4  # not the cost's runs
    assert tune.score(candidate, [row, hard], 2.0, stress_bound=4e-3).stress_worst_m == 3e-3
    over = tune.score(candidate, [row, hard], 2.0, stress_bound=2e-3)
    assert over.cost == np.inf and over.excess == pytest.approx(0.5)
    assert tune.score(candidate, [row, {**hard, "diverged": True}], 2.0, stress_bound=4e-3).excess == np.inf


def test_the_hardest_corners_are_the_table1_corners_at_the_slowest_valve_and_longest_delay():
    runs = tune.stress_runs(RunSet(), "mimo")
    corners = plant_runs(RunSet(draws=0), "mimo")
    assert [label for label, _ in runs] == [f"mimo/hardest corners/{i:03d}" for i in range(32)]
    for (_, hard), (_, corner) in zip(runs, corners):
        assert (hard.valve_bandwidth, hard.delay) == (50.0, 2) != (corner.valve_bandwidth, corner.delay)
        assert replace(hard, valve_bandwidth=corner.valve_bandwidth, delay=corner.delay) == corner
    # None where the set's corners are there already, or the ranges add nothing to the preset.
    assert tune.stress_runs(RunSet(corners_at="hardest"), "siso") == []
    assert tune.stress_runs(RunSet(preset="paper", valve_range=(0.0, 0.0), delay_range=(0, 0)), "siso") == []


@pytest.mark.parametrize("argv, name", [
    (["--epsilons", "0.2"], "--epsilons"),
    (["--epsilons", "x"], "--epsilons"),
    (["--laws", "sometimes"], "--laws"),
    (["--sources", "truth"], "--sources"),
    (["--gain-factors", "0"], "--gain-factors"),
    (["--screen-draws", "-1"], "--screen-draws"),
    (["--refine", "-1"], "--refine"),
    (["--max-chattering", "0"], "--max-chattering"),
    (["--paper-ratio", "-1"], "--paper-ratio"),
    (["--paper-seeds", "0"], "--paper-seeds"),
    (["--stress-error", "-1"], "--stress-error"),
    (["--alpha1", "-3"], "--alpha1"),
    (["--hold", "epsilon,beta"], "--hold"),
    (["--base", "/nonexistent/tuning.yaml"], "--base"),
    (["--valve-range", "0,100"], "--valve-range"),
    (["--delay-range", "2,1"], "--delay-range"),
    (["--scheduler", "elsewhere"], "--scheduler"),
    (["--workers", "0"], "--workers"),
    (["--chunk", "0"], "--chunk"),
    (["--bench-engine", "--bench-repeats", "0"], "--bench-repeats"),
    (["--mode", "siso", "--laws", "explicit", "--sources", "derivative", "--epsilons", "0.03",
      "--gain-factors", "1", "--bench-engine"], "--bench-engine"),
])
def test_bad_option_exits_2_naming_it(argv, name, capsys):
    assert tune.main(argv) == 2
    err = capsys.readouterr().err
    assert f"hosm-tune: error: {name}" in err and "Traceback" not in err



@pytest.mark.parametrize("mode", ["siso", "mimo"])
def test_the_shipped_defaults_are_the_tuning_hosm_tune_chose(mode):
    """config/tuning_<mode>.yaml is what hosm-tune wrote (docs/tuning.md has the commands and
    their reports); the controller's defaults, and config/hosm.yaml with them, are that tuning."""
    path = config_file(f"tuning_{mode}.yaml")
    controller, gains = tune.read_tuning(path)
    assert controller == ControllerParams(mode=mode)
    assert gains == str(config_file("gains_default.csv"))
    assert path.read_text().startswith("# hosm-tune: ")
