"""foxglove_bridge as its own process: DDS in, the Foxglove WebSocket protocol out, decoded like a client.

The client speaks the Foxglove WebSocket protocol with the `websockets` package: it waits for
the channels to be advertised, subscribes to all, and decodes each binary message-data frame with
the protobuf schema (FileDescriptorSet) the server advertised for its channel. The SDK's server
names the protocol ``foxglove.sdk.v1`` (the same messages as ``foxglove.websocket.v1``, which it
refuses in the handshake).
"""
import base64
import json
import re
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import spin_until

REPO = Path(__file__).resolve().parents[1]
FACTOR = 4
STAMP_NS = 1_700_000_000_123_456_789
FRAME = "plen_camera_optical"
SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    """A minimal Foxglove WebSocket client: advertise -> subscribe -> decoded messages by topic."""

    def __init__(self, ws):
        assert ws.subprotocol == SUBPROTOCOL
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.subscriptions: dict[int, dict] = {}
        self.received: dict[str, list] = {}
        self._classes: dict[int, type] = {}

    def read(self, seconds: float) -> None:
        """Handle every frame that arrives within ``seconds``."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertise":
                    self.channels.update({c["id"]: c for c in message["channels"]})
            elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                subscription_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                channel = self.subscriptions[subscription_id]
                self.received.setdefault(channel["topic"], []).append(self._decode(channel, frame[13:]))

    def subscribe_all(self) -> None:
        subscriptions = [{"id": n, "channelId": cid} for n, cid in enumerate(sorted(self.channels))]
        self.subscriptions = {s["id"]: self.channels[s["channelId"]] for s in subscriptions}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def _decode(self, channel: dict, payload: bytes):
        if channel["encoding"] == "json":
            return json.loads(payload)
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
        if channel["id"] not in self._classes:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

            files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for file in files.file:
                pool.Add(file)
            self._classes[channel["id"]] = message_factory.GetMessageClass(
                pool.FindMessageTypeByName(channel["schemaName"]))
        return self._classes[channel["id"]].FromString(payload)

    def latest(self, topic: str):
        return self.received.get(topic, [None])[-1]


def bridge_port(nodes, proc, timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = re.search(r"serving ws://127\.0\.0\.1:(\d+)", nodes.log_of(proc))
        if found:
            return int(found.group(1))
        assert proc.poll() is None, nodes.log_of(proc)
        time.sleep(0.1)
    raise AssertionError("bridge did not report its port:\n" + nodes.log_of(proc))


def cloud_points(cloud) -> np.ndarray:
    """The points of a decoded foxglove.PointCloud as a structured array (float32 fields only)."""
    float32 = 7  # PackedElementField.NumericType.FLOAT32
    fields = [f for f in cloud.fields if f.type == float32]
    dtype = np.dtype({"names": [f.name for f in fields], "formats": ["<f4"] * len(fields),
                      "offsets": [f.offset for f in fields], "itemsize": cloud.point_stride})
    return np.frombuffer(cloud.data, dtype=dtype)


def test_bridge_serves_particles_tracks_preview_and_diagnostics(nodes, rclpy_context, tmp_path):
    from plen_locate.calibration import save_calibration
    from plen_locate.presets import PRESETS

    calibration = PRESETS["macro_f2.4"].calibration
    save_calibration(calibration, tmp_path / "camera.yaml")
    proc = nodes.start("plen_driver", "foxglove_bridge", params={
        "port": 0, "max_rate_hz": 20.0, "preview_downsample": FACTOR, "trail_frames": 3,
        "calibration_file": str(tmp_path / "camera.yaml")})
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{bridge_port(nodes, proc)}", subprotocols=[SUBPROTOCOL], open_timeout=10,
                 max_size=None) as ws:
        check_the_views(FoxgloveClient(ws), nodes, proc, rclpy_context, calibration)
    assert nodes.stop(proc) == 0
    assert "Traceback" not in nodes.log_of(proc), nodes.log_of(proc)


def check_the_views(client, nodes, proc, rclpy_context, calibration) -> None:
    """Publish each input kind over DDS and decode what the client receives."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image, PointCloud2

    from plen_locate.common.clouds import PARTICLE_DTYPE, array_to_cloud
    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import data_qos, diagnostics_qos
    from plen_locate.common.stamps import ns_to_stamp
    from plen_msgs.msg import Track, TrackArray

    deadline = time.monotonic() + 15
    while len(client.channels) < 7 and time.monotonic() < deadline:
        client.read(0.2)
    assert {c["topic"] for c in client.channels.values()} >= {
        "/plen/particles", "/plen/tracks", "/plen/preview", "/plen/preview/particles", "/plen/diagnostics",
        "/plen/log", "/plen/tf"}, client.channels
    client.subscribe_all()

    # particles at known image positions (px) and virtual depths, through the calibration to metres
    rng = np.random.default_rng(18)
    x_px, y_px = rng.uniform(100, 1900, 5), rng.uniform(100, 1900, 5)
    x_mm, y_mm, z_mm = calibration.metric.image_to_object(x_px, y_px, rng.uniform(2.5, 3.5, 5), 0)
    points = np.zeros(6, PARTICLE_DTYPE)
    points["x"][:5], points["y"][:5], points["z"][:5] = x_mm * 1e-3, y_mm * 1e-3, z_mm * 1e-3
    points["x"][5] = points["y"][5] = points["z"][5] = np.nan          # no metric estimate: not shown
    points["intensity"] = np.arange(6)
    cloud = array_to_cloud(points, STAMP_NS, FRAME)
    frame = np.zeros((256, 320), np.uint16)
    frame[41, 203] = 3000                                              # 12-bit data in mono16
    image = array_to_image(frame, STAMP_NS, FRAME)
    status = DiagnosticStatus(name="/etc_node", level=DiagnosticStatus.WARN, message="skipped 3 since last report",
                              values=[KeyValue(key="frames_in", value="10"), KeyValue(key="frames_out", value="7")])

    node = rclpy.create_node("feeder", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    publishers = {"image": node.create_publisher(Image, "/plen/image_raw", data_qos()),
                  "cloud": node.create_publisher(PointCloud2, "/plen/particles", data_qos()),
                  "tracks": node.create_publisher(TrackArray, "/plen/tracks", data_qos()),
                  "diagnostics": node.create_publisher(DiagnosticArray, "/diagnostics", diagnostics_qos())}
    assert spin_until(node, lambda: all(p.get_subscription_count() for p in publishers.values()), 30.0, executor), \
        nodes.log_of(proc)
    time.sleep(0.5)   # let the bridge's readers match our writers too

    # a frame of an encoding plen does not take: counted on the bridge's /diagnostics, the bridge goes on
    bad = array_to_image(np.zeros((8, 8), np.uint8), STAMP_NS, FRAME)
    bad.encoding = "rgb8"

    def bad_frame_counted() -> bool:
        summary = client.latest("/plen/diagnostics") or {"nodes": []}
        return any(n["name"] == "/foxglove_bridge" and n["values"].get("skipped.image_encoding", "0") != "0"
                   for n in summary["nodes"])

    deadline = time.monotonic() + 20
    while not bad_frame_counted() and time.monotonic() < deadline:
        publishers["image"].publish(bad)
        executor.spin_once(timeout_sec=0.05)
        client.read(0.3)
    assert bad_frame_counted(), client.received.get("/plen/diagnostics", [])[-1:]
    assert "encoding 'rgb8' is not one of" in nodes.log_of(proc)

    # two tracks over three frames: track 7 at 0.01 m/s, track 9 at 0.04 m/s
    start = {7: np.array([0.0, 0.0, 0.3]), 9: np.array([0.01, 0.0, 0.31])}
    speed = {7: 0.01, 9: 0.04}
    for k in range(3):
        msg = TrackArray(frame_index=k)
        msg.header.stamp, msg.header.frame_id = ns_to_stamp(STAMP_NS + k * 10_000_000), FRAME
        for tid in (7, 9):
            track = Track(id=tid, n_frames=k + 1, state=Track.STATE_TENTATIVE)
            track.position.x, track.position.y, track.position.z = start[tid] + [0.001 * k, 0.0, 0.0]
            track.velocity.x = speed[tid]
            msg.tracks.append(track)
        publishers["tracks"].publish(msg)
        executor.spin_once(timeout_sec=0.05)
        time.sleep(0.1)

    def complete() -> bool:
        marks = client.latest("/plen/preview/particles")
        scene = client.latest("/plen/tracks")
        diagnostics = client.latest("/plen/diagnostics")
        return (client.latest("/plen/particles") is not None and client.latest("/plen/preview") is not None
                and client.latest("/plen/tf") is not None
                and marks is not None and scene is not None and len(scene.entities[0].lines) == 2
                and all(len(line.points) == 3 for line in scene.entities[0].lines)
                and diagnostics is not None and any(n["name"] == "/etc_node" for n in diagnostics["nodes"]))

    deadline = time.monotonic() + 20
    while not complete() and time.monotonic() < deadline:  # best-effort topics: send again until seen
        publishers["image"].publish(image)
        publishers["cloud"].publish(cloud)
        diagnostics = DiagnosticArray(status=[status])
        diagnostics.header.stamp = ns_to_stamp(STAMP_NS)
        publishers["diagnostics"].publish(diagnostics)
        executor.spin_once(timeout_sec=0.05)
        client.read(0.3)
    assert complete(), (sorted(client.received), nodes.log_of(proc))

    sent = client.latest("/plen/particles")
    got = cloud_points(sent)
    assert len(got) == 5 and sent.frame_id == FRAME
    for axis in "xyz":
        np.testing.assert_array_equal(got[axis], points[axis][:5])
    np.testing.assert_array_equal(got["intensity"], np.arange(5))
    assert sent.timestamp.seconds * 10**9 + sent.timestamp.nanos == STAMP_NS

    preview = client.latest("/plen/preview")
    assert (preview.width, preview.height, preview.encoding, preview.step) == (80, 64, "mono8", 80)
    pixels = np.frombuffer(preview.data, np.uint8).reshape(64, 80)
    assert pixels[41 // FACTOR, 203 // FACTOR] == 255 and np.count_nonzero(pixels) == 1

    circles = client.latest("/plen/preview/particles").circles
    assert len(circles) == 5
    np.testing.assert_allclose([c.position.x for c in circles], (x_px + 0.5) / FACTOR, atol=1e-3)
    np.testing.assert_allclose([c.position.y for c in circles], (y_px + 0.5) / FACTOR, atol=1e-3)

    entity = client.latest("/plen/tracks").entities[0]
    lines = sorted(entity.lines, key=lambda line: line.points[0].x)
    for line, tid in zip(lines, (7, 9)):
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points],
                                   [start[tid] + [0.001 * k, 0.0, 0.0] for k in range(3)], atol=1e-12)
    slow, fast = ([(c.r, c.g, c.b) for c in line.colors] for line in lines)
    assert len(slow) == 3 and slow[0] != fast[0] and fast[0] == fast[-1]   # by speed; top = the fastest

    # a preview waits for its own frame's cloud: frames S1, S2, then only S1's cloud -> S1's preview, never S2's
    s1, s2 = STAMP_NS + 1_000_000_000, STAMP_NS + 1_010_000_000
    first, second = np.zeros((256, 320), np.uint16), np.zeros((256, 320), np.uint16)
    first[100, 100], second[200, 300] = 50, 50
    cloud_s1 = array_to_cloud(points, s1, FRAME)

    def stamps(topic: str) -> list[int]:
        out = []
        for m in client.received.get(topic, []):
            t = m.timestamp if topic == "/plen/preview" else (m.circles[0].timestamp if m.circles else None)
            out += [t.seconds * 10**9 + t.nanos] if t is not None else []
        return out

    deadline = time.monotonic() + 20
    while s1 not in stamps("/plen/preview/particles") and time.monotonic() < deadline:
        for frame_pixels, stamp in ((first, s1), (second, s2)):
            publishers["image"].publish(array_to_image(frame_pixels, stamp, FRAME))
            executor.spin_once(timeout_sec=0.05)
            client.read(0.1)
        publishers["cloud"].publish(cloud_s1)
        executor.spin_once(timeout_sec=0.05)
        client.read(0.3)
    assert s1 in stamps("/plen/preview") and s1 in stamps("/plen/preview/particles"), stamps("/plen/preview")
    assert s2 not in stamps("/plen/preview")
    marked = next(m for m in client.received["/plen/preview"] if m.timestamp.seconds * 10**9 + m.timestamp.nanos == s1)
    assert np.frombuffer(marked.data, np.uint8).reshape(64, 80)[100 // FACTOR, 100 // FACTOR] == 255

    tf = client.latest("/plen/tf")
    assert (tf.parent_frame_id, tf.child_frame_id) == ("plen_camera", FRAME)
    q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
    rotate = lambda v: v + 2 * q[3] * np.cross(q[:3], v) + 2 * np.cross(q[:3], np.cross(q[:3], v))  # noqa: E731
    np.testing.assert_allclose([rotate(np.eye(3)[k]) for k in range(3)],   # optical x, y, z in the body frame
                               [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)   # right, down, forward

    summary = client.latest("/plen/diagnostics")
    etc = next(n for n in summary["nodes"] if n["name"] == "/etc_node")
    assert etc["level"] == "WARN" and "frames 10/7" in etc["line"], etc
    logs = [m for m in client.received.get("/plen/log", []) if m.name == "/etc_node"]
    assert logs and logs[0].message == "WARN: skipped 3 since last report"


def test_shipped_layout_is_the_generated_one():
    from plen_driver.foxglove_layout import layout_json

    shipped = REPO / "ros2_ws/src/plen_driver/config/foxglove_layout.json"
    assert shipped.read_text() == layout_json(), "run: python -m plen_driver.foxglove_layout > " + str(shipped)
    panels = json.dumps(json.loads(shipped.read_text()))
    for topic in ("/plen/particles", "/plen/tracks", "/plen/preview", "/plen/preview/particles", "/plen/log"):
        assert f'"{topic}' in panels, topic


def test_a_calibration_without_metric_is_refused_in_one_line(nodes, tmp_path):
    from plen_locate.calibration import Calibration, save_calibration
    from plen_locate.presets import PRESETS

    preset = PRESETS["macro_f2.4"].calibration
    save_calibration(Calibration(preset.sensor, preset.microlens, None), tmp_path / "mla_only.yaml")
    proc = nodes.start("plen_driver", "foxglove_bridge", params={
        "port": 0, "calibration_file": str(tmp_path / "mla_only.yaml")})
    assert proc.wait(30) == 2
    log = nodes.log_of(proc)
    assert "has no metric section" in log and "Traceback" not in log, log


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_preview_keeps_small_bright_spots(dtype):
    from plen_driver.live_view import preview_pixels

    frame = np.zeros((50, 61), dtype)
    frame[13, 22] = 200
    frame[49, 60] = 255                       # in the partial last block: cut off
    small = preview_pixels(frame, 4)
    assert small.shape == (12, 15) and small.dtype == np.uint8
    assert small[3, 5] == (200 if dtype == np.uint8 else 255) and np.count_nonzero(small) == 1


@pytest.mark.parametrize("factor", [1, 3, 4, 7])
def test_preview_is_the_block_maximum(factor):
    from plen_driver.live_view import preview_pixels

    frame = np.random.default_rng(factor).integers(0, 256, (45, 52)).astype(np.uint8)
    h, w = 45 // factor, 52 // factor
    reference = frame[: h * factor, : w * factor].reshape(h, factor, w, factor).max(axis=(1, 3))
    np.testing.assert_array_equal(preview_pixels(frame, factor), reference)


def test_sigterm_ends_the_bridge_cleanly(nodes):
    import signal

    proc = nodes.start("plen_driver", "foxglove_bridge", params={"port": 0})
    bridge_port(nodes, proc)
    time.sleep(1.0)  # running, not starting: a signal before the spin loop is run_node's case (#18.1)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == 0, nodes.log_of(proc)
    assert "Traceback" not in nodes.log_of(proc), nodes.log_of(proc)
