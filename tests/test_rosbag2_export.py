"""`hil export REC.mcap --rosbag2 DIR`: a recording as a rosbag2 folder of ROS 2 messages.

One short lockstep run is recorded (`hil run --record`) and exported once by the command; the
bag is read back with rosbags alone (its own CDR deserializer and type store, not rclpy), and
every count is derived again from the raw recording. The damaged recordings (cut short, a chunk
spoiled, one payload spoiled, no run metadata) are made from that same recording.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.observe.mcap import Recording, read_mcap, write_messages
from shared.protocol import TOPICS, NavSensors, decode
from tests.bringup_util import REPO, run_hil
from tests.conftest import service_pids

pytest.importorskip("rclpy")
rosbags_rosbag2 = pytest.importorskip("rosbags.rosbag2")
from rosbags.typesys import Stores, get_typestore  # noqa: E402 - only with the ros2 extra

from hil.observe.rosbag2 import ExportError, export_rosbag2  # noqa: E402

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
VEHICLE = "auv1"


@dataclass(frozen=True)
class Bag:
    """A rosbag2 folder read back: per topic its type, RIHS01 digest and messages
    ``(bag timestamp ns, deserialized message)``, in timestamp order."""

    path: Path
    types: dict[str, str]
    digests: dict[str, str]
    messages: dict[str, list[tuple[int, Any]]]

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, []))


def read_bag(path: Path) -> Bag:
    """Every message of the bag deserialized by rosbags (a message that does not deserialize
    fails the test)."""
    types: dict[str, str] = {}
    digests: dict[str, str] = {}
    messages: dict[str, list[tuple[int, Any]]] = {}
    with rosbags_rosbag2.Reader(path) as reader:
        for c in reader.connections:
            types[c.topic] = c.msgtype
            digests[c.topic] = c.digest
        for conn, t_ns, raw in reader.messages():
            msg = TYPESTORE.deserialize_cdr(raw, conn.msgtype)
            messages.setdefault(conn.topic, []).append((t_ns, msg))
    for items in messages.values():
        items.sort(key=lambda item: item[0])
    return Bag(path, types, digests, messages)


def ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def decoded(rec: Recording, name: str) -> list[Any]:
    """The decoded messages of project topic ``name`` (every one of a clean run decodes)."""
    topic = TOPICS[name]
    return [decode(m.data, topic.message) for m in rec.by_suffix(topic.suffix)]


def expected_counts(rec: Recording) -> dict[str, int]:
    """Per ROS topic, the messages the bag must hold, from the raw recording's rules: one per
    message, a fix only when valid, its velocity only when smoothed, /clock one per tick."""
    fixes = decoded(rec, "fix")
    one_each = {
        "nav/odom": "nav",
        "ship/telemetry": "telemetry",
        "hydrophones": "buffer",
        "optical/link": "link",
        "thrust": "thrust",
        "ground_truth/odom": "auv_truth",
        "ship/ground_truth/odom": "ship_truth",
    }
    counts = {f"/{VEHICLE}/{t}": len(decoded(rec, src)) for t, src in one_each.items()}
    counts[f"/{VEHICLE}/fix"] = sum(1 for f in fixes if f.valid)
    counts[f"/{VEHICLE}/fix/velocity"] = sum(1 for f in fixes if f.smoothed)
    counts["/clock"] = len(decoded(rec, "tick"))
    return {t: n for t, n in counts.items() if n > 0}


@dataclass(frozen=True)
class Exported:
    rec_file: Path
    rec: Recording
    bag: Bag
    stdout: str


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    """A 3 s lockstep `hil run nominal --record`, exported once with `hil export`."""
    tmp = tmp_path_factory.mktemp("rosbag2")
    rec_file = tmp / "rec.mcap"
    res = run_hil("run", "nominal", "--duration", "3", "--out", str(tmp / "run"),
                  "--record", str(rec_file), "--quiet")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert not service_pids(), "the run left service processes behind"
    out = run_hil("export", str(rec_file), "--rosbag2", str(tmp / "bag"))
    assert out.returncode == 0, out.stderr
    return Exported(rec_file, read_mcap(rec_file), read_bag(tmp / "bag"), out.stdout)


def cut(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def chunk_spans(path: Path) -> list[tuple[int, int]]:
    """``(start, end)`` byte offsets of the data chunks of an MCAP file, in file order."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    spans = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)
             for c in summary.chunk_indexes]  # fmt: skip
    return sorted(spans)


# ---------------------------------------------------------------------------------------------
# A clean run's export


@pytest.mark.multiproc
def test_every_message_decodes_and_each_topic_has_the_recordings_count(
    exported: Exported,
) -> None:
    bag, want = exported.bag, expected_counts(exported.rec)
    assert set(bag.messages) == set(want)
    assert {t: bag.count(t) for t in want} == want
    assert bag.types["/clock"] == "rosgraph_msgs/msg/Clock"
    assert bag.types[f"/{VEHICLE}/fix"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert bag.types[f"/{VEHICLE}/thrust"] == "geometry_msgs/msg/WrenchStamped"
    # The bag's timestamp of each message is its header stamp (/clock: its clock).
    for topic, items in bag.messages.items():
        for t_ns, msg in items:
            assert t_ns == ns(msg.clock if topic == "/clock" else msg.header.stamp), topic
    # The command's table names every topic with its count.
    for topic, n in want.items():
        row = next(line for line in exported.stdout.splitlines() if line.split()[:1] == [topic])
        assert row.split()[2] == str(n), row


@pytest.mark.multiproc
def test_values_are_the_recorded_ones_in_ros_frames(exported: Exported) -> None:
    bag, rec = exported.bag, exported.rec
    by_stamp = {topic: {t: m for t, m in items} for topic, items in bag.messages.items()}

    nav = decoded(rec, "nav")[20]
    odom = by_stamp[f"/{VEHICLE}/nav/odom"][round(nav.t_s * 1e9)]
    assert odom.header.frame_id == f"{VEHICLE}/odom"
    assert odom.child_frame_id == f"{VEHICLE}/base_link"
    assert odom.pose.pose.position.z == -nav.depth_m  # z up
    yaw = math.pi / 2 - nav.heading_rad  # heading from north, clockwise -> yaw from east
    q = odom.pose.pose.orientation
    assert (q.x, q.y) == (0.0, 0.0)
    got_yaw = math.atan2(2 * q.w * q.z, 1 - 2 * q.z**2)
    assert math.remainder(got_yaw - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert odom.twist.twist.linear.x == nav.u_mps
    assert odom.twist.twist.linear.y == -nav.v_mps  # starboard -> left
    assert odom.twist.twist.angular.z == -nav.yaw_rate_rps

    thrust = decoded(rec, "thrust")[30]
    w = by_stamp[f"/{VEHICLE}/thrust"][round(thrust.t_s * 1e9)].wrench
    assert w.force.x == thrust.tau_surge_n
    assert w.force.y == -thrust.tau_sway_n
    assert w.torque.z == -thrust.tau_yaw_nm

    truth = decoded(rec, "auv_truth")[40]
    pose = by_stamp[f"/{VEHICLE}/ground_truth/odom"][round(truth.t_s * 1e9)].pose.pose.position
    assert (pose.x, pose.y, pose.z) == (truth.y_m, truth.x_m, -truth.depth_m)  # NED -> ENU

    fix = next(f for f in decoded(rec, "fix") if f.valid and f.t_s > 1.0)
    fpose = by_stamp[f"/{VEHICLE}/fix"][round(fix.t_s * 1e9)]
    assert fpose.header.frame_id == f"{VEHICLE}/base_link"
    assert (fpose.pose.pose.position.x, fpose.pose.pose.position.y) == (fix.e_x_m, -fix.e_y_m)

    buf = decoded(rec, "buffer")[10]
    img = by_stamp[f"/{VEHICLE}/hydrophones"][round(buf.t0_s * 1e9)]
    assert (img.height, img.width, img.encoding) == (buf.n_channels, buf.n_samples, "32FC1")
    pixels = np.frombuffer(bytes(img.data), "<f4").reshape(img.height, img.width)
    np.testing.assert_array_equal(pixels, (np.asarray(buf.samples, float) / buf.gain).astype("<f4"))

    ticks = decoded(rec, "tick")
    clocks = [ns(m.clock) for _t, m in bag.messages["/clock"]]
    assert clocks == sorted(round(k.t_s * 1e9) for k in ticks)


def _installed_hash(ros_type: str) -> str | None:
    """The RIHS01 hash rosidl generated for the installed message package (the one its type
    support reports at runtime), if the package ships its type description."""
    pkg, _, name = ros_type.split("/")
    path = Path(sys.prefix, "share", pkg, "msg", f"{name}.json")
    if not path.exists():
        return None
    hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    return next(str(h["hash_string"]) for h in hashes if h["type_name"] == ros_type)


@pytest.mark.multiproc
def test_the_bag_is_mcap_with_the_installed_ros_type_hashes(exported: Exported) -> None:
    bag = exported.bag
    meta = (bag.path / "metadata.yaml").read_text(encoding="utf-8")
    assert "storage_identifier: mcap" in meta
    checked = 0
    for topic, ros_type in bag.types.items():
        assert bag.digests[topic] == TYPESTORE.hash_rihs01(ros_type), topic
        installed = _installed_hash(ros_type)
        if installed is not None:
            assert bag.digests[topic] == installed, (topic, ros_type)
            checked += 1
    if checked == 0:
        pytest.skip("the installed ROS packages ship no share/PKG/msg/NAME.json")
    # What Foxglove reads: a ros2 profile, ros2msg schemas and CDR messages.
    (mcap_file,) = bag.path.glob("*.mcap")
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    assert summary is not None
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}


# ---------------------------------------------------------------------------------------------
# Damaged recordings and refusals


@pytest.mark.multiproc
def test_a_payload_that_does_not_decode_is_skipped_and_counted(
    exported: Exported, tmp_path: Path
) -> None:
    nav_suffix = TOPICS["nav"].suffix
    nav_index = [i for i, m in enumerate(exported.rec.messages) if m.suffix == nav_suffix][7]
    items = [
        (m.key, m.data[:-3] if i == nav_index else m.data, m.log_time_ns)
        for i, m in enumerate(exported.rec.messages)
    ]
    spoiled = tmp_path / "spoiled.mcap"
    write_messages(spoiled, items, exported.rec.run)
    summary = export_rosbag2(spoiled, tmp_path / "bag")
    assert summary.skipped == Counter({("nav", "does not decode"): 1})
    assert "bytes" in summary.examples[("nav", "does not decode")]
    want = expected_counts(exported.rec)
    want[f"/{VEHICLE}/nav/odom"] -= 1
    got = read_bag(tmp_path / "bag")
    assert {t: got.count(t) for t in want} == want
    assert {t: c.written for t, c in summary.topics.items() if c.written} == want


@pytest.mark.multiproc
def test_a_recording_cut_short_gives_what_precedes_the_damage(
    exported: Exported, tmp_path: Path
) -> None:
    spans = chunk_spans(exported.rec_file)
    assert len(spans) >= 2, "the recording is too short to have two chunks: record longer"
    start, end = spans[-1]
    short = cut(exported.rec_file, tmp_path / "short.mcap", (start + end) // 2)
    summary = export_rosbag2(short, tmp_path / "bag")
    (note,) = summary.notes
    assert str(short) in note and "cut short" in note and f"byte {start} " in note
    got = read_bag(tmp_path / "bag")
    assert (
        0
        < sum(len(v) for v in got.messages.values())
        < sum(len(v) for v in exported.bag.messages.values())
    )
    for topic, items in got.messages.items():  # each topic: the first messages of the whole
        whole = exported.bag.messages[topic]
        assert [t for t, _ in items] == [t for t, _ in whole[: len(items)]], topic


@pytest.mark.multiproc
def test_a_damaged_chunk_is_left_out_and_the_rest_exported(
    exported: Exported, tmp_path: Path
) -> None:
    start, end = chunk_spans(exported.rec_file)[0]
    data = bytearray(exported.rec_file.read_bytes())
    middle = (start + end) // 2
    data[middle : middle + 64] = bytes(64)  # the chunk's length field is intact, its content not
    spoiled = tmp_path / "spoiled.mcap"
    spoiled.write_bytes(bytes(data))
    summary = export_rosbag2(spoiled, tmp_path / "bag")
    (note,) = summary.notes
    assert note.startswith(f"{spoiled} is damaged: the chunk at byte {start} ")
    assert "the messages it held are lost" in note
    got = read_bag(tmp_path / "bag")
    assert (
        0
        < sum(len(v) for v in got.messages.values())
        < sum(len(v) for v in exported.bag.messages.values())
    )
    for topic, items in got.messages.items():  # each topic: the last messages of the whole
        whole = exported.bag.messages[topic]
        assert [t for t, _ in items] == [t for t, _ in whole[len(whole) - len(items) :]], topic


@pytest.mark.multiproc
def test_a_recording_cut_before_any_message_is_refused_naming_it(
    exported: Exported, tmp_path: Path
) -> None:
    start, end = chunk_spans(exported.rec_file)[0]
    short = cut(exported.rec_file, tmp_path / "short.mcap", (start + end) // 2)
    res = run_hil("export", str(short), "--rosbag2", str(tmp_path / "bag"))
    assert res.returncode == 1
    assert res.stderr.startswith(
        f"hil export: {short} is damaged or cut short: reading stopped at byte {start} "
    )
    assert "no message could be read" in res.stderr
    assert not (tmp_path / "bag").exists()  # no half-written bag left behind


@pytest.mark.multiproc
def test_without_run_metadata_the_run_is_taken_from_the_keys(
    exported: Exported, tmp_path: Path
) -> None:
    items = [(m.key, m.data, m.log_time_ns) for m in exported.rec.messages]
    bare = tmp_path / "bare.mcap"
    write_messages(bare, items, {})
    summary = export_rosbag2(bare, tmp_path / "bag")
    assert (summary.prefix, summary.vehicle, summary.clock) == ("hil", VEHICLE, "lockstep")
    assert any("no run metadata" in n for n in summary.notes)
    got = read_bag(tmp_path / "bag")
    assert {t: got.count(t) for t in got.messages} == expected_counts(exported.rec)

    other = [(k.replace(f"/{VEHICLE}/", "/auv2/"), d, t) for k, d, t in items[:50]]
    two = tmp_path / "two.mcap"
    write_messages(two, items + other, {})
    with pytest.raises(ExportError, match=r"several runs \(hil/auv1, hil/auv2\)"):
        export_rosbag2(two, tmp_path / "bag2")
    assert not (tmp_path / "bag2").exists()


def _tiny_recording(path: Path) -> Path:
    key = TOPICS["nav"].key("hil", VEHICLE)
    items = [(key, NavSensors(seq=i, t_s=0.05 * i, depth_m=2.0).encode(), i) for i in range(1, 4)]
    write_messages(path, items, {"prefix": "hil", "vehicle": VEHICLE, "clock": "realtime"})
    return path


def test_a_folder_that_is_not_empty_is_refused_and_left_alone(tmp_path: Path) -> None:
    rec = _tiny_recording(tmp_path / "tiny.mcap")
    out = tmp_path / "bag"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = run_hil("export", str(rec), "--rosbag2", str(out))
    assert res.returncode == 1
    assert (
        res.stderr.strip()
        == f"hil export: {out} exists and is not empty: give a new or empty folder"
    )
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    # An empty folder is taken (realtime: no /clock; ROS stamps = the project's times).
    empty = tmp_path / "empty"
    empty.mkdir()
    summary = export_rosbag2(rec, empty)
    assert {t: c.written for t, c in summary.topics.items() if c.written} == {
        f"/{VEHICLE}/nav/odom": 3
    }
    got = read_bag(empty)
    assert [t for t, _ in got.messages[f"/{VEHICLE}/nav/odom"]] == [
        50_000_000 * i for i in (1, 2, 3)
    ]


def test_a_missing_file_and_a_file_that_is_not_mcap_are_refused(tmp_path: Path) -> None:
    missing = tmp_path / "nope.mcap"
    res = run_hil("export", str(missing), "--rosbag2", str(tmp_path / "a"))
    assert (res.returncode, res.stderr.strip()) == (1, f"hil export: no such recording: {missing}")
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    with pytest.raises(ExportError, match=f"{text} is not an MCAP file"):
        export_rosbag2(text, tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def _run_python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60, check=False)  # fmt: skip


def test_without_the_ros2_extra_the_verb_says_what_to_install(tmp_path: Path) -> None:
    rec = _tiny_recording(tmp_path / "tiny.mcap")
    # A None entry in sys.modules makes `import rosbags` fail as if it were not installed.
    res = _run_python(
        "import sys\nsys.modules['rosbags'] = None\nfrom hil.cli import main\n"
        f"sys.exit(main(['export', {str(rec)!r}, '--rosbag2', {str(tmp_path / 'bag')!r}]))"
    )
    assert res.returncode == 2, res.stderr
    assert "pip install -e '.[ros2]'" in res.stderr and res.stderr.startswith("hil export: ")


def test_help_loads_neither_rclpy_nor_rosbags() -> None:
    res = _run_python(
        "import contextlib, io, sys\nfrom hil.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    with contextlib.suppress(SystemExit):\n"
        "        main(['export', '--help'])\n"
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    )
    loaded = set(res.stdout.split())
    assert "argparse" in loaded  # the probe ran
    assert not loaded & {"rclpy", "rosbags", "numpy", "zenoh", "mcap"}, loaded


def test_progress_lines_only_for_a_long_export(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.commands import export

    now = [100.0]
    monkeypatch.setattr(export.time, "monotonic", lambda: now[0])
    progress = export._Progress()
    for t, fraction in [(0.5, 0.3), (1.9, 0.6)]:  # a short export: silent
        now[0] = 100.0 + t
        progress(fraction, 10)
    assert capsys.readouterr().err == ""
    for t, fraction in [(2.5, 0.62), (3.0, 0.65), (3.5, 0.71), (9.0, 0.72), (9.5, 1.0)]:
        now[0] = 100.0 + t
        progress(fraction, 20)
    lines = capsys.readouterr().err.splitlines()
    # the first after the quiet start, the next tenth, then the one after 5 s; not the end
    assert [line.split()[2] for line in lines] == ["62%", "71%", "72%"]
