"""The ROS 2 bridge with real ROS 2 nodes: a user's rclpy controller in lockstep and in realtime,
a second node that looks at the bridge's topics, and what a broken or vanishing node does.

Real processes: `hil run` (router and services over Zenoh on 127.0.0.1) and rclpy nodes over
Fast DDS, in a ROS_DOMAIN_ID of the test's own with localhost discovery (tests/ros2_util.py).
The controller node (tests/ros2_pd_node.py) is written from docs/ros2.md, in ROS frames.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.bringup_util import REPO, hil_cmd, run_hil, stop, wait_text
from tests.ros2_util import own_domain, ros_env

pytestmark = pytest.mark.multiproc

NS = "/auv1"
BRIDGE_TOPICS = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/auv1/nav/odom": "nav_msgs/msg/Odometry",
    "/auv1/fix": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/auv1/fix/velocity": "geometry_msgs/msg/TwistWithCovarianceStamped",
    "/auv1/ship/telemetry": "nav_msgs/msg/Odometry",
    "/auv1/optical/link": "diagnostic_msgs/msg/DiagnosticArray",
    "/auv1/hydrophones": "sensor_msgs/msg/Image",
    "/auv1/thrust": "geometry_msgs/msg/WrenchStamped",
    "/auv1/ground_truth/odom": "nav_msgs/msg/Odometry",
    "/auv1/ship/ground_truth/odom": "nav_msgs/msg/Odometry",
}


@pytest.fixture
def ros(no_orphans: None) -> Iterator[dict[str, str]]:
    """The environment of a test's processes: its own ROS domain, localhost discovery."""
    with own_domain() as domain:
        yield ros_env(domain)


def _node(env: dict[str, str], log: Path, *mode: str) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "tests.ros2_pd_node", NS, *mode],
            cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip


def _hil(env: dict[str, str], log: Path, *args: str) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(
            hil_cmd(*args), cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )  # fmt: skip


def _run_with_node(
    env: dict[str, str], tmp: Path, name: str, *args: str, mode: tuple[str, ...] = ()
) -> dict[str, object]:
    """`hil run nominal ARGS --external controller --ros2` with the PD node beside it."""
    out = tmp / name
    node = _node(env, tmp / f"{name}-node.log", *mode)
    try:
        run = _hil(
            env, tmp / f"{name}.log", "run", "nominal", "--external", "controller", "--ros2",
            "--out", str(out), *args,
        )  # fmt: skip
        try:
            assert run.wait(timeout=300) == 0, (tmp / f"{name}.log").read_text()
        finally:
            stop(run)
    finally:
        stop(node)
    doc: dict[str, object] = json.loads((out / "metrics.json").read_text())
    return doc


def _controller(doc: dict[str, object]) -> dict[str, object]:
    services = doc["services"]
    assert isinstance(services, list)
    return next(s for s in services if s["name"] == "controller")


def _series(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_ros2_pd_node_replaces_the_controller_in_lockstep(
    ros: dict[str, str], tmp_path: Path
) -> None:
    args = ("--clock", "lockstep", "--duration", "8")
    pd = run_hil("run", "nominal", *args, "--out", str(tmp_path / "pd"), "--quiet")
    assert pd.returncode == 0, pd.stderr
    ref = json.loads((tmp_path / "pd" / "metrics.json").read_text())
    a = _run_with_node(ros, tmp_path, "ros-a", *args)
    _run_with_node(ros, tmp_path, "ros-b", *args)
    assert a["complete"] is True
    assert a["ros2"] == {"observer": False, "front": ["controller"]}
    assert isinstance(ref["t_a_s"], float) and isinstance(a["t_a_s"], float)
    assert abs(a["t_a_s"] - ref["t_a_s"]) <= 0.3  # the node closes the loop like the PD
    assert _controller(a)["deadline_misses"] == 0  # it answered every fix in time
    # Deterministic in lockstep like any service: two runs, the same series bit for bit.
    assert (tmp_path / "ros-a" / "series.csv").read_bytes() == (
        tmp_path / "ros-b" / "series.csv"
    ).read_bytes()
    rows = _series(tmp_path / "ros-a" / "series.csv")
    # Written from the docs in ROS frames, the node's PD is the project's to the last bit.
    ref_rows = _series(tmp_path / "pd" / "series.csv")
    assert [{k: v for k, v in r.items() if k != "mode"} for r in rows] == [
        {k: v for k, v in r.items() if k != "mode"} for r in ref_rows
    ]
    assert rows[0]["t_s"] == "0" and rows[0]["mode"] == "0"  # no command yet at t = 0
    assert {r["mode"] for r in rows[1:]} == {"4"}  # ControlMode.EXTERNAL: all from the node
    log = (tmp_path / "ros-a" / "logs" / "controller.log").read_text()
    assert "a ROS 2 node reads /auv1/fix and publishes /auv1/cmd/wrench" in log


def test_a_second_node_sees_every_bridge_topic_with_its_type(
    ros: dict[str, str], tmp_path: Path
) -> None:
    report = tmp_path / "seen.json"
    with open(tmp_path / "listener.log", "wb") as f:
        listener = subprocess.Popen(
            [sys.executable, "-m", "tests.ros2_listener", str(report), "120", *BRIDGE_TOPICS],
            cwd=REPO, env=ros, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        run = _hil(ros, tmp_path / "hil.log", "run", "nominal", "--ros2", "--duration", "30",
                   "--out", str(tmp_path / "run"))  # fmt: skip
        try:
            assert listener.wait(timeout=180) == 0, (tmp_path / "listener.log").read_text()
        finally:
            stop(run)
    finally:
        stop(listener)
    seen = json.loads(report.read_text())
    assert seen["types"] == BRIDGE_TOPICS
    assert all(seen["counts"][t] >= 1 for t in BRIDGE_TOPICS), seen["counts"]
    clock = seen["clock_s"]
    assert clock == sorted(clock) and len(set(clock)) == len(clock)  # every tick once, in order
    steps = {round(b - a, 6) for a, b in itertools.pairwise(clock)}
    assert steps <= {0.05}, steps  # reliable and waited for: no tick skipped


def test_the_same_node_closes_the_loop_in_realtime(ros: dict[str, str], tmp_path: Path) -> None:
    doc = _run_with_node(
        ros, tmp_path, "rt", "--clock", "realtime", "--duration", "12", mode=("realtime",)
    )
    assert doc["complete"] is True and doc["clock"] == "realtime"
    assert isinstance(doc["t_a_s"], float)  # it reached the cone
    assert int(_controller(doc)["published"]) > 100  # commands flowed at the fix rate


def test_a_node_killed_mid_run_costs_deadline_misses_not_the_run(
    ros: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    log = tmp_path / "hil.log"
    node = _node(ros, tmp_path / "node.log")
    try:
        run = _hil(ros, log, "run", "nominal", "--external", "controller", "--ros2", "--clock",
                   "lockstep", "--duration", "10", "--out", str(out))  # fmt: skip
        try:
            wait_text(log, "t =    3.", 240, run)  # a progress line between 3 and 4 s
            node.send_signal(signal.SIGKILL)  # no goodbye: its endpoints time out
            node.wait(timeout=10)
            assert run.wait(timeout=600) == 0, log.read_text()
        finally:
            stop(run)
    finally:
        stop(node)
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["complete"] is True
    assert int(_controller(doc)["deadline_misses"]) > 0
    clog = (out / "logs" / "controller.log").read_text()
    assert "no ROS 2 node publishes it any more" in clog  # it stopped waiting for one


def test_a_node_stamping_with_its_sim_clock_is_answered(
    ros: dict[str, str], tmp_path: Path
) -> None:
    # docs/ros2.md: the wrench may carry the fix's stamp or the node's now() (t_k, from /clock).
    doc = _run_with_node(
        ros, tmp_path, "now", "--clock", "lockstep", "--duration", "3", mode=("now",)
    )
    assert doc["complete"] is True
    ctrl = _controller(doc)
    assert int(ctrl["deadline_misses"]) == 0 and int(ctrl["published"]) == 60  # one a fix


def test_a_node_sending_nan_is_refused_and_counted(ros: dict[str, str], tmp_path: Path) -> None:
    doc = _run_with_node(
        ros, tmp_path, "nan", "--clock", "lockstep", "--duration", "3", mode=("nan",)
    )
    assert doc["complete"] is True
    ctrl = _controller(doc)
    assert int(ctrl["deadline_misses"]) > 0 and int(ctrl["published"]) == 0
    log = (tmp_path / "nan" / "logs" / "controller.log").read_text()
    assert "refused: wrench force.x=nan is not a finite value" in log


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--secure",), "--ros2 cannot be used with --secure yet"),
        (("--external", "controller", "--group", "all"), "the ROS 2 bridge in front of a node"),
    ],
)
def test_launches_the_bridge_cannot_serve_are_refused_by_name(
    tmp_path: Path, extra: tuple[str, ...], message: str
) -> None:
    r = run_hil("run", "nominal", "--ros2", *extra, "--duration", "1", "--out",
                str(tmp_path / "run"), "--quiet")  # fmt: skip
    assert r.returncode == 1 and message in r.stderr, r.stderr


def test_the_bridge_module_explains_itself() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "services.ros2", "--help"], cwd=REPO, capture_output=True,
        text=True, timeout=60, env={**os.environ}, check=False,
    )  # fmt: skip
    assert r.returncode == 0 and "--front controller" in r.stdout and "--config" in r.stdout


def test_a_bridge_without_a_router_stops_on_sigterm(ros: dict[str, str], tmp_path: Path) -> None:
    # Started by hand against nothing: it retries quietly and a stop signal ends it cleanly.
    log = tmp_path / "bridge.log"
    with open(log, "wb") as f:
        p = subprocess.Popen(
            [sys.executable, "-m", "services.ros2", "--connect", "tcp/127.0.0.1:9",
             "--mode", "client"],
            cwd=REPO, env=ros, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        wait_text(log, "retrying until it answers", 60, p)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0, log.read_text()
    finally:
        stop(p)
