"""tracker_node as its own process over DDS: tracks against identities, malformed clouds skipped."""
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import spin_until

PERIOD_S = 0.01
N_PARTICLES = 40
N_FRAMES = 30
VELOCITY_MM = np.array([0.4, -0.15, 0.05])        # mm/frame
MISSING_Z, NAN_ROWS, EMPTY = 12, 15, 20            # frames sent malformed / with 5 NaN rows / empty
REPO = Path(__file__).resolve().parents[1]


def _cloud(xyz_m, stamp_ns, fields=("x", "y", "z")):
    from plen_locate.common.clouds import array_to_cloud

    points = np.zeros(len(xyz_m), dtype=[(f, np.float32) for f in fields] + [("intensity", np.float32)])
    for axis, name in enumerate(("x", "y", "z")):
        if name in fields:
            points[name] = xyz_m[:, axis]
    return array_to_cloud(points, stamp_ns, "plen_camera_optical")


def test_tracker_node_tracks_identities_and_skips_malformed_clouds(nodes, rclpy_context):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import Marker, MarkerArray

    from plen_locate.common.qos import data_qos, diagnostics_qos
    from plen_msgs.msg import Track, TrackArray

    proc = nodes.start("plen_track", "tracker_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_track/config/tracker_node.yaml"),
        "-p", f"frame_period_s:={PERIOD_S}", "-p", "search_radius_mm:=1.0", "-p", "trust_radius_mm:=0.15",
        "-p", "prediction_radius_mm:=0.2", "-p", "neighbourhood_radius_mm:=4.0", "-p", "reorder_depth_frames:=3",
        "-p", "reorder_max_wait_s:=0.3"))
    node = rclpy.create_node("feeder", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    publisher = node.create_publisher(PointCloud2, "/plen/particles", data_qos(50))
    arrays, markers, diagnostics = [], [], []
    node.create_subscription(TrackArray, "/plen/tracks", arrays.append, data_qos(100))
    node.create_subscription(MarkerArray, "/plen/track_markers", markers.append, data_qos(100))
    node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, diagnostics_qos())
    assert spin_until(node, lambda: publisher.get_subscription_count() > 0, 30.0, executor), nodes.log_of(proc)
    time.sleep(0.5)   # let the node's publishers match our subscriptions too
    executor.spin_once(timeout_sec=0.1)

    rng = np.random.default_rng(31)
    start_mm = rng.uniform([-10, -10, 290], [10, 10, 310], (N_PARTICLES, 3))
    sent = {}                                          # stamp -> (ids, xyz_m as float32)
    order = list(range(N_FRAMES))
    order[5], order[6] = order[6], order[5]            # out of order (two locator shards)
    order[17], order[18] = order[18], order[17]
    stamp0 = 1_700_000_000_000_000_000
    for k in order:
        stamp = stamp0 + int(round(k * PERIOD_S * 1e9))
        ids = rng.permutation(N_PARTICLES)
        xyz_mm = start_mm[ids] + VELOCITY_MM * k + rng.normal(size=(N_PARTICLES, 3)) * [0.02, 0.02, 0.4]
        xyz_m = (xyz_mm / 1000.0).astype(np.float32)
        if k == MISSING_Z:
            msg = _cloud(xyz_m, stamp, fields=("x", "y"))
        elif k == EMPTY:
            msg = _cloud(np.zeros((0, 3)), stamp)
            ids, xyz_m = ids[:0], xyz_m[:0]
        else:
            if k == NAN_ROWS:
                xyz_m[:5, 1] = np.nan
            msg = _cloud(xyz_m, stamp)
        sent[stamp] = (ids, xyz_m.astype(np.float64))
        publisher.publish(msg)
        spin_until(node, lambda: False, 0.03, executor)
        if k == 25:   # a frame from long ago: late, must be dropped and counted
            publisher.publish(_cloud(xyz_m, stamp0 + int(3 * PERIOD_S * 1e9)))
    assert spin_until(node, lambda: len(arrays) >= N_FRAMES - 1, 20.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 1.5, executor)     # diagnostics of the last frames

    assert proc.poll() is None, nodes.log_of(proc)     # survived every bad cloud
    stamps = [a.header.stamp.sec * 1_000_000_000 + a.header.stamp.nanosec for a in arrays]
    assert stamps == sorted(stamps) and len(stamps) == N_FRAMES - 1       # reordered, missing-z frame skipped
    assert all(a.header.frame_id == "plen_camera_optical" for a in arrays)
    # frame indices: the frame lost to the missing z field leaves a gap in the index
    indices = [a.frame_index for a in arrays]
    assert indices == [k for k in range(N_FRAMES) if k != MISSING_Z]

    # identities: each published measured position is one of the points sent in that frame
    identity_of_track: dict[int, set] = {}
    velocity_error = []
    for array, stamp in zip(arrays, stamps):
        ids, xyz_m = sent[stamp]
        for track in array.tracks:
            if track.state not in (Track.STATE_TENTATIVE, Track.STATE_PREDICTED):
                continue
            p = np.array([track.position.x, track.position.y, track.position.z])
            valid = np.isfinite(xyz_m).all(axis=1)
            d = np.linalg.norm(xyz_m[valid] - p, axis=1)
            assert d.min() < 1e-9
            identity_of_track.setdefault(track.id, set()).add(int(ids[valid][np.argmin(d)]))
            if track.state == Track.STATE_PREDICTED:
                v = np.array([track.velocity.x, track.velocity.y])
                velocity_error.append(np.abs(v - VELOCITY_MM[:2] / 1000 / PERIOD_S).max())
    pure = sum(len(s) == 1 for s in identity_of_track.values())
    assert pure / len(identity_of_track) >= 0.97
    # m/s from the mm/frame fit and the period (true in-plane speed 0.043 m/s)
    assert np.median(velocity_error) < 0.0015
    # the empty frame: tracks coast through it (predicted positions, no measurement)
    empty = arrays[indices.index(EMPTY)]
    assert sum(t.state == Track.STATE_COASTING for t in empty.tracks) >= 0.9 * N_PARTICLES
    last = arrays[-1]
    assert sum(t.state == Track.STATE_PREDICTED for t in last.tracks) >= 0.9 * N_PARTICLES

    assert markers and markers[-1].markers[0].action == Marker.DELETEALL
    strips = [m for m in markers[-1].markers[1:] if m.type == Marker.LINE_STRIP]
    assert len(strips) >= 0.9 * N_PARTICLES and all(len(m.points) >= 2 for m in strips)

    status = [s for d in diagnostics for s in d.status if s.name.endswith("tracker_node")][-1]
    values = {kv.key: kv.value for kv in status.values}
    assert values.get("skipped.missing_field") == "1"
    assert values.get("skipped.nan_rows") == "5"
    assert values.get("skipped.late_frames") == "1"
    assert values.get("skipped.gap_frames") == "1"
    assert values.get("empty_clouds") == "1"
    # the ratio the tracker met: |v| 0.43 mm/frame (plus the noise) against a ~5.8 mm mean spacing
    ratio, worst = float(values["displacement_to_spacing"]), float(values["max_displacement_to_spacing"])
    assert 0.03 < ratio <= worst < 1.0, values
    assert float(values["node_ms.track"]) > 0.0, values
    assert values.get("matched_cloud_publishers") == "1", values  # this test's one cloud publisher
    node.destroy_node()


def test_tracker_node_yaml_matches_declared_parameters():
    from plen_track.tracker_node import PARAMS

    text = yaml.safe_load((REPO / "ros2_ws/src/plen_track/config/tracker_node.yaml").read_text())
    assert text == {"tracker_node": {"ros__parameters": {p.name: p.default for p in PARAMS}}}


def test_tracker_node_refuses_bad_parameter(nodes):
    proc = nodes.start("plen_track", "tracker_node", ros_args=("-p", "fit_points_max:=3"))
    assert proc.wait(30) == 2
    assert "fit_points_max" in nodes.log_of(proc)


def test_reorder_buffer_orders_counts_late_duplicates_and_gaps():
    from plen_track.reorder import ReorderBuffer

    ms = 1_000_000
    buffer = ReorderBuffer(depth_frames=2, max_wait_s=1.0, frame_period_s=0.010)
    released = []
    for stamp in (0, 20, 10, 30):                      # 10 arrives after 20 (another shard)
        status, out = buffer.push(stamp * ms, f"f{stamp}", now_s=0.0)
        assert status == "ok"
        released += out
    # 0 is held (nothing to compare with) until the buffer overflows; then 10, 20, 30 each directly
    # follow the last released frame and leave at once
    assert [r.item for r in released] == ["f0", "f10", "f20", "f30"]
    assert buffer.push(5 * ms, "late", now_s=0.0)[0] == "late"          # older than a released frame
    assert buffer.push(30 * ms, "again", now_s=0.0)[0] == "duplicate"   # same stamp as the last released
    status, out = buffer.push(60 * ms, "f60", now_s=0.0)                # 40 and 50 never come
    released += out + buffer.drain()
    assert [(r.item, r.frame_index, r.missing_before) for r in released] == [
        ("f0", 0, 0), ("f10", 1, 0), ("f20", 2, 0), ("f30", 3, 0), ("f60", 6, 2)]
    assert (buffer.late_frames, buffer.duplicate_frames, buffer.missing_frames, buffer.reordered_frames) == (1, 1, 2, 1)
    # a frame after a gap is held, and released once it has waited max_wait_s, without more input
    status, out = buffer.push(90 * ms, "f90", now_s=10.0)
    assert out == [] and buffer.due(10.5) == [] and [r.item for r in buffer.due(11.0)] == ["f90"]
    # the direct successor of the last released frame is not held
    assert [r.item for r in buffer.push(100 * ms, "f100", now_s=11.0)[1]] == ["f100"]
    # without a configured period it is estimated from the stamps
    estimating = ReorderBuffer(depth_frames=0, max_wait_s=1.0)
    indices = [estimating.push(s * ms, s, 0.0)[1][0].frame_index for s in (0, 10, 20, 30, 50)]
    assert indices == [0, 1, 2, 3, 5] and abs(estimating.period_s - 0.010) < 1e-12


@pytest.mark.parametrize("n_tracks, frame_id", [(0, "plen_camera_optical"), (1, "a"), (6, "ab"), (9, "")])
def test_track_array_cdr_equals_rclpy_serialisation(n_tracks, frame_id):
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Vector3
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Header

    from plen_msgs.msg import Track, TrackArray
    from plen_track.track_cdr import serialize_track_array

    rng = np.random.default_rng(41 + n_tracks)
    ids, fs = rng.integers(0, 2**62, n_tracks), rng.integers(-2**62, 2**62, n_tracks)
    p, v, a = (rng.normal(size=(n_tracks, 3)) for _ in range(3))
    nf, st = rng.integers(0, 2**32, n_tracks), rng.integers(0, 4, n_tracks)
    ours = serialize_track_array(1_700_000_000, 123_456_789, frame_id, 987, ids, p, v, a, nf, fs, st)
    msg = TrackArray(header=Header(stamp=Time(sec=1_700_000_000, nanosec=123_456_789), frame_id=frame_id),
                     frame_index=987, tracks=[
                         Track(id=int(ids[i]), position=Point(x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                               velocity=Vector3(x=v[i, 0], y=v[i, 1], z=v[i, 2]),
                               acceleration=Vector3(x=a[i, 0], y=a[i, 1], z=a[i, 2]), n_frames=int(nf[i]),
                               first_stamp_ns=int(fs[i]), state=int(st[i])) for i in range(n_tracks)])
    assert deserialize_message(ours, TrackArray) == msg
    reference = serialize_message(msg)
    assert len(reference) == len(ours)
    # equal except in alignment padding, which rmw leaves uninitialised (a share of equal bytes, asserted
    # before, failed once at 9 tracks: 99 of its 965 bytes are padding); ours is zero there
    padding = _track_array_padding(len(frame_id.encode()), n_tracks, len(ours))
    reference_bytes, our_bytes = np.frombuffer(reference, np.uint8), np.frombuffer(ours, np.uint8)
    assert np.array_equal(reference_bytes[~padding], our_bytes[~padding])
    assert not our_bytes[padding].any()


def _track_array_padding(frame_id_bytes: int, n_tracks: int, size: int) -> np.ndarray:
    """Which bytes of a plen_msgs/TrackArray in XCDR1 are alignment padding (offsets after the 4-byte
    encapsulation header; each primitive aligned to its size): the layout written out by hand."""
    from plen_track.track_cdr import TRACK_CDR_DTYPE

    padding = np.zeros(size, bool)
    at = 4 + 4 + 4 + 4 + frame_id_bytes + 1     # encapsulation, stamp sec and nanosec, frame_id length and chars

    def align(to: int) -> int:
        gap = -(at - 4) % to
        padding[at:at + gap] = True
        return at + gap

    at = align(8) + 8 + 4                       # frame_index (uint64), the tracks' count (uint32)
    if n_tracks:
        at = align(8)                           # each track starts with its uint64 id
        covered = np.zeros(TRACK_CDR_DTYPE.itemsize, bool)
        for field_dtype, offset in (f[:2] for f in TRACK_CDR_DTYPE.fields.values()):
            covered[offset:offset + field_dtype.itemsize] = True
        for k in range(n_tracks):
            record = padding[at + k * covered.size:at + (k + 1) * covered.size]
            record[:] = ~covered[:record.size]    # the last track ends at its state byte: no padding after it
    return padding


def test_reorder_buffer_starts_a_segment_when_stamps_jump_back_or_far_ahead():
    from plen_track.reorder import ReorderBuffer

    ms = 1_000_000
    buffer = ReorderBuffer(depth_frames=2, max_wait_s=1.0, frame_period_s=0.010, segment_jump_s=1.0)
    released = []
    for stamp in (5000, 5010, 5020):
        released += buffer.push(stamp * ms, stamp, now_s=0.0)[1]
    assert buffer.push(4900 * ms, "late", now_s=0.0)[0] == "late"   # 0.1 s behind: a lagging shard, dropped
    # a restarted source: 5 s back; what was held leaves first, then the new segment begins
    status, out = buffer.push(20 * ms, 20, now_s=0.0)
    released += out
    for stamp in (30, 40):
        released += buffer.push(stamp * ms, stamp, now_s=0.0)[1]
    # and far ahead (a source restarted with wall-clock stamps): another segment
    released += buffer.push(90_000 * ms, 90_000, now_s=0.0)[1] + buffer.drain()
    assert status == "ok" and buffer.late_frames == 1 and buffer.segments_started == 2
    assert [(r.item, r.frame_index, r.new_segment) for r in released] == [
        (5000, 0, False), (5010, 1, False), (5020, 2, False), (20, 3, True), (30, 4, False), (40, 5, False),
        (90_000, 6, True)]
    assert buffer.missing_frames == 0  # a jump is no lost frames
    # at 0.5 fps a period is 2 s: a 2 s step is the next frame, not a jump
    slow = ReorderBuffer(depth_frames=0, max_wait_s=1.0, frame_period_s=2.0, segment_jump_s=1.0)
    frames = [slow.push(s * 2000 * ms, s, 0.0)[1][0] for s in range(4)]
    assert slow.segments_started == 0 and [f.frame_index for f in frames] == [0, 1, 2, 3]
