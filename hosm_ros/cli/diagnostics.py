"""``hosm-diagnostics``: what every node says on ``/diagnostics``, in a terminal.

No ``rqt_robot_monitor`` or ``ros2 topic echo`` comes with the wheels; this is the
short version of both for the hosm_ros graph (it reads any node's
``diagnostic_msgs/DiagnosticArray``).

Examples
--------
::

    hosm-diagnostics                 # a line each time a status changes level or message
    hosm-diagnostics --once          # listen 2.5 s, print one table, exit
    hosm-diagnostics --once --json   # the same as JSON: {name: {level, message, values, age_s}}

Run it with the graph's environment (``ROS_DOMAIN_ID``; ``hosm-bringup`` prints it, and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``). Live, a status not heard for
:data:`STALE_AFTER` s is reported STALE once.

Exit status: ``--once`` 0 if every status is OK or WARN, 1 if one is ERROR or none was
heard (nothing running on this domain, or a wrong ``ROS_DOMAIN_ID``); live, 0 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

__all__ = ["main", "build_parser", "format_table"]

PROG = "hosm-diagnostics"
STALE_AFTER = 3.0  # s: three report periods
WAIT = 2.5  # s, --once's default listening time
LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--once", action="store_true", help="listen --wait s, print one table and exit")
    p.add_argument("--wait", type=float, default=None, metavar="S",
                   help=f"--once: how long to listen, s (default {WAIT:g}: two report periods and a half)")
    p.add_argument("--json", action="store_true", help="--once: print JSON instead of the table")
    p.add_argument("--values", action="store_true", help="also print each status's key-value pairs")
    return p


def _level(status) -> str:
    return LEVELS.get(int.from_bytes(status.level, "little") if isinstance(status.level, bytes)
                      else int(status.level), "?")


def format_table(latest: dict, now: float, values: bool = False) -> str:
    """One line per status name: level, name, message, age; key-values indented below."""
    if not latest:
        return "(no status heard)"
    width = max(len(n) for n in latest)
    lines = []
    for name in sorted(latest):
        status, heard = latest[name]
        lines.append(f"{_level(status):5}  {name:{width}}  {status.message}  ({now - heard:.1f} s ago)")
        if values:
            lines.extend(f"         {kv.key} = {kv.value}" for kv in status.values)
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    given = [flag for flag, on in (("--json", args.json), ("--wait", args.wait is not None)) if on]
    if given and not args.once:
        ap.error(f"{' and '.join(given)}: only with --once (the live view runs until Ctrl-C)")
    if args.wait is None:
        args.wait = WAIT
    if not args.wait > 0:
        ap.error(f"--wait must be > 0 s, got {args.wait:g}")

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import ExternalShutdownException

    from hosm_ros import qos
    from hosm_ros.nodes.spinning import try_shutdown

    rclpy.init()
    node = rclpy.create_node("hosm_diagnostics_monitor")
    latest: dict = {}  # name -> (status, monotonic time heard)
    said: dict = {}  # name -> (level, message) last printed (live)

    def on_array(msg) -> None:
        now = time.monotonic()
        for s in msg.status:
            latest[s.name] = (s, now)
            if args.once:
                continue
            key = (_level(s), s.message)
            if said.get(s.name) != key:
                said[s.name] = key
                print(f"{time.strftime('%H:%M:%S')}  {key[0]:5}  {s.name}: {s.message}", flush=True)
                if args.values:
                    print("\n".join(f"           {kv.key} = {kv.value}" for kv in s.values), flush=True)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_array, qos.DIAGNOSTICS)
    try:
        if args.once:
            end = time.monotonic() + args.wait
            while (left := end - time.monotonic()) > 0:
                rclpy.spin_once(node, timeout_sec=left)
            now = time.monotonic()
            if args.json:
                print(json.dumps({name: {"level": _level(s), "message": s.message, "hardware_id": s.hardware_id,
                                         "values": {kv.key: kv.value for kv in s.values},
                                         "age_s": round(now - heard, 3)}
                                  for name, (s, heard) in sorted(latest.items())}, indent=2))
            else:
                print(format_table(latest, now, args.values))
            bad = not latest or any(_level(s) == "ERROR" for s, _ in latest.values())
            if not latest:
                print(f"{PROG}: no /diagnostics heard in {args.wait:g} s (ROS_DOMAIN_ID="
                      f"{os.environ.get('ROS_DOMAIN_ID', 'unset')})", file=sys.stderr)
            return 1 if bad else 0
        while True:
            rclpy.spin_once(node, timeout_sec=1.0)
            now = time.monotonic()
            for name, (s, heard) in latest.items():
                if now - heard > STALE_AFTER and said.get(name, ("",))[0] != "STALE":
                    said[name] = ("STALE", "")
                    print(f"{time.strftime('%H:%M:%S')}  STALE  {name}: nothing for {now - heard:.0f} s "
                          f"(last: {_level(s)} {s.message})",
                          flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
