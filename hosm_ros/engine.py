"""The run engine of ``hosm-sweep`` and ``hosm-tune``: batches of closed-loop runs on Dask.

A workload is a list of :class:`Chunk`: runs that share one :class:`Setup`
(controller, gain table, duration) and differ in their plant, simulated
together by :func:`hosm_ros.core.batch.simulate_batch`. Each chunk is one
task of a scheduler (``Engine``):

``local`` (default)
    A ``dask.distributed`` ``LocalCluster`` on this machine: ``workers``
    worker processes of one thread each, every socket on 127.0.0.1, no
    dashboard (the scheduler's HTTP health routes only, on 127.0.0.1).
``tcp://HOST:PORT``
    An existing Dask scheduler (``dask scheduler`` and ``dask worker`` started
    elsewhere; each worker needs hosm_ros installed).
``processes``
    A plain :class:`concurrent.futures.ProcessPoolExecutor` of ``workers``
    processes, the baseline Dask is compared with (:func:`bench_engine`).

Each run has a key: its label (``siso/corners/07``) and a digest of all it
depends on (controller, gain table, plant, duration). A results file
(:class:`ResultsFile`, JSON lines, one run a line) receives each chunk's runs
as the chunk completes; given again, the runs it holds are not recomputed, so
an interrupted workload resumes where it stopped and a changed one reuses
exactly the runs it shares.

The run sets are those of Table 1, extended by the bench (docs/bench-plant.md):
the 2^5 corners of the Table 1 multipliers at the preset's valve and delay (or,
``corners_at="hardest"``, at the hardest of their ranges: lowest bandwidth,
longest delay), and Monte Carlo draws of all seven uncertain parameters (five
multipliers, valve bandwidth uniform in its range, delay a uniform integer in
its range).
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import logging
import math
import os
import random
import signal
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as pool_completed
from dataclasses import dataclass, replace

import numpy as np

from .cli import json_text
from .core.batch import simulate_batch
from .core.control import ControllerParams
from .core.errors import ParameterError
from .core.gains import GainTable
from .core.plant import BENCH_RANGES, PLANT_PRESETS, SEED_MAX, TABLE1, PlantParams, plant_preset
from .core.trajectory import Trajectory

__all__ = [
    "Setup", "Chunk", "Engine", "ResultsFile", "Progress", "RunSet", "SetSummary",
    "table1_corners", "table1_draws", "extended_draws", "plant_runs", "make_chunks", "evaluate_chunk",
    "run_key", "check_scheduler", "summarize", "summaries_by_set", "format_summary", "bench_engine", "add_engine_arguments", "add_run_set_arguments",
    "engine_from_args", "run_set_from_args", "parse_range", "default_ranges", "interrupted",
    "INTERRUPTED",
]

INTERRUPTED = 130  # exit status after Ctrl-C (128 + SIGINT)
DEFAULT_WORKERS = 2
# The LocalCluster's worker configuration (its processes inherit it). A worker runs its
# task in a thread beside its event loop, whose periodic callbacks each take the GIL from
# the run: the health tick every 20 ms, the memory monitor every 100 ms, the system
# monitor (psutil) every 500 ms; and, with no dashboard, no one reads the statistical
# profile that samples the task's stack every 10 ms. At Dask's defaults one 40-run chunk
# took 2.09-2.30 s in a worker against 2.04-2.18 s in a pool process; with these
# 2.04-2.07 s (revision 42a5617, 2026-12-21; the whole engine: ``hosm-tune --bench-engine``).
QUIET_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}
DEFAULT_CHUNK = 40  # runs per task: a batch's cost is mostly per sample, so large chunks pay
NOISE_SEED_STRIDE = 100003  # run i of a set has the noise seed seed * NOISE_SEED_STRIDE + i
CONNECT_TIMEOUT = 10.0  # s, to reach a tcp:// scheduler
LOCAL = "local"
PROCESSES = "processes"


# --- run sets --------------------------------------------------------------------------------

def table1_corners() -> list[dict[str, float]]:
    """The 2^5 corners of Table 1 as multiplier dicts (names of :data:`TABLE1`, sorted)."""
    names = sorted(TABLE1)
    return [
        {n: 1.0 + s * TABLE1[n] for n, s in zip(names, signs)}
        for signs in itertools.product((-1.0, 1.0), repeat=len(names))
    ]


def table1_draws(n: int, seed: int) -> list[dict[str, float]]:
    """``n`` uniform draws inside Table 1 (the five multipliers), reproducible from ``seed``."""
    rng = random.Random(seed)
    names = sorted(TABLE1)
    return [{k: rng.uniform(1.0 - TABLE1[k], 1.0 + TABLE1[k]) for k in names} for _ in range(n)]


def extended_draws(n: int, seed: int, valve_range: tuple[float, float],
                   delay_range: tuple[int, int]) -> list[dict]:
    """``n`` draws of the extended Table 1, reproducible from ``seed``.

    Each draw takes the five multipliers uniformly in Table 1 (sorted names),
    then ``valve_bandwidth`` (Hz) uniformly in ``valve_range``, then ``delay``
    (periods) as a uniform integer in ``delay_range``, both ends included.
    """
    rng = random.Random(seed)
    names = sorted(TABLE1)
    draws = []
    for _ in range(n):
        draw = {k: rng.uniform(1.0 - TABLE1[k], 1.0 + TABLE1[k]) for k in names}
        draw["valve_bandwidth"] = rng.uniform(*valve_range)
        draw["delay"] = rng.randint(*delay_range)
        draws.append(draw)
    return draws


def default_ranges(preset: str) -> tuple[tuple[float, float], tuple[int, int]]:
    """Hz and periods: the valve bandwidth and delay ranges of a plant preset.

    The bench's are the extended Table 1 (:data:`BENCH_RANGES`); the paper's
    plant has ideal valves and no delay, (0, 0) and (0, 0).
    """
    if PLANT_PRESETS[preset].get("valve_bandwidth", 0.0) > 0.0:
        return tuple(BENCH_RANGES["valve_bandwidth"]), tuple(BENCH_RANGES["delay"])
    return (0.0, 0.0), (0, 0)


@dataclass(frozen=True)
class RunSet:
    """The plants a sweep or a tune runs each controller on.

    Attributes
    ----------
    preset : str
        A key of :data:`PLANT_PRESETS`, the base of every plant.
    valve_range : tuple of float
        Hz, (low, high) of the valve bandwidth; (0, 0): no valve lag.
    delay_range : tuple of int
        Sampling periods, (low, high) of the transport delay.
    corners : bool
        The 32 Table 1 corners.
    corners_at : str
        Their valve and delay: "preset" (the plant preset's own) or "hardest"
        (``valve_range[0]`` and ``delay_range[1]``).
    draws : int
        Monte Carlo draws of :func:`extended_draws`.
    seed : int
        Seed of the draws; run i of a set has the noise seed ``seed * NOISE_SEED_STRIDE + i``.
    noise : bool
        Sensor noise on.
    """

    preset: str = "bench"
    valve_range: tuple[float, float] = tuple(BENCH_RANGES["valve_bandwidth"])
    delay_range: tuple[int, int] = tuple(BENCH_RANGES["delay"])
    corners: bool = True
    corners_at: str = "preset"
    draws: int = 200
    seed: int = 1
    noise: bool = True


def plant_runs(run_set: RunSet, mode: str) -> list[tuple[str, PlantParams]]:
    """``(label, plant)`` for each run of ``run_set``: the corners, then the draws.

    Labels are ``<mode>/corners/<i>`` and ``<mode>/monte carlo/<i>``; the first
    ``k`` draws of a set of ``n >= k`` draws are those of a set of ``k``.

    Raises
    ------
    ParameterError
        If the preset or a drawn field is invalid (named).
    """
    base = plant_preset(run_set.preset, noise=run_set.noise)
    if run_set.corners_at == "hardest":
        at = {"valve_bandwidth": run_set.valve_range[0], "delay": run_set.delay_range[1]}
    else:
        at = {"valve_bandwidth": base.valve_bandwidth, "delay": base.delay}
    sets = []
    if run_set.corners:
        sets.append(("corners", [{**c, **at} for c in table1_corners()]))
    if run_set.draws:
        sets.append(("monte carlo", extended_draws(run_set.draws, run_set.seed, run_set.valve_range,
                                                   run_set.delay_range)))
    return [
        (f"{mode}/{kind}/{i:03d}", replace(base, seed=run_set.seed * NOISE_SEED_STRIDE + i, **fields))
        for kind, field_sets in sets
        for i, fields in enumerate(field_sets)
    ]


def parse_range(option: str, text: str, kind: type = float) -> tuple:
    """``"LOW,HIGH"`` (or one value, both ends) as a (low, high) tuple of ``kind``.

    Raises
    ------
    ParameterError
        Naming ``option``: not one or two numbers, negative, low above high.
    """
    parts = text.split(",")
    try:
        if len(parts) not in (1, 2):
            raise ValueError
        values = [kind(p) for p in parts]
    except ValueError:
        raise ParameterError(option, f"must be LOW,HIGH or one value ({kind.__name__}s), got {text!r}") from None
    low, high = values[0], values[-1]
    if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
        raise ParameterError(option, f"must satisfy 0 <= LOW <= HIGH, got {text!r}")
    return low, high


# --- chunks ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Setup:
    """What the runs of a chunk share.

    Attributes
    ----------
    controller : ControllerParams
    table : GainTable
    duration : float or None
        s, default the trajectory's (one Figure 2 cycle).
    """

    controller: ControllerParams
    table: GainTable
    duration: float | None = None

    def digest(self) -> str:
        """A hex digest of the controller, the table's rows and the duration."""
        h = hashlib.sha256(repr((self.controller, self.duration, self.table.t_F, self.table.epsilon)).encode())
        h.update(np.ascontiguousarray(self.table.tau).tobytes())
        h.update(np.ascontiguousarray(self.table.lambda_).tobytes())
        return h.hexdigest()


def run_key(label: str, setup_digest: str, plant: PlantParams) -> str:
    """The run's key in a results file: its label and a digest of all it depends on."""
    return f"{label}@" + hashlib.sha256((setup_digest + repr(plant)).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Chunk:
    """One task: runs simulated in one batch.

    Attributes
    ----------
    setup : Setup
    runs : tuple of (str, str, PlantParams)
        (key, label, plant) per run.
    """

    setup: Setup
    runs: tuple[tuple[str, str, PlantParams], ...]


def make_chunks(setup: Setup, runs: Sequence[tuple[str, PlantParams]], size: int = DEFAULT_CHUNK) -> list[Chunk]:
    """``runs`` ((label, plant) each) cut into chunks of at most ``size`` runs, near-equal in size."""
    if size < 1:
        raise ParameterError("--chunk", f"must be at least 1 run, got {size}")
    digest = setup.digest()
    keyed = [(run_key(label, digest, plant), label, plant) for label, plant in runs]
    count = -(-len(keyed) // size)
    bounds = [round(i * len(keyed) / count) for i in range(count + 1)]
    return [Chunk(setup, tuple(keyed[a:b])) for a, b in zip(bounds, bounds[1:])]


def evaluate_chunk(chunk: Chunk) -> list[dict]:
    """Simulate a chunk: one row per run, ``{"key", "label", **metrics}``, in the chunk's order.

    Raises
    ------
    ParameterError
        What the batch refuses (a gain table the controller cannot hold, ...), named;
        it pickles back to the client.
    """
    s = chunk.setup
    result = simulate_batch([plant for _, _, plant in chunk.runs], s.controller, s.table, Trajectory(),
                            duration=s.duration)
    return [{"key": key, "label": label, **m.to_dict()} for (key, label, _), m in zip(chunk.runs, result.metrics)]


# --- results file ------------------------------------------------------------------------------

class ResultsFile:
    """A resumable results file: JSON lines, one run's row a line (NaN written as null).

    Parameters
    ----------
    path : str or os.PathLike
    option : str
        The option that named it, for error messages.
    """

    def __init__(self, path, option: str = "--results"):
        self.path = os.fspath(path)
        self.option = option

    def load(self) -> dict[str, dict]:
        """The rows already in the file, by key; none if it does not exist.

        A last line without its newline (the write a kill cut short) is dropped
        from the file.

        Raises
        ------
        ParameterError
            Naming the option, if the file cannot be read or a complete line is
            not a results row.
        """
        try:
            with open(self.path, "rb") as f:
                data = f.read()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise ParameterError(self.option, f"cannot read {self.path}: {exc.strerror or exc}") from None
        complete = data[: data.rfind(b"\n") + 1]
        if len(complete) < len(data):
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
        rows = {}
        for number, line in enumerate(complete.decode("utf-8", "replace").splitlines(), 1):
            try:
                row = json.loads(line)
                key = row["key"]
            except (ValueError, TypeError, KeyError):
                raise ParameterError(
                    self.option, f"{self.path} line {number} is not a results row: not a hosm results file?"
                ) from None
            rows[key] = {k: math.nan if v is None else v for k, v in row.items()}
        return rows

    def append(self, rows: Iterable[dict]) -> None:
        """Add ``rows`` at the end, in one write, flushed to the system."""
        text = "".join(json_text(row) + "\n" for row in rows)
        try:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(text)
        except OSError as exc:
            raise ParameterError(self.option, f"cannot write {self.path}: {exc.strerror or exc}") from None


# --- progress ----------------------------------------------------------------------------------

class Progress:
    """A progress bar on ``stream``: redrawn in place on a terminal, a line per tenth otherwise.

    Parameters
    ----------
    prog : str
        The command's name, at the start of the line.
    total : int
        Runs in the workload.
    done : int
        Runs already done (from a results file).
    stream : file, optional
        Default ``sys.stderr``.
    """

    WIDTH = 30  # characters of the bar

    def __init__(self, prog: str, total: int, done: int = 0, stream=None):
        self.prog, self.total, self.done = prog, total, done
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.start, self.start_done = time.monotonic(), done
        self._tenth = -1
        self._draw()

    def update(self, runs: int) -> None:
        """``runs`` more runs are done."""
        self.done += runs
        self._draw()

    def close(self) -> None:
        """End the bar's line."""
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def _draw(self) -> None:
        fraction = self.done / self.total if self.total else 1.0
        tenth = int(fraction * 10)
        if not self.tty and tenth == self._tenth:
            return
        self._tenth = tenth
        elapsed = time.monotonic() - self.start
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0
        left = f", ~{(self.total - self.done) / rate:.0f} s left" if rate > 0 and self.done < self.total else ""
        bar = "#" * int(fraction * self.WIDTH)
        line = (f"{self.prog}: [{bar:<{self.WIDTH}}] {self.done}/{self.total} runs, "
                f"{elapsed:.0f} s{left}")
        self.stream.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")
        self.stream.flush()


# --- engine ------------------------------------------------------------------------------------

def _ignore_sigint() -> None:
    """Worker start-up: Ctrl-C is the client's to handle (it stops the workers itself)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _sigint_plugin():
    """A Dask worker plugin for the LocalCluster's workers: they ignore SIGINT.

    Ctrl-C at a terminal signals the whole process group; the client stops the
    workers itself, without a traceback from each. (Built here: dask.distributed
    is imported only when a Dask scheduler is used.)
    """
    from dask.distributed import WorkerPlugin

    class IgnoreSigint(WorkerPlugin):
        name = "hosm-ignore-sigint"

        def setup(self, worker) -> None:
            _ignore_sigint()

    return IgnoreSigint()


def check_scheduler(scheduler: str) -> str:
    """``scheduler`` if it is ``local``, ``processes`` or ``tcp://HOST:PORT``; else ParameterError."""
    if scheduler in (LOCAL, PROCESSES):
        return scheduler
    host, sep, port = scheduler.removeprefix("tcp://").rpartition(":")
    if not (scheduler.startswith("tcp://") and sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise ParameterError(
            "--scheduler", f"must be 'local', 'processes' or tcp://HOST:PORT, got {scheduler!r}"
        )
    return scheduler


class Engine:
    """Runs chunks on a scheduler; a context manager that starts and stops it.

    Parameters
    ----------
    scheduler : str
        ``local`` (a LocalCluster), ``processes`` (a process pool) or
        ``tcp://HOST:PORT`` (an existing Dask scheduler).
    workers : int
        Worker processes of ``local`` and ``processes`` (one thread each).
    prog : str
        Name at the start of the progress bar.
    progress : bool
        Draw the progress bar on stderr.

    Raises
    ------
    ParameterError
        Naming ``--scheduler`` or ``--workers``.
    """

    def __init__(self, scheduler: str = LOCAL, workers: int = DEFAULT_WORKERS, prog: str = "hosm",
                 progress: bool = True):
        self.scheduler = check_scheduler(scheduler)
        if not (isinstance(workers, int) and workers >= 1):
            raise ParameterError("--workers", f"must be an integer >= 1, got {workers!r}")
        self.workers, self.prog, self.progress = workers, prog, progress
        self._cluster = self._client = self._pool = None

    def __enter__(self) -> "Engine":
        if self.scheduler == PROCESSES:
            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=_ignore_sigint)
            return self
        import dask
        from dask.distributed import Client, LocalCluster

        try:
            if self.scheduler == LOCAL:
                with dask.config.set(QUIET_WORKERS):
                    self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                 host="127.0.0.1", dashboard_address=None,
                                                 silence_logs=logging.ERROR)
                self._client = Client(self._cluster)
                self._client.register_plugin(_sigint_plugin())
            else:
                self._client = Client(self.scheduler, timeout=CONNECT_TIMEOUT)
        except OSError as exc:
            self.close()
            raise ParameterError("--scheduler", f"cannot reach {self.scheduler}: {exc}") from None
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop what :meth:`__enter__` started: cancel the pending tasks, close client and cluster."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def _completed(self, chunks: Sequence[Chunk]) -> Iterator[tuple[Chunk, list[dict]]]:
        """(chunk, rows) for each chunk, in the order they complete."""
        if self._pool is not None:
            futures = {self._pool.submit(evaluate_chunk, c): c for c in chunks}
            try:
                for future in pool_completed(futures):
                    yield futures[future], future.result()
            finally:
                for future in futures:
                    future.cancel()
            return
        from dask.distributed import as_completed

        futures = self._client.map(evaluate_chunk, chunks, pure=False)
        owner = {f.key: c for f, c in zip(futures, chunks)}
        try:
            for future in as_completed(futures):
                yield owner[future.key], future.result()
        finally:
            self._client.cancel(futures)

    def run(self, chunks: Sequence[Chunk], results: ResultsFile | None = None,
            known: dict[str, dict] | None = None) -> tuple[dict[str, dict], int]:
        """Every run of ``chunks``; those in ``results`` or ``known`` are not recomputed.

        Each chunk's rows are appended to ``results`` as the chunk completes.
        A KeyboardInterrupt (Ctrl-C) propagates once the pending tasks are
        cancelled; the rows written so far stay in ``results``.

        Returns
        -------
        rows : dict of str to dict
            Every run's row (:func:`evaluate_chunk`), by key.
        computed : int
            Runs simulated by this call.
        """
        if self._pool is None and self._client is None:
            raise RuntimeError("Engine.run outside its with block")
        done = {**(results.load() if results else {}), **(known or {})}
        wanted = {key for c in chunks for key, _, _ in c.runs}
        rows = {key: done[key] for key in wanted if key in done}
        todo = [replace(c, runs=left) for c in chunks if (left := tuple(r for r in c.runs if r[0] not in rows))]
        bar = Progress(self.prog, len(wanted), len(rows)) if self.progress else None
        computed = 0
        try:
            for _, chunk_rows in self._completed(todo):
                if results:
                    results.append(chunk_rows)
                rows.update((r["key"], r) for r in chunk_rows)
                computed += len(chunk_rows)
                if bar:
                    bar.update(len(chunk_rows))
        finally:
            if bar:
                bar.close()
        return rows, computed


def bench_engine(chunks: Sequence[Chunk], workers: int = DEFAULT_WORKERS, repeats: int = 1,
                 progress: bool = True) -> dict[str, float]:
    """Wall time of one workload on a LocalCluster and on a process pool, ``repeats`` times each.

    The two alternate (local first in odd repeats, the pool first in even ones)
    and each keeps its shortest time, so that a host busy with other work for
    a while weighs on both alike. Each scheduler is started before its clock
    starts (its start-up is reported apart) and runs every chunk; nothing is
    read from or written to a results file. ``progress``: each run's progress bar
    on stderr.

    Returns
    -------
    dict
        ``runs``, ``chunks``, ``repeats``, ``local_s`` and ``processes_s`` (s,
        the workload, shortest), ``local_startup_s`` and ``processes_startup_s``
        (s, shortest) and ``overhead`` (``local_s / processes_s - 1``).
    """
    out = {"runs": sum(len(c.runs) for c in chunks), "chunks": len(chunks), "repeats": repeats}
    for i in range(repeats):
        for name in (LOCAL, PROCESSES) if i % 2 == 0 else (PROCESSES, LOCAL):
            started = time.perf_counter()
            with Engine(name, workers, prog=f"bench {name}", progress=progress) as engine:
                ready = time.perf_counter()
                engine.run(chunks)
                wall = time.perf_counter() - ready
            for key, value in ((f"{name}_s", wall), (f"{name}_startup_s", ready - started)):
                out[key] = min(out.get(key, math.inf), value)
    out["overhead"] = out[f"{LOCAL}_s"] / out[f"{PROCESSES}_s"] - 1.0
    return out


def interrupted(prog: str, results: ResultsFile | None) -> int:
    """After Ctrl-C: say on stderr what was kept and how to resume; return :data:`INTERRUPTED`."""
    if results is None:
        print(f"{prog}: interrupted; nothing kept (--results FILE keeps the runs done, for a resume)",
              file=sys.stderr)
    else:
        print(f"{prog}: interrupted; {len(results.load())} runs kept in {results.path}: the same command "
              f"resumes from them", file=sys.stderr)
    return INTERRUPTED


# --- summaries ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SetSummary:
    """One line of a robustness table: the runs of one mode and one set."""

    mode: str
    kind: str  # "corners", "monte carlo" or "all"
    runs: int
    diverged: int  # max error above DIVERGENCE_ERROR
    outside_limits: int  # left the stroke or the [p_exhaust, p_supply] pressure range
    worst_max_error_m: float
    median_max_error_m: float
    worst_rest_error_m: float  # worst rest_max_error_m
    worst_pressure_error_pa: float  # worst pressure_error_max_pa (MIMO; NaN for SISO)
    worst_chattering_v: float  # worst mean |du| of the command
    median_chattering_v: float
    worst_spool_reversals_per_s: float
    worst_spool_travel_v: float


def _worst(rows: list[dict], name: str) -> float:
    """The largest ``name`` over ``rows``; NaN if it is NaN in every run, infinite if in some."""
    values = np.array([r[name] for r in rows], dtype=float)
    if np.isnan(values).all():
        return math.nan
    return math.inf if np.isnan(values).any() else float(values.max())


def summarize(mode: str, kind: str, rows: list[dict]) -> SetSummary:
    """The :class:`SetSummary` of ``rows`` (metrics dicts, at least one)."""
    return SetSummary(
        mode=mode,
        kind=kind,
        runs=len(rows),
        diverged=sum(bool(r["diverged"]) for r in rows),
        outside_limits=sum(not r["within_limits"] for r in rows),
        worst_max_error_m=_worst(rows, "max_error_m"),
        median_max_error_m=float(np.median([r["max_error_m"] for r in rows])),
        worst_rest_error_m=_worst(rows, "rest_max_error_m"),
        worst_pressure_error_pa=_worst(rows, "pressure_error_max_pa"),
        worst_chattering_v=_worst(rows, "chattering_v"),
        median_chattering_v=float(np.median([r["chattering_v"] for r in rows])),
        worst_spool_reversals_per_s=_worst(rows, "spool_reversals_per_s"),
        worst_spool_travel_v=_worst(rows, "spool_travel_v"),
    )


def summaries_by_set(mode: str, rows: list[dict]) -> list[SetSummary]:
    """One :class:`SetSummary` per set in ``rows`` (labels ``mode/set/i``), then ``all``."""
    kinds = list(dict.fromkeys(r["label"].split("/")[1] for r in rows))
    out = [summarize(mode, kind, [r for r in rows if r["label"].split("/")[1] == kind]) for kind in kinds]
    return out + ([summarize(mode, "all", rows)] if len(kinds) > 1 else [])


COLUMNS = (  # (head, unit, SetSummary field, scale, format)
    ("runs", "", "runs", 1, "d"),
    ("diverged", "", "diverged", 1, "d"),
    ("off limits", "", "outside_limits", 1, "d"),
    ("worst err", "(mm)", "worst_max_error_m", 1e3, ".3f"),
    ("median err", "(mm)", "median_max_error_m", 1e3, ".3f"),
    ("rest err", "(um)", "worst_rest_error_m", 1e6, ".1f"),
    ("p err", "(bar)", "worst_pressure_error_pa", 1e-5, ".3f"),
    ("chattering", "(V)", "worst_chattering_v", 1, ".2f"),
    ("reversals", "(1/s)", "worst_spool_reversals_per_s", 1, ".0f"),
    ("travel", "(V)", "worst_spool_travel_v", 1, ".0f"),
)


def format_summary(summaries: Sequence[SetSummary]) -> str:
    """The summaries as a table: counts, then the worst (and median) of each metric over the set."""
    lines = [f"{'mode':<6}{'set':<13}" + "".join(f"{h:>12}" for h, *_ in COLUMNS),
             f"{'':<19}" + "".join(f"{u:>12}" for _, u, *_ in COLUMNS)]
    for s in summaries:
        cells = []
        for _, _, name, scale, fmt in COLUMNS:
            v = getattr(s, name)
            cells.append("-" if isinstance(v, float) and math.isnan(v) else format(v * scale, fmt))
        lines.append(f"{s.mode:<6}{s.kind:<13}" + "".join(f"{c:>12}" for c in cells))
    return "\n".join(lines)


# --- command-line options ------------------------------------------------------------------------

def add_engine_arguments(ap: argparse.ArgumentParser) -> None:
    """``--scheduler --workers --chunk --results --no-progress``."""
    ap.add_argument("--scheduler", default=LOCAL,
                    help="'local': a Dask LocalCluster on 127.0.0.1 (default); tcp://HOST:PORT: an existing "
                    "Dask scheduler; 'processes': a plain process pool")
    ap.add_argument("--workers", type=int, default=DEFAULT_WORKERS,
                    help=f"worker processes of 'local' and 'processes', one thread each (default {DEFAULT_WORKERS})")
    ap.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                    help=f"runs per task, simulated in one batch (default {DEFAULT_CHUNK})")
    ap.add_argument("--results", metavar="FILE",
                    help="resumable results file (JSON lines, one run a line): runs it holds are not run again")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def engine_from_args(args: argparse.Namespace, prog: str) -> tuple[Engine, ResultsFile | None]:
    """The engine and the results file the options of :func:`add_engine_arguments` give."""
    if args.chunk < 1:
        raise ParameterError("--chunk", f"must be at least 1 run, got {args.chunk}")
    engine = Engine(args.scheduler, args.workers, prog=prog, progress=not args.no_progress)
    return engine, ResultsFile(args.results) if args.results else None


def add_run_set_arguments(ap: argparse.ArgumentParser, draws: int) -> None:
    """``--plant --valve-range --delay-range --noise --draws --no-corners --seed --duration``."""
    ap.add_argument("--plant", choices=sorted(PLANT_PRESETS), default="bench",
                    help="plant preset: 'bench' (valve lag, rate limit, delay; the default) or 'paper' "
                    "(the paper's model (1): ideal valves, no delay)")
    low, high = BENCH_RANGES["valve_bandwidth"]
    ap.add_argument("--valve-range", metavar="LOW,HIGH",
                    help=f"Hz, valve bandwidth of the draws, uniform in it (and of --corners-at hardest: LOW) "
                    f"(bench: {low:g},{high:g}; paper: 0,0, no lag)")
    low, high = BENCH_RANGES["delay"]
    ap.add_argument("--delay-range", metavar="LOW,HIGH",
                    help=f"sampling periods of transport delay of the draws, a uniform integer in it (and of "
                    f"--corners-at hardest: HIGH) "
                    f"(bench: {low},{high}; paper: 0,0)")
    ap.add_argument("--noise", choices=("on", "off"), default="on", help="sensor noise")
    ap.add_argument("--draws", type=int, default=draws, help=f"Monte Carlo draws per mode (default {draws})")
    ap.add_argument("--no-corners", action="store_true", help="leave out the 32 Table 1 corners")
    ap.add_argument("--corners-at", choices=("preset", "hardest"), default="preset",
                    help="the corners' valve and delay: the plant preset's (bench: 100 Hz, 1 period) or the "
                    "hardest of the ranges (lowest bandwidth, longest delay)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws and of the sensor noise")
    ap.add_argument("--duration", type=float, default=None, help="s per run, default one Figure 2 cycle")


def run_set_from_args(args: argparse.Namespace) -> RunSet:
    """The :class:`RunSet` of the options of :func:`add_run_set_arguments`.

    Raises
    ------
    ParameterError
        Naming the option: a bad range, a valve range from 0 to above 0 (a
        lag of a few Hz is no valve), ``--draws`` below 0, nothing to run,
        ``--duration`` not above 0, ``--seed`` out of range.
    """
    valve_default, delay_default = default_ranges(args.plant)
    valve = parse_range("--valve-range", args.valve_range) if args.valve_range else valve_default
    if valve[0] == 0.0 < valve[1]:
        raise ParameterError("--valve-range", f"LOW must be > 0 Hz when HIGH is (0,0: no lag), got {args.valve_range}")
    delay = parse_range("--delay-range", args.delay_range, int) if args.delay_range else delay_default
    if args.draws < 0:
        raise ParameterError("--draws", f"must be >= 0, got {args.draws}")
    if args.draws == 0 and args.no_corners:
        raise ParameterError("--draws", "0 with --no-corners: no run to sweep")
    if args.duration is not None and not args.duration > 0:
        raise ParameterError("--duration", f"must be > 0 s, got {args.duration:g}")
    largest = (SEED_MAX - max(args.draws, 32)) // NOISE_SEED_STRIDE
    if not 0 <= args.seed <= largest:
        raise ParameterError("--seed", f"must be in [0, {largest}] (run i's noise seed is seed * "
                             f"{NOISE_SEED_STRIDE} + i), got {args.seed}")
    run_set = RunSet(preset=args.plant, valve_range=valve, delay_range=delay, corners=not args.no_corners,
                     corners_at=args.corners_at,
                     draws=args.draws, seed=args.seed, noise=args.noise == "on")
    try:
        plant_runs(run_set, "check")
    except ParameterError as exc:
        option = {"valve_bandwidth": "--valve-range", "delay": "--delay-range"}.get(exc.name, f"--{exc.name}")
        raise ParameterError(option, exc.message) from None
    return run_set
