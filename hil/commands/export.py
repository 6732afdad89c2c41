"""`hil export REC.mcap --rosbag2 DIR`: a recording as a rosbag2 folder of ROS 2 messages."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path

if TYPE_CHECKING:
    from hil.observe.rosbag2 import ExportSummary

EXTRA_HINT = "install the ros2 extra: pip install -e '.[ros2]'"


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "export",
        help=COMMANDS["export"],
        description=(
            "Turn a recording (`hil run --record FILE.mcap`, `hil record FILE.mcap`) into a "
            "rosbag2 folder DIR with the standard ROS 2 messages the ROS 2 bridge publishes "
            "(nav_msgs/Odometry, geometry_msgs/PoseWithCovarianceStamped, ..., under "
            "/VEHICLE/) and, for a lockstep run, /clock; each stamped with the run's simulated "
            "time, which is also its bag timestamp. MCAP storage: `ros2 bag play DIR` plays it "
            "and Foxglove opens DIR/DIR.mcap. A message that does not decode is skipped and "
            "counted; a file cut short gives what was recorded before the damage, with a note. "
            "DIR must be new or empty. Needs the ros2 extra (rclpy's messages and rosbags)."
        ),
    )
    p.add_argument("recording", type=Path, metavar="FILE.mcap", help="the recording")
    p.add_argument(
        "--rosbag2",
        type=nonempty_path,
        required=True,
        metavar="DIR",
        help="the rosbag2 folder to write (new, or empty)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


class _Progress:
    """Progress lines on stderr for an export that takes long: none in the first seconds,
    then one at each tenth of the file or every few seconds, whichever comes first."""

    QUIET_S = 2.0
    EVERY_S = 5.0

    def __init__(self) -> None:
        self.start = self.last = time.monotonic()
        self.next_tenth = 0.1

    def __call__(self, fraction: float, written: int) -> None:
        now = time.monotonic()
        if fraction >= 1.0 or now - self.start < self.QUIET_S:
            return
        if fraction >= self.next_tenth or now - self.last >= self.EVERY_S:
            print(
                f"hil export: {fraction:4.0%} of the file read, {written} messages written",
                file=sys.stderr,
                flush=True,
            )
            self.last = now
            self.next_tenth = (int(fraction * 10) + 1) / 10


def run(args: argparse.Namespace) -> int:
    try:
        from rosbags.rosbag2 import WriterError

        from hil.observe.rosbag2 import ExportError, export_rosbag2
    except ImportError as exc:
        print(f"hil export: needs ROS 2's Python messages and rosbags ({exc}); {EXTRA_HINT}",
              file=sys.stderr)  # fmt: skip
        return 2
    t0 = time.monotonic()
    try:
        summary = export_rosbag2(
            args.recording, args.rosbag2, progress=None if args.quiet else _Progress()
        )
    except (ExportError, WriterError, OSError) as exc:
        print(f"hil export: {exc}", file=sys.stderr)
        return 1
    print(_report(summary, time.monotonic() - t0))
    return 0


def _report(s: ExportSummary, wall_s: float) -> str:
    """The summary the verb prints: the run, a table of topics and counts, then what was
    left out and why, and the notes."""
    clock = s.clock or "unknown"
    lines = [
        f"hil export: {s.recording} -> {s.bag} (rosbag2, {s.storage} storage; run "
        f"{s.prefix}/{s.vehicle}, {clock} clock)"
    ]
    width = max(len(t) for t in s.topics)
    type_width = max(len(c.ros_type) for c in s.topics.values())
    lines.append(f"  {'topic':<{width}}  {'type':<{type_width}}  messages")
    for topic, count in s.topics.items():
        row = f"  {topic:<{width}}  {count.ros_type:<{type_width}}  {count.written:>8}"
        gave_none = s.nothing_to_publish.get(topic, 0)
        if gave_none:
            row += f"  ({gave_none} {s.nothing_why(topic)}: not published)"
        lines.append(row)
    for (source, reason), n in sorted(s.skipped.items()):
        example = s.examples.get((source, reason), "")
        lines.append(f"  skipped: {n} {source} message(s) that {reason} (first: {example})")
    if s.not_exported:
        lines.append(f"  not exported (no ROS stream): {_grouped(s)}")
    for note in s.notes:
        lines.append(f"  NOTE: {note}")
    lines.append(
        f"  {s.source_messages} recorded messages read, {s.written} written in {wall_s:.1f} s; "
        f"bag in {s.bag}/"
    )
    return "\n".join(lines)


def _grouped(s: ExportSummary) -> str:
    """The keys with no ROS stream and their counts, the services' dones as one entry."""
    groups: dict[str, int] = {}
    for key, n in s.not_exported.items():
        name = "clock/done/*" if key.startswith("clock/done/") else key
        groups[name] = groups.get(name, 0) + n
    return ", ".join(f"{k} {n}" for k, n in sorted(groups.items()))
