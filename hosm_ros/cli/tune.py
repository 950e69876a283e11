"""``hosm-tune``: search the controller's tuning for a stated plant range, on the run engine.

What is searched, per mode: epsilon (a gain table of the default preset's Q
and t_F per candidate), the position gain (alpha SISO, alpha_1 MIMO) and, in
refinement, alpha_2 and pressure_horizon (MIMO), the law (explicit or
implicit) and its implicit_horizon, the acceleration source and its constant
(acceleration_cutoff of ``filtered``, levant_lipschitz of ``levant``,
model_cutoff of ``model``; ``derivative`` has none).

``--mode both`` searches both modes jointly: the controller has one
implicit_horizon, one observer and one source for both, so each point of the
search is a SISO and a MIMO candidate with the same epsilon, law, source and
shared knobs (:data:`SHARED_KNOBS`), and its own gains each. Tuned apart, the
modes want different shared knobs (around the shipped tuning: SISO a 21 ms
horizon and an 88 Hz observer, MIMO, 5x quieter, 14 ms and 58 Hz; each
loses the other's target there), and no default could be both.

The plants: the extended Table 1 of :mod:`hosm_ros.engine` for the stated
``--valve-range``, ``--delay-range`` and ``--noise`` (corners at the preset's
valve and delay, or ``--corners-at hardest``, and Monte Carlo draws of all seven
parameters).

The cost, minimized: the worst max error over the runs (m), provided

- no run diverged and the median chattering (mean |du| of the command, over
  the runs) is at most ``--max-chattering``;
- on the paper's model (``--paper-seeds`` noise seeds 0, 1, ... of the
  ``paper`` preset, the runs of ``hosm-sim --plant paper --seeds 16``), the
  candidate is as accurate as the paper's law (``PAPER_LAW``, the default
  table) and ``--paper-ratio`` times quieter: its seed-mean max error at most
  the paper's law's, its seed-mean chattering at most the paper's law's
  divided by the ratio (4 by default; 0 leaves this out). The paper's law is
  run on the same seeds in the same run;

- with a valve range or a delay range beyond the preset's, the 32 corners at
  the slowest valve and the longest delay (``hosm-sweep --corners-at
  hardest``) hold within ``--stress-error`` times the paper's bench figure
  (2 by default: 2.76 mm SISO, 3.68 mm MIMO): with them as the only limit, a
  lower switching gain wins on the preset's corners and the draws and loses
  the light load at those corners (SISO alpha 390: 69 mm there, alpha 520:
  2.5 mm);

otherwise infinite. A joint search's cost is the larger of each mode's cost
over its paper's bench figure (SISO 1.38 mm, MIMO 1.84 mm: below 1, both are
within the paper's bench), infinite if either is. Among infinite costs the
candidate that violates least ranks first (diverged runs plus the relative
excesses), so that a search with no feasible candidate still says which came
closest.

The search, deterministic from ``--seed``:

1. grid: every law of ``--laws`` x source of ``--sources`` x epsilon of
   ``--epsilons`` x factor of ``--gain-factors`` on the base's position
   gain, the other knobs at the base's: the shipped defaults
   (``ControllerParams()``) or ``--base FILE`` (a tuning YAML), its gains
   replaced by ``--alpha``, ``--alpha1``, ``--alpha2`` if given;
2. refinement: ``--refine`` candidates, each around one of the 4 best so
   far in turn, every continuous knob of it (epsilon, position gain,
   alpha_2 and pressure_horizon (MIMO), implicit_horizon, the source's
   constant) but those of ``--hold`` multiplied by a factor log-uniform in
   [1/1.5, 1.5] (epsilon to 0.1 ms, the others to 4 significant digits;
   epsilon and the horizons at least one period);
3. verification: the :data:`FINALISTS` best of the reduced set on the full set; the
   winner is the one of lowest cost there. (The first eight draws did not show every
   hard plant: around the 18 ms / 80 Hz tuning, the best SISO candidate of such a
   screen, 0.64 mm there, diverged on 2 of the 200 draws, and the best MIMO one went
   from 1.17 to 1.87 mm; hence the hardest screen.)

Stages 1 and 2 evaluate each candidate on a reduced set, the screen: the
corners and ``--screen-draws`` draws of the full set (runs the verification
then reuses), with ``--screen hardest`` (the default) the draws on which the
base had its largest max errors (the base is run on the full set first; hard
plants are hard for every tuning: a light load on a slow valve with two
periods of delay), with ``--screen first`` the first draws. A candidate whose
gain table the controller refuses (the sampled loop's holdability check) is
skipped. The winner's ROS 2 parameter file for the controller node goes to
``--out`` as ``tuning_<mode>.yaml``, with its gain table
``gains_tuned_<mode>.csv`` (or the shipped ``gains_default.csv`` when the
winner's epsilon is the default's: the search runs that file)
(``controller --ros-args --params-file config/tuning_siso.yaml``;
``hosm-sweep --tuning`` reads it too).

``--bench-engine`` runs the grid stage's workload (at least 1000 runs) on a
LocalCluster and on a process pool, both with ``--workers``, alternated
``--bench-repeats`` times, and prints Dask's overhead (shortest against
shortest); it tunes nothing.

Example::

    hosm-tune                                   # both modes jointly: bench plant, 50-150 Hz, 0-2 periods
    hosm-tune --mode siso                       # SISO alone
    hosm-tune --mode mimo --valve-range 80,150 --delay-range 1 --results mimo-tune.jsonl
    hosm-tune --base config/tuning_mimo.yaml --hold epsilon --refine 32   # around a tuning file
    hosm-tune --bench-engine --duration 1
"""

from __future__ import annotations

import argparse
import math
import os
import random
import shlex
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import yaml

from ..core.control import ACCELERATION_SOURCES, LAWS, PAPER_LAW, ControllerParams, SlidingModeController
from ..core.errors import HosmError, ParameterError
from ..core.gains import PRESETS, GainTable, compute_gain_table, load_gain_table, save_gain_table
from ..core.nominal import fit_nominal_model
from ..core.plant import plant_preset
from ..engine import (
    Engine, ResultsFile, RunSet, SetSummary, Setup, add_engine_arguments, add_run_set_arguments,
    bench_engine, engine_from_args, format_summary, make_chunks, plant_runs, run_set_from_args,
    interrupted, summaries_by_set, summarize,
)
from ..paths import config_dir, config_file
from . import json_text
from .controller_options import OPTION_OF_FIELD
from .sim import PAPER

__all__ = ["main", "build_parser", "Candidate", "Score", "PaperFigures", "PaperTarget", "score", "grid", "refine",
           "evaluate", "tune", "paper_runs", "write_tuning", "read_tuning", "MAX_CHATTERING", "SOURCE_CONSTANT",
           "BENCH_MIN_RUNS", "PAPER_RATIO", "PAPER_SEEDS", "SCREENS", "HOLDABLE"]

MAX_CHATTERING = {"siso": 2.0, "mimo": 1.3}  # V, default bound on the median mean |du|
SOURCE_CONSTANT = {"filtered": "acceleration_cutoff", "levant": "levant_lipschitz", "model": "model_cutoff"}
TUNABLE_SOURCES = tuple(s for s in ACCELERATION_SOURCES if s != "truth")  # truth: no bench has it
PARENTS = 4  # refinement candidates are drawn around the best PARENTS so far
FINALISTS = 4  # the best candidates of the reduced set, verified on the full set
SPREAD = 1.5  # refinement factors are log-uniform in [1/SPREAD, SPREAD]
BENCH_MIN_RUNS = 1000
PAPER_RATIO = 4.0  # default --paper-ratio: issue 11's target, 4x quieter than the paper's law on its model
PAPER_SEEDS = 16  # default --paper-seeds: hosm-sim --plant paper --seeds 16
PAPER_SET = "paper model"  # the set name in the labels of the paper-model runs
STRESS_SET = "hardest corners"  # the set name of the corners at the slowest valve and the longest delay
STRESS_ERROR = 2.0  # default --stress-error: the bound on the hardest corners, x the paper's bench figure
SCREENS = ("hardest", "first")
DEFAULT_GAINS = "gains_default.csv"  # the shipped table: PRESETS["default"] saved by hosm-gains
# Controller node parameters of the YAML (ControllerParams fields of the same names), besides the gains.
YAML_FIELDS = ("mode", "law", "implicit_horizon", "pressure_horizon", "acceleration_source", "acceleration_cutoff",
               "levant_lipschitz", "model_cutoff")
POSITION_GAIN = {"siso": "alpha", "mimo": "alpha_1"}
# The knobs both modes' controllers read (ControllerParams has one of each): a joint search
# (--mode both) gives them one value for both modes, as the controller's defaults must.
SHARED_KNOBS = ("implicit_horizon", "acceleration_cutoff", "levant_lipschitz", "model_cutoff")
# m, the paper's bench max errors (hosm-sim's PAPER: SISO 1.38 mm, MIMO 1.84 mm), the units of a joint cost.
PAPER_BENCH = {mode: PAPER[(mode, 32.0)]["max_error_m"] for mode in ("siso", "mimo")}
KNOB_UNITS = {"alpha": "m/s^3", "alpha_1": "m/s^3", "alpha_2": "Pa/s", "implicit_horizon": "s",
              "pressure_horizon": "s", "acceleration_cutoff": "Hz", "levant_lipschitz": "m/s^3", "model_cutoff": "Hz"}
# What --hold may name: epsilon and every knob refinement varies.
HOLDABLE = ("epsilon", "alpha", "alpha_1", "alpha_2", "implicit_horizon", "pressure_horizon",
            *SOURCE_CONSTANT.values())


@dataclass(frozen=True)
class Candidate:
    """One tuning: the gain table's epsilon and the controller parameters."""

    epsilon: float  # s
    controller: ControllerParams

    def knobs(self) -> tuple[str, ...]:
        """The ControllerParams fields refinement varies for this candidate."""
        c = self.controller
        names = [POSITION_GAIN[c.mode]] + (["alpha_2"] if c.mode == "mimo" else [])
        names += ["implicit_horizon"] if c.law == "implicit" else []
        names += ["pressure_horizon"] if c.law == "implicit" and c.mode == "mimo" else []
        names += [SOURCE_CONSTANT[c.acceleration_source]] if c.acceleration_source in SOURCE_CONSTANT else []
        return tuple(names)

    def describe(self) -> str:
        """One line: law, source, epsilon and the knobs' values."""
        c = self.controller
        knobs = ", ".join(f"{name} {getattr(c, name):.4g} {KNOB_UNITS[name]}" for name in self.knobs())
        return f"{c.law}, {c.acceleration_source}, epsilon {self.epsilon * 1e3:.4g} ms, {knobs}"


@dataclass(frozen=True)
class PaperFigures:
    """One controller on the paper's model: the means over its noise seeds."""

    runs: int
    diverged: int
    max_error_m: float  # seed-mean max error
    chattering_v: float  # seed-mean chattering (mean |du|)


def paper_figures(rows: list[dict]) -> PaperFigures:
    """The :class:`PaperFigures` of the paper-model runs' rows (at least one)."""
    return PaperFigures(len(rows), sum(bool(r["diverged"]) for r in rows),
                        float(np.mean([r["max_error_m"] for r in rows])),
                        float(np.mean([r["chattering_v"] for r in rows])))


@dataclass(frozen=True)
class PaperTarget:
    """The target on the paper's model: the paper's law's accuracy, ``ratio`` times less chattering."""

    reference: PaperFigures  # the paper's law on the same seeds
    ratio: float

    @property
    def max_chattering_v(self) -> float:
        """V, the bound on a candidate's seed-mean chattering."""
        return self.reference.chattering_v / self.ratio

    def excess(self, f: PaperFigures) -> float:
        """0 when ``f`` meets the target, else diverged runs plus the relative excesses (inf if not finite)."""
        bound, ref = self.max_chattering_v, self.reference.max_error_m
        total = (f.diverged + max(0.0, f.chattering_v - bound) / bound + max(0.0, f.max_error_m - ref) / ref)
        return total if math.isfinite(total) else math.inf


@dataclass(frozen=True)
class Score:
    """A candidate's evaluation on a run set.

    Attributes
    ----------
    candidate : Candidate
    cost : float
        m, the worst max error of the bench runs; infinite if a constraint is violated.
    excess : float
        Diverged runs plus the relative excesses over the bounds (0 when feasible).
    summary : SetSummary or None
        Of the bench runs; None if the candidate was refused.
    paper : PaperFigures or None
        Its runs on the paper's model, if the search has a :class:`PaperTarget`.
    stress_worst_m : float or None
        m, its worst max error on the hardest corners, if the search has them.
    refused : str or None
        Why the controller refused the candidate's gain table.
    keys : tuple of str
        The keys of its runs' rows.
    """

    candidate: Candidate
    cost: float
    excess: float
    summary: SetSummary | None = None
    paper: PaperFigures | None = None
    stress_worst_m: float | None = None
    refused: str | None = None
    keys: tuple[str, ...] = ()


Joint = tuple  # of Candidate, one per mode of the search, sharing epsilon, law, source and SHARED_KNOBS


@dataclass(frozen=True)
class JointScore:
    """A point of the search (one candidate per mode) and its evaluation.

    The cost: with one mode, that mode's (m); with both, the larger of each mode's
    cost over its :data:`PAPER_BENCH` figure (dimensionless; infinite if either is).
    """

    members: tuple[Score, ...]

    @property
    def joint(self) -> Joint:
        return tuple(s.candidate for s in self.members)

    @property
    def refused(self) -> str | None:
        return next((s.refused for s in self.members if s.refused), None)

    @property
    def cost(self) -> float:
        if len(self.members) == 1:
            return self.members[0].cost
        return max(s.cost / PAPER_BENCH[s.candidate.controller.mode] for s in self.members)

    @property
    def excess(self) -> float:
        return sum(s.excess for s in self.members)

    def rank(self) -> tuple[int, float, float]:
        """The sort key: evaluated first, then cost, then excess."""
        return (self.refused is not None, self.cost, self.excess)


def _set_of(label: str) -> str:
    """The set of a run: the middle of its label ``mode/set/i``."""
    return label.split("/")[1]


def score(candidate: Candidate, rows: list[dict], max_chattering: float, target: PaperTarget | None = None,
          stress_bound: float | None = None) -> Score:
    """The cost of ``candidate`` from its runs' rows (see the module docstring).

    ``rows`` holds at least one bench run, the paper-model runs when ``target`` is
    given, the hardest corners when ``stress_bound`` (m, on their worst max error) is.
    """
    bench = [r for r in rows if _set_of(r["label"]) not in (PAPER_SET, STRESS_SET)]
    s = summarize(candidate.controller.mode, "screen", bench)
    excess = s.diverged + max(0.0, s.median_chattering_v - max_chattering) / max_chattering
    paper = stress = None
    if target is not None:
        paper = paper_figures([r for r in rows if _set_of(r["label"]) == PAPER_SET])
        excess += target.excess(paper)
    if stress_bound is not None:
        hard = summarize(candidate.controller.mode, STRESS_SET,
                         [r for r in rows if _set_of(r["label"]) == STRESS_SET])
        stress = math.inf if hard.diverged else hard.worst_max_error_m
        excess += max(0.0, stress - stress_bound) / stress_bound
    feasible = s.diverged == 0 and excess == 0.0 and math.isfinite(s.worst_max_error_m)
    return Score(candidate, s.worst_max_error_m if feasible else math.inf, excess, s, paper, stress,
                 keys=tuple(r["key"] for r in rows))


def _table(epsilon: float) -> GainTable:
    """The default preset's gain table with ``epsilon`` (s): the shipped file at the default epsilon."""
    p = PRESETS["default"]
    if epsilon == p["epsilon"]:
        return load_gain_table(config_file(DEFAULT_GAINS))
    return compute_gain_table(p["order"], p["Q"], p["t_F"], epsilon, P_F=p["P_F"], step=p["step"])


class Tables:
    """Gain tables by epsilon, computed once each, and whether the controller accepts them."""

    def __init__(self):
        self._tables: dict[float, GainTable] = {}
        self._model = fit_nominal_model()

    def get(self, candidate: Candidate) -> tuple[GainTable | None, str | None]:
        """``(table, None)``, or ``(None, reason)`` if the controller refuses the table."""
        if candidate.epsilon not in self._tables:
            self._tables[candidate.epsilon] = _table(candidate.epsilon)
        table = self._tables[candidate.epsilon]
        try:
            SlidingModeController(candidate.controller, self._model, table)
        except ParameterError as exc:
            return None, str(exc)
        return table, None


def grid(mode: str, laws: tuple[str, ...], sources: tuple[str, ...], epsilons: tuple[float, ...],
         gain_factors: tuple[float, ...], base: ControllerParams | None = None) -> list[Candidate]:
    """Stage 1: every combination, in the order law, source, epsilon, gain factor, around ``base``
    (default ``ControllerParams()``; its mode is replaced by ``mode``)."""
    base = replace(base or ControllerParams(), mode=mode)
    gain = POSITION_GAIN[mode]
    return [
        Candidate(eps, replace(base, law=law, acceleration_source=source, **{gain: factor * getattr(base, gain)}))
        for law in laws for source in sources for eps in epsilons for factor in gain_factors
    ]


def _rounded(value: float, digits: int = 4) -> float:
    return float(f"{value:.{digits}g}")


def refine(ranked: list[Joint], count: int, rng: random.Random, seen: set[Joint],
           hold: tuple[str, ...] = ()) -> list[Joint]:
    """Stage 2: ``count`` new joints around the first :data:`PARENTS` of ``ranked`` in turn,
    the knobs (and ``"epsilon"``) named in ``hold`` kept at the parent's.

    One factor each for epsilon and the shared knobs (the same for every mode),
    then one for each mode's own knobs. Draws that repeat a joint of ``seen`` (or
    of this stage) are drawn again, at most ``10 * count`` draws in all.
    """
    parents = ranked[:PARENTS]
    out: list[Joint] = []
    seen = set(seen)
    for draw in range(10 * count):
        if len(out) == count or not parents:
            break
        parent = parents[draw % len(parents)]
        T = parent[0].controller.sampling_period

        def factor() -> float:
            return math.exp(rng.uniform(-math.log(SPREAD), math.log(SPREAD)))

        epsilon = parent[0].epsilon if "epsilon" in hold else max(round(parent[0].epsilon * factor(), 4), T)
        first = parent[0].controller
        shared = {name: _rounded(getattr(first, name) * factor()) for name in parent[0].knobs()
                  if name in SHARED_KNOBS and name not in hold}
        members = []
        for member in parent:
            c = member.controller
            values = {**shared, **{name: _rounded(getattr(c, name) * factor()) for name in member.knobs()
                                   if name not in SHARED_KNOBS and name not in hold}}
            for horizon in ("implicit_horizon", "pressure_horizon"):
                if horizon in values:
                    values[horizon] = max(values[horizon], T)
            members.append(Candidate(epsilon, replace(c, **values)))
        joint = tuple(members)
        if joint not in seen and epsilon < PRESETS["default"]["t_F"]:
            seen.add(joint)
            out.append(joint)
    return out


def stress_runs(run_set: RunSet, mode: str) -> list[tuple[str, object]]:
    """``(label, plant)``: the 32 corners at the slowest valve and the longest delay of the
    ranges, labelled ``<mode>/hardest corners/<i>``; none if the run set's corners are
    already there, or those are the preset's valve and delay."""
    base = plant_preset(run_set.preset)
    hardest = (run_set.valve_range[0], run_set.delay_range[1])
    if not run_set.corners or run_set.corners_at == "hardest" or hardest == (base.valve_bandwidth, base.delay):
        return []
    corners = plant_runs(replace(run_set, draws=0, corners_at="hardest"), mode)
    return [(f"{mode}/{STRESS_SET}/{label.split('/')[-1]}", plant) for label, plant in corners]


def paper_runs(mode: str, seeds: int) -> list[tuple[str, object]]:
    """``(label, plant)``: the ``paper`` preset with noise seeds 0 to ``seeds - 1`` (hosm-sim's)."""
    base = plant_preset("paper", noise=True)
    return [(f"{mode}/{PAPER_SET}/{i:03d}", replace(base, seed=i)) for i in range(seeds)]


def evaluate(joints: list[Joint], runs: dict[str, list], engine: Engine, tables: Tables,
             bounds: dict[str, float], results: ResultsFile | None = None, duration: float | None = None,
             chunk: int = 40, known: dict | None = None, targets: dict[str, PaperTarget | None] | None = None,
             stress_bounds: dict[str, float | None] | None = None) -> tuple[list[JointScore], dict[str, dict]]:
    """Score each joint on ``runs`` (per mode, (label, plant) each), all in one engine workload.

    ``bounds``: per mode, the median chattering bound (V); ``targets``: per mode, the
    paper-model target or None; ``stress_bounds``: per mode, the bound on the hardest
    corners (m) or None. Returns the scores (in the order of ``joints``) and every
    run's row by key.
    """
    targets, stress_bounds = targets or {}, stress_bounds or {}
    candidates = list(dict.fromkeys(c for j in joints for c in j))
    chunks, refused = {}, {}
    for c in candidates:
        table, why = tables.get(c)
        if table is None:
            refused[c] = why
        else:
            chunks[c] = make_chunks(Setup(c.controller, table, duration), runs[c.controller.mode], chunk)
    rows, _ = engine.run([ch for cs in chunks.values() for ch in cs], results, known)
    scores = {}
    for c in candidates:
        mode = c.controller.mode
        if c in refused:
            scores[c] = Score(c, math.inf, math.inf, refused=refused[c])
        else:
            scores[c] = score(c, [rows[key] for ch in chunks[c] for key, _, _ in ch.runs], bounds[mode],
                              targets.get(mode), stress_bounds.get(mode))
    return [JointScore(tuple(scores[c] for c in j)) for j in joints], rows


@dataclass
class TuneResult:
    """What :func:`tune` found."""

    modes: tuple[str, ...]
    scores: list[JointScore]  # every joint evaluated on the reduced sets, best first
    winner: JointScore  # on the full sets
    finalists: list[JointScore]  # the FINALISTS best of the reduced sets, scored on the full sets, best first
    verification: dict[str, list[SetSummary]]  # per mode, of the bench runs: per set, then "all"
    table: GainTable | None
    screen: dict[str, list[str]]  # per mode, the labels of the screen's draws
    targets: dict[str, PaperTarget | None]  # per mode, the paper-model target
    stress_bounds: dict[str, float | None]  # per mode, m, the bound on the hardest corners

    @property
    def verified_cost(self) -> float:
        """The winner's cost on the full sets (infinite: nothing met the bounds)."""
        return self.winner.cost if self.finalists else math.inf


def _hardest(draws: list[tuple[str, object]], rows: dict[str, dict], keys: dict[str, str],
             count: int) -> list[tuple[str, object]]:
    """The ``count`` draws of largest max error (diverged or not finite first), in their order."""
    def hardness(label: str) -> float:
        r = rows[keys[label]]
        return math.inf if r["diverged"] or not math.isfinite(r["max_error_m"]) else r["max_error_m"]

    chosen = set(sorted((label for label, _ in draws), key=hardness, reverse=True)[:count])
    return [(label, plant) for label, plant in draws if label in chosen]


def tune(modes: tuple[str, ...], run_set: RunSet, screen_draws: int, engine: Engine, *, laws=LAWS,
         sources=TUNABLE_SOURCES, epsilons=(0.02, 0.03, 0.05), gain_factors=(0.5, 1.0), refine_count: int = 16,
         seed: int = 1, max_chattering: float | None = None, base: ControllerParams | None = None,
         base_epsilon: float | None = None, hold: tuple[str, ...] = (), screen: str = "hardest",
         paper_ratio: float = PAPER_RATIO, paper_seeds: int = PAPER_SEEDS, stress_error: float = STRESS_ERROR,
         results: ResultsFile | None = None, duration: float | None = None, chunk: int = 40) -> TuneResult:
    """Search the tuning of ``modes`` (one, or both jointly) on ``engine`` (entered): stages 1-3
    of the module docstring.

    ``base`` (default ``ControllerParams()``) with the table of ``base_epsilon``
    (default the default preset's) is the grid's centre and, per mode, the pilot of
    ``screen="hardest"``.

    Raises
    ------
    ParameterError
        Naming ``--base`` if the controller refuses the base (with the hardest screen),
        ``--paper-ratio`` if it refuses the paper's law.
    """
    bounds = {m: MAX_CHATTERING[m] if max_chattering is None else max_chattering for m in modes}
    tables = Tables()
    base = base or ControllerParams()
    full = {m: plant_runs(run_set, m) for m in modes}
    papers = {m: paper_runs(m, paper_seeds) if paper_ratio > 0 else [] for m in modes}
    stress = {m: stress_runs(run_set, m) if stress_error > 0 else [] for m in modes}
    stress_bounds = {m: stress_error * PAPER_BENCH[m] if stress[m] else None for m in modes}
    rows: dict[str, dict] = {}
    targets: dict[str, PaperTarget | None] = dict.fromkeys(modes)
    if paper_ratio > 0:
        chunks = {}
        for m in modes:
            reference = Candidate(PRESETS["default"]["epsilon"], replace(ControllerParams(mode=m), **PAPER_LAW))
            table, why = tables.get(reference)
            if table is None:
                raise ParameterError("--paper-ratio", f"the paper's law, its reference, is refused: {why}")
            chunks[m] = make_chunks(Setup(reference.controller, table, duration), papers[m], chunk)
        rows, _ = engine.run([c for cs in chunks.values() for c in cs], results)
        for m in modes:
            targets[m] = PaperTarget(paper_figures([rows[k] for c in chunks[m] for k, _, _ in c.runs]), paper_ratio)
    draws = {m: [(label, plant) for label, plant in full[m] if _set_of(label) == "monte carlo"]
             for m in modes}
    if screen == "hardest" and len(draws[modes[0]]) > screen_draws:
        pilot = tuple(Candidate(PRESETS["default"]["epsilon"] if base_epsilon is None else base_epsilon,
                                replace(base, mode=m)) for m in modes)
        (p,), pilot_rows = evaluate([pilot], full, engine, tables, bounds, results, duration, chunk)
        if p.refused:
            raise ParameterError("--base", f"the controller refuses it: {p.refused}")
        rows.update(pilot_rows)
        chosen = {}
        for member in p.members:
            m = member.candidate.controller.mode
            keys = {label: key for (label, _), key in zip(full[m], member.keys)}
            chosen[m] = _hardest(draws[m], rows, keys, screen_draws)
    else:
        chosen = {m: draws[m][:screen_draws] for m in modes}
    reduced = {m: [r for r in full[m] if _set_of(r[0]) != "monte carlo"] + chosen[m] + stress[m]
               + papers[m] for m in modes}
    joints = list(zip(*(grid(m, laws, sources, epsilons, gain_factors, base) for m in modes)))
    scores, more_rows = evaluate(joints, reduced, engine, tables, bounds, results, duration, chunk, rows, targets,
                                 stress_bounds)
    rows.update(more_rows)
    ranked = sorted(scores, key=JointScore.rank)
    more = refine([s.joint for s in ranked if s.refused is None], refine_count, random.Random(seed), set(joints),
                  hold)
    if more:
        extra, extra_rows = evaluate(more, reduced, engine, tables, bounds, results, duration, chunk, rows, targets,
                                     stress_bounds)
        rows.update(extra_rows)
        ranked = sorted(scores + extra, key=JointScore.rank)
    screens = {m: [label for label, _ in chosen[m]] for m in modes}
    finalists = [s for s in ranked if s.refused is None][:FINALISTS]
    if not finalists:
        return TuneResult(modes, ranked, ranked[0], [], {}, None, screens, targets, stress_bounds)
    verified, full_rows = evaluate([s.joint for s in finalists], {m: full[m] + stress[m] + papers[m] for m in modes},
                                   engine, tables, bounds, results, duration, chunk, rows, targets, stress_bounds)
    verified = sorted(verified, key=JointScore.rank)
    winner = verified[0]
    table, _ = tables.get(winner.joint[0])
    verification = {}
    for member in winner.members:
        m = member.candidate.controller.mode
        verification[m] = summaries_by_set(m, [full_rows[k] for k in member.keys
                                               if _set_of(full_rows[k]["label"]) not in (PAPER_SET, STRESS_SET)])
    return TuneResult(modes, ranked, winner, verified, verification, table, screens, targets, stress_bounds)


# --- tuning files ------------------------------------------------------------------------------------

def write_tuning(out_dir, candidate: Candidate, table: GainTable, comment: str = "") -> tuple[Path, ...]:
    """Write ``tuning_<mode>.yaml`` (the controller node's parameters) and its gain table.

    The table is ``gains_tuned_<mode>.csv`` beside it, or none when the
    candidate's epsilon is the default preset's: the YAML then names the
    shipped ``gains_default.csv`` (the table the search ran, :func:`_table`).
    A written table is named by its file name when ``out_dir`` is the
    package's config/ (where the controller looks up a bare name), else by its
    absolute path.

    Returns
    -------
    tuple of Path
        The files written: the table (if one), then the YAML.

    Raises
    ------
    ParameterError
        Naming ``--out`` if the directory cannot be made or written.
    """
    c = candidate.controller
    out = Path(out_dir)
    shipped = candidate.epsilon == PRESETS["default"]["epsilon"]
    csv_path, yaml_path = out / f"gains_tuned_{c.mode}.csv", out / f"tuning_{c.mode}.yaml"
    gain_names = ("alpha",) if c.mode == "siso" else ("alpha_1", "alpha_2")
    in_config = out.resolve() == config_dir().resolve()
    params = {name: getattr(c, name) for name in YAML_FIELDS + gain_names}
    params["gains_file"] = DEFAULT_GAINS if shipped else csv_path.name if in_config else str(csv_path.resolve())
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not shipped:
            save_gain_table(table, csv_path, disturbance_ratio=c.disturbance_ratio)
        with open(yaml_path, "w", encoding="utf-8") as f:
            f.write(header + yaml.safe_dump({"controller": {"ros__parameters": params}}, sort_keys=False))
    except OSError as exc:
        raise ParameterError("--out", f"cannot write {exc.filename or out}: {exc.strerror or exc}") from None
    return (yaml_path,) if shipped else (csv_path, yaml_path)


def read_tuning(path, option: str = "--tuning") -> tuple[ControllerParams, str]:
    """The controller parameters and the gain table path of a controller parameter YAML.

    The ``controller: ros__parameters:`` section of the file; keys that are
    :class:`ControllerParams` fields set them, ``gains_file`` names the table
    (a bare name is looked up in config/, a relative path from the YAML's
    directory), the node's other parameters are ignored.

    Raises
    ------
    ParameterError
        Naming ``option``: unreadable, not such a file, a bad value (named).
    """
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise ParameterError(option, f"cannot read {name}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ParameterError(option, f"{name} is not YAML: {exc}") from None
    params = doc.get("controller", {}).get("ros__parameters") if isinstance(doc, dict) else None
    if not isinstance(params, dict):
        raise ParameterError(option, f"{name} has no 'controller: ros__parameters:' section")
    known = {f.name for f in fields(ControllerParams)}
    try:
        controller = ControllerParams(**{k: v for k, v in params.items() if k in known})
    except (ParameterError, TypeError) as exc:
        raise ParameterError(option, f"{name}: {exc}") from None
    gains = str(params.get("gains_file", "gains_default.csv"))
    if os.sep in gains and not os.path.isabs(gains):
        gains = os.path.join(os.path.dirname(os.path.abspath(name)), gains)
    return controller, str(config_file(gains))


# --- command line -------------------------------------------------------------------------------------

def _list(option: str, text: str, kind, choices=None) -> tuple:
    """A comma-separated option as a tuple; ParameterError naming ``option``."""
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        raise ParameterError(option, f"must be comma-separated {kind.__name__}s, got {text!r}") from None
    for v in values:
        if choices is not None and v not in choices:
            raise ParameterError(option, f"{v!r} is not one of {', '.join(choices)}")
        if choices is None and not (math.isfinite(v) and v > 0):
            raise ParameterError(option, f"must be > 0 each, got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hosm-tune", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.split("\n")[2:]))
    ap.add_argument("--mode", choices=("siso", "mimo", "both"), default="both", help="controller(s) to tune")
    add_run_set_arguments(ap, draws=200)
    ap.add_argument("--screen-draws", type=int, default=16,
                    help="draws of the reduced set candidates are compared on (with the corners; default 16)")
    ap.add_argument("--screen", choices=SCREENS, default="hardest",
                    help="which draws: those of the base's largest max errors (run on the full set first; "
                    "the default) or the first ones")
    ap.add_argument("--base", metavar="FILE",
                    help="a tuning YAML (tuning_<mode>.yaml, config/hosm.yaml): the grid's centre and the "
                    "screen's pilot, its table's epsilon the pilot's (default: the shipped defaults)")
    for option, field, unit in (("--alpha", "alpha", "m/s^3, SISO"), ("--alpha1", "alpha_1", "m/s^3, MIMO position"),
                                ("--alpha2", "alpha_2", "Pa/s, MIMO pressure")):
        ap.add_argument(option, type=float, default=None,
                        help=f"{unit} gain of the base (default the base's: {getattr(ControllerParams(), field):g})")
    ap.add_argument("--hold", default="",
                    help=f"comma-separated knobs refinement keeps at the parent's: {', '.join(HOLDABLE)} "
                    "(default none)")
    ap.add_argument("--laws", default=",".join(LAWS), help=f"laws of the grid (default {','.join(LAWS)})")
    ap.add_argument("--sources", default=",".join(TUNABLE_SOURCES),
                    help=f"acceleration sources of the grid (default {','.join(TUNABLE_SOURCES)})")
    ap.add_argument("--epsilons", default="0.02,0.03,0.05", help="s, epsilons of the grid (default 0.02,0.03,0.05)")
    ap.add_argument("--gain-factors", default="0.5,1",
                    help="factors on the default position gain (alpha, alpha_1) of the grid (default 0.5,1)")
    ap.add_argument("--refine", type=int, default=16, help="random refinement candidates (default 16)")
    ap.add_argument("--max-chattering", type=float, default=None,
                    help="V, bound on the median chattering (mean |du|) (default 2.0 SISO, 1.3 MIMO)")
    ap.add_argument("--paper-ratio", type=float, default=PAPER_RATIO,
                    help="on the paper's model, the paper's law's seed-mean chattering over the bound on a "
                    f"candidate's, at no more seed-mean max error (default {PAPER_RATIO:g}; 0: no such bound)")
    ap.add_argument("--stress-error", type=float, default=STRESS_ERROR,
                    help="the 32 corners at the slowest valve and the longest delay of the ranges must hold within "
                    f"this factor of the paper's bench figure (1.38 mm SISO, 1.84 mm MIMO) (default {STRESS_ERROR:g}; "
                    "0: not run)")
    ap.add_argument("--paper-seeds", type=int, default=PAPER_SEEDS,
                    help=f"noise seeds of the paper-model runs, 0 on (default {PAPER_SEEDS}, as "
                    "hosm-sim --plant paper --seeds 16)")
    ap.add_argument("--out", default=str(config_dir()),
                    help="directory of gains_tuned_<mode>.csv and tuning_<mode>.yaml (default config/)")
    ap.add_argument("--bench-engine", action="store_true",
                    help=f"time the grid stage ({BENCH_MIN_RUNS} runs at least) on a LocalCluster and a "
                    "process pool; tune nothing")
    ap.add_argument("--bench-repeats", type=int, default=2,
                    help="--bench-engine: runs of the workload on each, alternated; the shortest counts (default 2)")
    add_engine_arguments(ap)
    ap.add_argument("--json", action="store_true", help="print the candidates, the winner and its verification as JSON")
    return ap


def _options(args) -> dict:
    """The search options of :func:`tune` from the parsed arguments (ParameterError naming one)."""
    if args.screen_draws < 0:
        raise ParameterError("--screen-draws", f"must be >= 0, got {args.screen_draws}")
    if args.refine < 0:
        raise ParameterError("--refine", f"must be >= 0, got {args.refine}")
    if args.max_chattering is not None and not args.max_chattering > 0:
        raise ParameterError("--max-chattering", f"must be > 0 V, got {args.max_chattering:g}")
    if not (math.isfinite(args.paper_ratio) and args.paper_ratio >= 0):
        raise ParameterError("--paper-ratio", f"must be >= 0 (0: none), got {args.paper_ratio:g}")
    if not (math.isfinite(args.stress_error) and args.stress_error >= 0):
        raise ParameterError("--stress-error", f"must be >= 0 (0: none), got {args.stress_error:g}")
    if args.paper_seeds < 1:
        raise ParameterError("--paper-seeds", f"must be at least 1, got {args.paper_seeds}")
    hold = tuple(h for h in args.hold.split(",") if h)
    for name in hold:
        if name not in HOLDABLE:
            raise ParameterError("--hold", f"{name!r} is not one of {', '.join(HOLDABLE)}")
    base, base_epsilon = ControllerParams(), None
    if args.base:
        base, gains = read_tuning(args.base, "--base")
        try:
            base_epsilon = load_gain_table(gains).epsilon
        except (OSError, ValueError, HosmError) as exc:
            raise ParameterError("--base", f"its gain table {gains}: {exc}") from None
    gains_given = {f: v for f, v in (("alpha", args.alpha), ("alpha_1", args.alpha1), ("alpha_2", args.alpha2))
                   if v is not None}
    try:
        base = replace(base, **gains_given)
    except ParameterError as exc:
        raise ParameterError(OPTION_OF_FIELD.get(exc.name, exc.name), exc.message) from None
    epsilons = _list("--epsilons", args.epsilons, float)
    t_F = PRESETS["default"]["t_F"]
    if max(epsilons) >= t_F:
        raise ParameterError("--epsilons", f"must be below t_F = {t_F:g} s, got {args.epsilons}")
    return {"laws": _list("--laws", args.laws, str, LAWS),
            "sources": _list("--sources", args.sources, str, TUNABLE_SOURCES),
            "epsilons": epsilons, "gain_factors": _list("--gain-factors", args.gain_factors, float),
            "refine_count": args.refine, "seed": args.seed, "max_chattering": args.max_chattering,
            "base": base, "base_epsilon": base_epsilon, "hold": hold, "screen": args.screen,
            "paper_ratio": args.paper_ratio, "paper_seeds": args.paper_seeds, "stress_error": args.stress_error}


def _bench(args, modes, run_set, options) -> int:
    """``--bench-engine``: the grid stage's workload on both schedulers."""
    if args.bench_repeats < 1:
        raise ParameterError("--bench-repeats", f"must be at least 1, got {args.bench_repeats}")
    tables, chunks = Tables(), []
    for mode in modes:
        screen = plant_runs(replace(run_set, draws=min(args.screen_draws, run_set.draws)), mode)
        for c in grid(mode, options["laws"], options["sources"], options["epsilons"], options["gain_factors"],
                      options["base"]):
            table, _ = tables.get(c)
            if table is not None:
                chunks += make_chunks(Setup(c.controller, table, args.duration), screen, args.chunk)
    runs = sum(len(c.runs) for c in chunks)
    if runs < BENCH_MIN_RUNS:
        raise ParameterError("--bench-engine", f"the grid stage has {runs} runs, fewer than {BENCH_MIN_RUNS}: "
                             "widen the grid, --screen-draws or --mode both")
    b = bench_engine(chunks, args.workers, args.bench_repeats, progress=not args.no_progress)
    if args.json:
        print(json_text(b))
    else:
        print(f"hosm-tune: engine, {b['runs']} runs in {b['chunks']} chunks, {args.workers} workers, "
              f"shortest of {b['repeats']}: "
              f"LocalCluster {b['local_s']:.1f} s (start-up {b['local_startup_s']:.1f} s), process pool "
              f"{b['processes_s']:.1f} s (start-up {b['processes_startup_s']:.1f} s): "
              f"Dask overhead {b['overhead'] * 100:+.1f} %")
    return 0


def _paper_text(f: PaperFigures, target: PaperTarget) -> str:
    """A candidate's figures on the paper's model and its chattering ratio to the paper's law."""
    ratio = target.reference.chattering_v / f.chattering_v if f.chattering_v > 0 else math.inf
    return f"paper model {f.max_error_m * 1e3:.3f} mm, {f.chattering_v:.2f} V ({ratio:.1f}x)"


def _score_line(s: Score, target: PaperTarget | None) -> str:
    """A candidate's evaluated score, one line: cost, worst error, median chattering, divergences."""
    if s.refused:
        return f"refused: {s.candidate.describe()}"
    cost = f"{s.cost * 1e3:.3f} mm" if math.isfinite(s.cost) else "inf"
    paper = f", {_paper_text(s.paper, target)}" if s.paper is not None else ""
    if s.stress_worst_m is not None:
        paper += f", {STRESS_SET} " + (f"{s.stress_worst_m * 1e3:.3f} mm" if math.isfinite(s.stress_worst_m)
                                       else "diverged")
    return (f"cost {cost:>10}, worst err {s.summary.worst_max_error_m * 1e3:.3f} mm, median chattering "
            f"{s.summary.median_chattering_v:.2f} V, {s.summary.diverged} diverged{paper}: {s.candidate.describe()}")


def _joint_lines(js: JointScore, targets: dict, head: str) -> list[str]:
    """A joint's evaluation: its one member's line, or the joint cost and a line per member."""
    members = [_score_line(m, targets.get(m.candidate.controller.mode)) for m in js.members]
    if len(members) == 1:
        return [head + members[0]]
    cost = f"{js.cost:.3f}" if math.isfinite(js.cost) else "inf"
    return [head + f"cost {cost} of the paper's bench figures"] + [" " * len(head) + m for m in members]


def _score_dict(s: Score) -> dict:
    """A candidate and its score, for ``--json``."""
    return {"epsilon_s": s.candidate.epsilon, **s.candidate.controller.__dict__, "cost_m": s.cost,
            "excess": s.excess, "refused": s.refused, "summary": s.summary.__dict__ if s.summary else None,
            "paper": s.paper.__dict__ if s.paper else None, "stress_worst_m": s.stress_worst_m}


def _joint_dict(js: JointScore) -> dict:
    """A joint and its score, for ``--json``: its cost and its members' scores."""
    return {"cost": js.cost, "excess": js.excess, "members": [_score_dict(m) for m in js.members]}


def _cost_text(modes: tuple[str, ...], bounds: dict[str, float], targets: dict, stress_bounds: dict) -> str:
    """What the cost is, with the search's bounds."""
    def one(m: str) -> str:
        text = f"worst max error with median chattering <= {bounds[m]:g} V, no run diverged"
        if stress_bounds.get(m) is not None:
            text += f", the {STRESS_SET} within {stress_bounds[m] * 1e3:.3g} mm"
        target = targets.get(m)
        if target is not None:
            ref = target.reference
            text += (f", and on the paper's model ({ref.runs} seeds) mean max error <= "
                     f"{ref.max_error_m * 1e3:.3f} mm and mean chattering <= {target.max_chattering_v:.2f} V "
                     f"(the paper's law's {ref.chattering_v:.2f} V / {target.ratio:g})")
        return text

    if len(modes) == 1:
        return one(modes[0])
    return ("the larger of each mode's cost over its paper's bench figure ("
            + ", ".join(f"{m} {PAPER_BENCH[m] * 1e3:g} mm" for m in modes) + "); "
            + "; ".join(f"{m}'s cost: {one(m)}" for m in modes))


def _report(result: TuneResult, bounds: dict[str, float], files) -> str:
    modes = result.modes
    lines = [f"hosm-tune: {'+'.join(modes)}: {len(result.scores)} candidates, cost = "
             f"{_cost_text(modes, bounds, result.targets, result.stress_bounds)}"]
    lines += [f"screen{f' ({m})' if len(modes) > 1 else ''}: the corners and {len(result.screen[m])} draws: "
              + ", ".join(label.split("/")[-1] for label in result.screen[m]) for m in modes]
    for i, s in enumerate(result.scores[:10]):
        lines += _joint_lines(s, result.targets, f"  {i + 1:>3}. ")
    if result.finalists:
        lines.append(f"the {len(result.finalists)} best, on the full set:")
        for s in result.finalists:
            lines += _joint_lines(s, result.targets, "       ")
    lines += [f"winner: {c.describe()}" for c in result.winner.joint]
    if result.verification:
        cost = result.verified_cost
        text = "inf" if not math.isfinite(cost) else f"{cost * 1e3:.3f} mm" if len(modes) == 1 else f"{cost:.3f}"
        lines.append(f"verification on the full set: cost {text}")
        lines.append(format_summary([v for m in modes for v in result.verification[m]]))
    lines += [f"wrote {p}" for p in files]
    return "\n".join(lines)


# Options that choose where and how the runs go, not what they are: left out of a file's command line.
ENGINE_OPTIONS = {"--results": 1, "--out": 1, "--scheduler": 1, "--workers": 1, "--chunk": 1, "--no-progress": 0,
                  "--json": 0}


def _command_line(argv: list[str]) -> str:
    """``hosm-tune`` and ``argv`` without :data:`ENGINE_OPTIONS` (they do not change the result)."""
    kept, skip = [], 0
    for arg in argv:
        if skip:
            skip -= 1
        elif arg.split("=", 1)[0] in ENGINE_OPTIONS:
            skip = 0 if "=" in arg else ENGINE_OPTIONS[arg]
        else:
            kept.append(arg)
    return shlex.join(["hosm-tune", *kept])


def _comment(result: TuneResult, mode: str, bounds: dict[str, float], run_set: RunSet, command: str) -> str:
    """The header of a written tuning file: the command, what was searched, its cost and this mode's figures."""
    member = next(s for s in result.winner.members if s.candidate.controller.mode == mode)
    target = result.targets.get(mode)
    paper = f"\n{_paper_text(member.paper, target)}" if member.paper else ""
    joint = (f"joint search {'+'.join(result.modes)}: cost {result.verified_cost:.3f}\n"
             if len(result.modes) > 1 else "")
    return (f"hosm-tune: {member.candidate.describe()}\n{command}\n{joint}"
            f"cost ({_cost_text(result.modes, bounds, result.targets, result.stress_bounds)}):\n"
            f"{mode}: {member.cost * 1e3:.3f} mm over {result.verification[mode][-1].runs} runs, "
            f"plant {run_set.preset}, valve {run_set.valve_range[0]:g}-{run_set.valve_range[1]:g} Hz, "
            f"delay {run_set.delay_range[0]}-{run_set.delay_range[1]} periods, "
            f"noise {'on' if run_set.noise else 'off'}{paper}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    modes = ("siso", "mimo") if args.mode == "both" else (args.mode,)
    results = None
    try:
        run_set = run_set_from_args(args)
        options = _options(args)
        if args.bench_engine:
            return _bench(args, modes, run_set, options)
        engine, results = engine_from_args(args, "hosm-tune")
        with engine:
            result = tune(modes, run_set, args.screen_draws, engine, results=results, duration=args.duration,
                          chunk=args.chunk, **options)
        bounds = {m: MAX_CHATTERING[m] if args.max_chattering is None else args.max_chattering for m in modes}
        files = []
        if math.isfinite(result.verified_cost):
            for candidate in result.winner.joint:
                mode = candidate.controller.mode
                comment = _comment(result, mode, bounds, run_set,
                                   _command_line(sys.argv[1:] if argv is None else argv))
                files += write_tuning(args.out, candidate, result.table, comment)
    except HosmError as exc:
        print(f"hosm-tune: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return interrupted("hosm-tune", results)
    if args.json:
        report = {m: {"winner": {"epsilon_s": c.epsilon, **c.controller.__dict__},
                      "verification": [v.__dict__ for v in result.verification.get(m, [])],
                      "screen": result.screen[m], "paper_target": None if result.targets[m] is None else {
                          "reference": result.targets[m].reference.__dict__, "ratio": result.targets[m].ratio,
                          "max_chattering_v": result.targets[m].max_chattering_v}}
                  for m, c in zip(modes, result.winner.joint)}
        report["search"] = {"modes": list(modes), "verified_cost": result.verified_cost,
                            "candidates": [_joint_dict(s) for s in result.scores],
                            "finalists": [_joint_dict(s) for s in result.finalists],
                            "files": [str(f) for f in files]}
        print(json_text(report))
    else:
        print(_report(result, bounds, files), flush=True)
    if not files:
        print(f"hosm-tune: {'+'.join(modes)}: no candidate met the bounds on the full set: nothing written",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
