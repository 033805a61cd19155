"""`mwov-hil export RUN --ros2 BAG_DIR`: a run log as a rosbag2 bag, read back by mcap-ros2-support's
reader and by rosbags (an independent ROS 2 reader from PyPI), message counts per topic equal the run's."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from mwov_hil.log.mcap_read import read_summary, topic_counts

PY = sys.executable
pytest.importorskip("mcap_ros2")


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("ros2")
    p = subprocess.run([PY, "-m", "mwov_hil", "run", "-i", "virtual", "--lockstep", "--drives", "odrive", "--duration",
                        "0.3", "-q", "--log-dir", str(d)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    log = next(d.glob("*.mcap"))
    out = d / "bag"
    e = subprocess.run([PY, "-m", "mwov_hil", "export", str(log), "--ros2", str(out)], capture_output=True, text=True)
    assert e.returncode == 0, e.stderr
    return log, out


def expected(log: Path) -> dict[str, int]:
    c = topic_counts(read_summary(log))
    return {"/joint_states": c["/control"], "/odom": c["/pose/estimate"], "/pose_reference": c["/pose/reference"],
            "/pose_truth": c["/pose/truth"], "/to_can_bus": c["/can/tx"], "/from_can_bus": c["/can/rx"]}


def test_mcap_ros2_support_decodes_every_topic(bag):
    from mcap_ros2.reader import read_ros2_messages

    log, out = bag
    (mcap,) = out.glob("*.mcap")
    msgs = list(read_ros2_messages(str(mcap)))
    assert Counter(m.channel.topic for m in msgs) == expected(log)
    js = next(m.ros_msg for m in msgs if m.channel.topic == "/joint_states")
    assert list(js.name) == ["wheel1", "wheel2", "wheel3", "wheel4"] and len(js.effort) == 4
    rtr = [m.ros_msg for m in msgs if m.channel.topic == "/to_can_bus" and m.ros_msg.is_rtr]
    assert rtr and all(f.dlc == 8 for f in rtr)  # the ODrive heartbeat requests, as remote frames
    odom = [m.ros_msg.twist.twist for m in msgs if m.channel.topic == "/odom"]
    assert any(abs(t.linear.x) + abs(t.linear.y) > 1e-3 for t in odom)  # the estimate's motion, not zeros


def test_rosbags_reads_the_bag_directory(bag):
    from rosbags.highlevel import AnyReader

    log, out = bag
    with AnyReader([out]) as r:
        got: Counter = Counter()
        for conn, _t, raw in r.messages():
            r.deserialize(raw, conn.msgtype)
            got[conn.topic] += 1
        types = {c.topic: c.msgtype for c in r.connections}
    assert got == expected(log)
    assert types["/odom"] == "nav_msgs/msg/Odometry" and types["/from_can_bus"] == "can_msgs/msg/Frame"


def test_an_existing_directory_is_refused(bag, tmp_path):
    log, out = bag
    from inproc import cli  # the refusal through export's entry point in this process (the bag above: a process)

    e = cli("export", str(log), "--ros2", str(out))
    assert e.returncode == 2 and "exists" in e.stderr
