"""Topic names: one module names them all, and the standard ROS remap moves a node's topics."""
from __future__ import annotations

import ast
import re
import time
from pathlib import Path

import numpy as np

from conftest import diagnostic_values, run_python_without_rclpy, spin_until, spinning_node
from plen_locate import topics

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "ros2_ws" / "src"
TOPICS_MODULE = SRC / "plen_locate" / "plen_locate" / "topics.py"
#: a /plen name anywhere in a string, or a string that is the /diagnostics name (prose may mention that one)
TOPIC_LITERAL = re.compile(r"(?<![\w.])/plen(/|\b)|^/diagnostics$")


def _docstring_nodes(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def topic_literals(path: Path) -> list[str]:
    """'line: text' of each string constant in ``path`` that names a topic (docstrings aside)."""
    tree = ast.parse(path.read_text(), str(path))
    docstrings = _docstring_nodes(tree)
    return [f"{path}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
            and TOPIC_LITERAL.search(node.value)]


def test_the_literal_finder_sees_plain_and_f_string_names(tmp_path):
    """The check below must be able to fail: it finds plain, f-string and keyword-default names."""
    probe = tmp_path / "probe.py"
    probe.write_text('"""Docs may say /plen/particles."""\nA = "/plen/tracks"\nB = f"{A}/plen/x"\n'
                     'def f(t="/diagnostics"):\n    """/plen/none here."""\n'
                     '    return "plen/relative", "on /diagnostics"\n')
    found = topic_literals(probe)
    assert [line.split(": ", 1)[1] for line in found] == ["'/plen/tracks'", "'/plen/x'", "'/diagnostics'"]


def test_no_topic_literal_outside_the_topics_module():
    files = [p for p in SRC.rglob("*.py") if p != TOPICS_MODULE and "build" not in p.parts]
    assert len(files) > 50       # the walk found the packages' sources, launch file included
    assert any(p.name == "plen_graph.launch.py" for p in files)
    found = [line for path in sorted(files) for line in topic_literals(path)]
    assert not found, "topic names belong in plen_locate/topics.py:\n" + "\n".join(found)


def test_topics_module_is_rclpy_free_and_names_every_graph_topic():
    result = run_python_without_rclpy("from plen_locate import topics; print(len(topics.PLEN_TOPICS))")
    assert result.returncode == 0, result.stderr
    assert topics.refocus_topics("/cam2/refocus/") == ("/cam2/refocus/focus", "/cam2/refocus/depth_far",
                                                       "/cam2/refocus/depth_mid", "/cam2/refocus/depth_near")
    assert (topics.REFOCUS_FOCUS, topics.REFOCUS_DEPTH_NEAR) == ("/plen/refocus/focus", "/plen/refocus/depth_near")
    assert all(name.startswith(topics.PREFIX + "/") for name in topics.PLEN_TOPICS)
    assert len(set(topics.PLEN_TOPICS)) == len(topics.PLEN_TOPICS) == 11
    assert set(topics.RECORDED_BY_DEFAULT) <= set(topics.PLEN_TOPICS)


def test_remappings_move_every_plen_topic_and_nothing_for_the_default():
    assert topics.remappings("/plen") == topics.remappings("plen/") == topics.remappings("") == []
    rules = dict(topics.remappings("cam2"))
    assert rules == dict(topics.remappings("/cam2/"))
    assert set(rules) == set(topics.PLEN_TOPICS)
    assert rules[topics.PARTICLES] == "/cam2/particles"
    assert rules[topics.REFOCUS_DEPTH_MID] == "/cam2/refocus/depth_mid"
    assert topics.DIAGNOSTICS not in rules


def test_launch_file_remaps_every_node():
    tree = ast.parse((SRC / "plen_driver" / "launch" / "plen_graph.launch.py").read_text())
    calls = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", None) == "Node"]
    assert len(calls) >= 5
    for call in calls:
        keywords = {k.arg: k.value for k in call.keywords}
        assert "remappings" in keywords, ast.unparse(call)[:80]
        assert ast.unparse(keywords["remappings"]) == "remap"


def test_remapped_tracker_and_recorder_use_the_new_names(nodes, rclpy_context, tmp_path):
    """`--ros-args -r /plen/particles:=/cam2/particles ...`: input, output and recording move."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy._rclpy_pybind11 import NodeNameNonExistentError
    from sensor_msgs.msg import PointCloud2

    from plen_locate.bags import read_messages
    from plen_locate.common.clouds import array_to_cloud
    from plen_locate.common.qos import data_qos, diagnostics_qos
    from plen_msgs.msg import TrackArray

    rules = [arg for old, new in topics.remappings("/cam2") for arg in ("-r", f"{old}:={new}")]
    tracker = nodes.start("plen_track", "tracker_node", params={"reorder_depth_frames": 0, "frame_period_s": 0.01},
                          ros_args=tuple(rules))
    recording = tmp_path / "rec"
    recorder = nodes.start("plen_driver", "record", params={"output": str(recording)}, ros_args=tuple(rules))
    node, executor = spinning_node(rclpy_context)
    publisher = node.create_publisher(PointCloud2, "/cam2/particles", data_qos(20))
    remapped, default = [], []
    node.create_subscription(TrackArray, "/cam2/tracks", remapped.append, data_qos(20))
    node.create_subscription(TrackArray, topics.TRACKS, default.append, data_qos(20))
    diagnostics = []
    node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, diagnostics.append, diagnostics_qos())
    assert spin_until(node, lambda: publisher.get_subscription_count() >= 2, 30.0, executor), nodes.log_of(tracker)

    def tracker_topics():
        try:
            return {name for name, _ in node.get_publisher_names_and_types_by_node("tracker_node", "/")}
        except NodeNameNonExistentError:   # not discovered yet
            return set()

    assert spin_until(node, lambda: {"/cam2/tracks", "/cam2/track_markers"} <= tracker_topics(), 10.0, executor)
    assert topics.TRACKS not in tracker_topics() and topics.TRACK_MARKERS not in tracker_topics()
    rng = np.random.default_rng(5)
    points = np.zeros(10, dtype=[("x", np.float32), ("y", np.float32), ("z", np.float32)])
    stamps = []

    def send_cloud():
        stamps.append(1_700_000_000_000_000_000 + len(stamps) * 10_000_000)
        for axis in "xyz":
            points[axis] = rng.uniform(0.0, 0.01, 10)
        publisher.publish(array_to_cloud(points, stamps[-1], "plen_camera_optical"))
        spin_until(node, lambda: False, 0.1, executor)

    def recorded_tracks() -> int:
        return int(diagnostic_values(diagnostics, "record").get("messages./cam2/tracks", 0))

    # the recorder subscribes what it discovers, and DDS matches it with the tracker's publisher some time later
    # (seconds on a loaded machine): clouds go out until its /diagnostics count tracks
    deadline = time.monotonic() + 30.0
    while recorded_tracks() == 0 and time.monotonic() < deadline:
        send_cloud()
    assert recorded_tracks() > 0, nodes.log_of(recorder)
    for _ in range(3):
        send_cloud()
    assert spin_until(node, lambda: len(remapped) == len(stamps), 15.0, executor), nodes.log_of(tracker)
    spin_until(node, lambda: False, 0.5, executor)
    assert [a.header.stamp.sec * 1_000_000_000 + a.header.stamp.nanosec for a in remapped] == stamps
    assert default == []
    assert nodes.stop(recorder) == 0, nodes.log_of(recorder)
    recorded = [m.topic for m in read_messages(recording)]
    assert 4 <= recorded.count("/cam2/tracks") <= len(stamps), nodes.log_of(recorder)
    assert recorded.count("/cam2/particles") == len(stamps)
    assert topics.TRACKS not in recorded and topics.PARTICLES not in recorded
    node.destroy_node()
