"""``hosm-bag``: look into an MCAP recording, and make a whole file of a cut one.

Examples
--------
::

    hosm-bag info bags/run.mcap                  # topics, types, counts, duration, complete?
    hosm-bag info bags/run.mcap --json
    hosm-bag recover bags/run.mcap               # -> bags/run.recovered.mcap
    hosm-bag recover bags/run.mcap -o fixed.mcap
    hosm-bag info bags/run                       # a bag directory: each file, the topics
    hosm-bag recover bags/run                    # -> bags/run.recovered/, with metadata.yaml

``info`` works on a file whose recorder was killed: it then streams the file and says
how many messages its closed chunks hold. ``recover`` writes every message that
reached the disk (the closed chunks, and the complete messages of a chunk cut while
being written) into a new file with its summary, which ``ros2 bag``, Foxglove,
PlotJuggler, ``mcap`` and rosbags open; schemas, channels (with their QoS metadata)
and metadata records are kept, and a metadata record ``hosm_ros_recovery`` says what
was recovered.

Exit status: 0 done (``info`` of an incomplete file included), 1 ``recover`` found no
message (it still writes the header and metadata it could read), 2 bad input (missing
file, a directory without metadata.yaml, not MCAP, not even a header readable, output
exists).
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from ..bag.directory import (METADATA_FILE, DirectoryInfo, inspect_directory, is_bag_directory,
                             recover_directory)
from ..bag.recover import BagInfo, default_output, inspect_bag, recover
from ..core.errors import HosmError
from . import json_text
from .analyze import ProgressBar

__all__ = ["build_parser", "format_info", "main"]

PROG = "hosm-bag"
_EPOCH_NS = 10**17  # log times beyond this are system time (dates), below it sim time


def _time(ns: int) -> str:
    if ns > _EPOCH_NS:
        when = datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.timezone.utc)
        return when.isoformat(timespec="milliseconds").replace("+00:00", " UTC")
    return f"{ns / 1e9:.3f} s (simulated time)"


def _size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def format_info(info: BagInfo) -> str:
    """The text ``hosm-bag info`` prints."""
    lines = [
        f"file:      {info.path} ({_size(info.size)})",
        f"status:    {info.status}",
        *([f"           {info.detail}"] if not info.complete else []),
        f"profile:   {info.profile or '-'} (library: {info.library or '-'})",
        f"messages:  {info.messages} in {info.chunks} chunk(s), compression {info.compression}",
    ]
    if info.start_ns is not None:
        lines.append(f"start:     {_time(info.start_ns)}")
        lines.append(f"end:       {_time(info.end_ns)}")
        lines.append(f"duration:  {info.duration_s:.3f} s")
    lines.append(f"topics:    {len(info.topics)}")
    width_topic = max([len(t.topic) for t in info.topics] + [5])
    width_type = max([len(t.type) for t in info.topics] + [4])
    for t in info.topics:
        rate = ""
        if info.duration_s > 0 and t.messages > 1:
            rate = f"  {(t.messages - 1) / info.duration_s:8.1f} Hz"
        lines.append(f"  {t.topic:<{width_topic}}  {t.type:<{width_type}}  {t.messages:>9} msgs{rate}")
    lines.append(f"metadata:  {', '.join(info.metadata) or '-'}")
    settings = info.metadata.get("hosm_ros")
    if settings:
        lines.append("  settings: " + ", ".join(f"{k}={v}" for k, v in settings.items()))
    recording = info.metadata.get("hosm_ros_recording", {})
    if recording.get("summary"):
        lines.append("  recorder: " + recording["summary"].replace("\n", "\n            "))
    recovery = info.metadata.get("hosm_ros_recovery")
    if recovery:
        lines.append(f"  recovered from {recovery.get('source')} "
                     f"({recovery.get('readable_bytes')} of {recovery.get('source_bytes')} bytes "
                     f"readable; {recovery.get('stop')})")
    for problem in info.problems:
        lines.append(f"problem:   {problem}")
    return "\n".join(lines)


def format_directory_info(info: DirectoryInfo) -> str:
    """The text ``hosm-bag info`` prints for a bag directory: one line per file, the topics
    over all files."""
    named = len(info.files) - len(info.unlisted)
    lines = [f"bag directory: {info.path} ({METADATA_FILE} names {named} file(s))"]
    if info.unlisted:
        lines.append(f"           {len(info.unlisted)} file(s) it does not name (being written when the "
                     f"recording stopped): {', '.join(Path(u).name for u in info.unlisted)}")
    lines.append("status:    " + ("complete" if info.complete else "incomplete: `hosm-bag recover` makes a "
                                  "complete copy"))
    width = max(len(Path(f.path).name) for f in info.files) if info.files else 4
    for f in info.files:
        lines.append(f"  {Path(f.path).name:<{width}}  {f.messages:>9} msgs  {f.duration_s:9.3f} s  {f.status}")
    topics = info.topics()
    lines.append(f"messages:  {info.messages}")
    lines.append(f"topics:    {len(topics)}")
    width_topic = max([len(t) for t in topics] + [5])
    for topic, (type_name, n) in topics.items():
        lines.append(f"  {topic:<{width_topic}}  {type_name}  {n:>9} msgs")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0].split(": ", 1)[1],
                                 epilog="Exit status: 0 done, 1 recover found no message, 2 bad input.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    info = sub.add_parser("info", help="topics, types, counts, duration, and whether the file is complete")
    info.add_argument("bag", metavar="BAG", help="an MCAP file (.mcap) or a rosbag2 bag directory")
    info.add_argument("--json", action="store_true", help="print one JSON object (times in ns)")
    rec = sub.add_parser("recover", help="write what reached the disk into a new, complete file")
    rec.add_argument("bag", metavar="BAG", help="an MCAP file (.mcap), e.g. one whose recorder was killed, "
                     "or a bag directory (every file, and metadata.yaml, into BAG.recovered/)")
    rec.add_argument("-o", "--output", metavar="OUT",
                     help="output file (default: BAG's stem + .recovered.mcap, beside it; for a directory, "
                          "BAG.recovered)")
    rec.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    rec.add_argument("--no-salvage", action="store_true",
                     help="keep only the closed chunks (not the complete messages of a chunk cut "
                          "while being written)")
    for p in (info, rec):
        p.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                       help="progress bar on stderr for files that take over 1 s "
                            "(auto: when stderr is a terminal)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    show = args.progress == "always" or (args.progress == "auto" and sys.stderr.isatty())
    bar = ProgressBar(args.bag, enabled=show)

    def progress(done: int, size: int) -> None:
        bar(done / max(size, 1), "reading")

    try:
        directory = is_bag_directory(args.bag)
        if args.command == "info":
            info = (inspect_directory if directory else inspect_bag)(args.bag, progress=progress)
            bar.close()
            if args.json:
                print(json_text(info.to_dict()))
            else:
                print((format_directory_info if directory else format_info)(info))
            return 0
        if directory:
            done = recover_directory(args.bag, args.output, salvage=not args.no_salvage, overwrite=args.force,
                                     progress=progress)
            bar.close()
            print(f"wrote {done.output}: {done.messages} messages in {len(done.files)} file(s), {METADATA_FILE}")
            for r in done.files:
                state = "complete, copied" if r.source_complete else f"incomplete ({r.stop})"
                print(f"  {Path(r.output).name}: {r.messages} messages, from {Path(r.source).name}: {state}")
            return 0 if done.messages else 1
        out = args.output or str(default_output(args.bag))
        report = recover(args.bag, out, salvage=not args.no_salvage, overwrite=args.force,
                         progress=progress)
        bar.close()
    except HosmError as exc:
        bar.close()
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        bar.close()
        name = exc.filename or args.bag
        print(f"{PROG}: error: {name}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    state = "was complete; copied" if report.source_complete else f"was incomplete: {report.stop}"
    print(f"{report.source}: {state}")
    salvaged = f", {report.salvaged} of them from the chunk cut while being written" if report.salvaged else ""
    print(f"wrote {report.output}: {report.messages} messages{salvaged}")
    for topic, n in sorted(report.topics.items()):
        print(f"  {topic}: {n}")
    if report.metadata:
        print(f"metadata kept: {', '.join(report.metadata)}")
    for problem in report.problems:
        print(f"{PROG}: warning: {problem}", file=sys.stderr)
    if report.messages == 0:
        print(f"{PROG}: warning: no message of {report.source} was readable; "
              f"{report.output} holds its header and metadata only", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
