"""tracker_node: live particle tracking of the locator's clouds.

Subscribes ``/plen/particles`` (sensor_msgs/PointCloud2, x y z float32 in metres, camera optical
frame), puts frames back in stamp order (`plen_track.reorder.ReorderBuffer`), runs the streaming
`plen_track.tracker.Tracker` (in mm and frames) and publishes, every frame,

- ``/plen/tracks`` plen_msgs/TrackArray (SI: m, m/s, m/s^2; velocities converted with the
  frame period, configured or estimated from the stamps),
- ``/plen/track_markers`` visualization_msgs/MarkerArray: DELETEALL, then one LINE_STRIP per
  live track over its recent positions, coloured by speed (only while someone subscribes, at
  most every ``marker_period_s``).

Malformed clouds (missing x/y/z, unreadable layout) are logged, counted on /diagnostics and
skipped; NaN rows are dropped and counted; a cloud with zero points is a frame without
particles. Late frames (older than one already tracked) and duplicates are counted and dropped;
stamp gaps are counted and passed to the tracker as skipped frame indices. Stamps that jump by
more than ``segment_jump_s`` (a restarted source) start a new segment: a fresh tracker, logged and
counted (``segments_started``); track ids go on from the previous segment's.

Frames a locator skipped on purpose (behind in live mode, refused input) are announced by header
on ``/plen/skipped_frames``: each takes its place in the reorder buffer as a hole, so the frames
after it leave at once instead of waiting for it, and the tracker bridges it (the next frame's
index jumps past it; tracks are predicted across, up to ``max_prediction_frames``). Bridged holes
are counted (``bridged_frames``), never as lost.

Tracking runs in a worker thread fed by the subscription (clouds in, reorder buffer, queue), so
the node answers Ctrl-C and parameter requests while a large cloud is being tracked.
"""
from __future__ import annotations

import heapq
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import Point
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from plen_locate import topics
from plen_locate.common.clouds import CloudFormatError, cloud_to_array
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.live_input import take_waiting
from plen_locate.common.node_main import PlenNode, Worker, run_node
from plen_locate.common.params import declare_parameters, validator
from plen_locate.common.qos import SKIPPED_FRAMES_DEPTH, data_qos
from plen_locate.common.stamps import ns_to_stamp, stamp_to_ns
from plen_locate.settings import check_settings, config_from_mapping, setting, settings_of
from plen_msgs.msg import TrackArray
from plen_track.kernels import warm_up as warm_up_kernels
from plen_track.reorder import ReleasedFrame, ReorderBuffer
from plen_track.track_cdr import serialize_track_array
from plen_track.tracker import Tracker, TrackerConfig, TrackState

MM_PER_M = 1000.0
#: the reorder buffer's item for a frame a locator announced as skipped: a hole the tracker bridges
SKIPPED_FRAME = object()

@dataclass(frozen=True)
class TrackerNodeConfig:
    """Everything the node is built from: the `TrackerConfig` and the node's own settings."""

    tracker: TrackerConfig = TrackerConfig()
    frame_period_s: float = setting(0.0, "Expected frame period; 0 estimates it from the stamps. Sets the m/s "
                                    "conversion and how stamp gaps count as lost frames.", minimum=0.0, maximum=3600.0)
    reorder_depth_frames: int = setting(4, "Frames held back to restore stamp order across locator shards (latency "
                                        "in frames); 0 = no reordering.", minimum=0, maximum=1000, read_only=True)
    reorder_max_wait_s: float = setting(0.5, "A held frame is tracked after waiting this long even if the reorder "
                                        "buffer is not full.", minimum=0.0, maximum=60.0)
    segment_jump_s: float = setting(5.0, "Stamps jumping back or ahead by more (and by 10 frame periods) start a "
                                    "new track segment (a restarted source); smaller steps back are late frames, "
                                    "smaller gaps lost frames.", minimum=1e-3, maximum=1e6, read_only=True)
    marker_period_s: float = setting(0.2, "Least time between two MarkerArrays (building ~1000 line strips takes "
                                     "tens of ms in Python); 0 = every frame.", minimum=0.0, maximum=3600.0)
    marker_history_frames: int = setting(20, "Positions per track line in the markers.", minimum=2, maximum=10000)
    marker_speed_max_m_per_s: float = setting(0.05, "Speed drawn red (0 blue) in the markers.",
                                              minimum=1e-9, maximum=1e6)
    marker_line_width_m: float = setting(0.0002, "Width of the marker lines.", minimum=1e-9, maximum=10.0)
    # keep-last: a cloud arriving while `qos_depth` older ones still wait in the subscription pushes the oldest
    # out unseen. 10 was lost in live mode at 400 frames/s on a loaded machine (a burst of clouds after a slow
    # locator step, while the executor turned through skip notices); a cloud is ~30 kB at 1000 particles
    qos_depth: int = setting(100, "Queue depth of the subscription and publishers (reliable, keep-last).",
                             minimum=1, maximum=10000, read_only=True)

    def __post_init__(self) -> None:
        check_settings(self)

    @staticmethod
    def from_parameters(values: dict) -> "TrackerNodeConfig":
        """Config from parameter values (`PARAMS`); ValueError for a bad value or combination."""
        tracker = config_from_mapping(TrackerConfig, {s.name: values[s.name] for s in _TRACKER_PARAMS},
                                      "tracker_node parameters")
        return TrackerNodeConfig(tracker=tracker, **{s.name: values[s.name] for s in _NODE_PARAMS})


_TRACKER_PARAMS = settings_of(TrackerConfig)
_NODE_PARAMS = settings_of(TrackerNodeConfig)
PARAMS = _TRACKER_PARAMS + _NODE_PARAMS


def speed_colour(fraction: float) -> ColorRGBA:
    """Blue (0) -> green (0.5) -> red (1) for a speed as a fraction of the scale's top."""
    f = float(np.clip(fraction, 0.0, 1.0))
    return ColorRGBA(r=max(0.0, 2 * f - 1), g=1.0 - abs(2 * f - 1), b=max(0.0, 1 - 2 * f), a=1.0)


class TrackerNode(PlenNode):
    """Thin ROS shell around `Tracker`; see the module docstring."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("tracker_node")
        self.worker = Worker(self._track_loop, "track")
        values = declare_parameters(self, PARAMS)
        self.config = TrackerNodeConfig.from_parameters(values)
        self._values = dict(values)
        self.add_on_set_parameters_callback(validator(PARAMS, self._apply))
        self.log_startup("loading the tracker's numba kernels (compiled by ./plen setup) or compiling them")
        warm_up_kernels()  # before the first cloud, so that it is not the slow one
        self.tracker = Tracker(self.config.tracker)
        self._tracker_lock = threading.Lock()  # the worker tracks, parameter changes reconfigure
        self.reorder = ReorderBuffer(self.config.reorder_depth_frames, self.config.reorder_max_wait_s,
                                     self.config.frame_period_s, self.config.segment_jump_s)
        self._released: queue.Queue[ReleasedFrame] = queue.Queue(maxsize=self.config.qos_depth)
        qos = qos or data_qos(self.config.qos_depth)
        expected_rate = 1.0 / self.config.frame_period_s if self.config.frame_period_s > 0 else 0.0
        self.diagnostics = StageDiagnostics(self, expected_rate_hz=expected_rate)
        self.tracks_publisher = self.create_publisher(TrackArray, topics.TRACKS, qos)
        self.markers_publisher = self.create_publisher(MarkerArray, topics.TRACK_MARKERS, qos)
        self.subscription = self.create_subscription(PointCloud2, topics.PARTICLES, self._on_cloud, qos)
        self.skipped_subscription = self.create_subscription(Header, topics.SKIPPED_FRAMES, self._on_skipped,
                                                             data_qos(SKIPPED_FRAMES_DEPTH))
        self._flush_timer = self.create_timer(max(0.01, self.config.reorder_max_wait_s / 2), self._flush)
        self._lines: dict[int, deque] = {}
        self._last_markers_s = -float("inf")
        self._frame_id = "plen_camera_optical"
        self.nan_rows_dropped = 0
        self.empty_clouds = 0
        self.frames_tracked = 0
        self.frames_bridged = 0
        self.late_skipped_notices = 0
        self._pending_holes: list[tuple[int, float]] = []  # (stamp ns, arrival s) of announced skipped frames
        self._newest_cloud_ns: int | None = None
        self._last_tracked_stamp_ns: int | None = None
        self.worker.start()
        self.get_logger().info(f"tracking {topics.PARTICLES} -> {topics.TRACKS}, {topics.TRACK_MARKERS} "
                               f"({self.config.tracker})")

    # ------------------------------------------------------------------ parameters
    def _apply(self, changed: dict) -> str | None:
        values = {**self._values, **changed}
        try:
            config = TrackerNodeConfig.from_parameters(values)
        except ValueError as error:
            return str(error)
        try:
            with self._tracker_lock:
                self.tracker.reconfigure(config.tracker)
        except ValueError as error:
            return str(error)
        self._values = values
        self.config = config
        self.reorder.frame_period_s = config.frame_period_s
        self.reorder.max_wait_s = config.reorder_max_wait_s
        self.diagnostics.expected_rate_hz = 1.0 / config.frame_period_s if config.frame_period_s > 0 else 0.0
        return None

    # ------------------------------------------------------------------ input
    def _on_cloud(self, msg: PointCloud2) -> None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
        # the executor takes one message per subscription in turn, so a burst of skip notices falls behind
        # the clouds that follow it: take them all now, and let the holes before this frame in first
        for header in take_waiting(self.skipped_subscription):
            heapq.heappush(self._pending_holes, (stamp_to_ns(header.stamp), time.monotonic()))
        self._push_holes(before_ns=stamp_ns)
        newest = self._newest_cloud_ns
        restarted = newest is not None and stamp_ns < newest - self.config.segment_jump_s * 1e9
        self._newest_cloud_ns = stamp_ns if restarted or newest is None else max(stamp_ns, newest)
        self.diagnostics.frame_in()
        try:
            points = cloud_to_array(msg, ("x", "y", "z"))
        except CloudFormatError as error:
            self.diagnostics.skip(error.kind)
            self.get_logger().warning(f"skipped cloud of stamp {stamp_ns} ns: {error}", throttle_duration_sec=2.0)
            return
        xyz_mm = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64) * MM_PER_M
        finite = np.isfinite(xyz_mm).all(axis=1)
        n_bad = int((~finite).sum())
        if n_bad:
            self.nan_rows_dropped += n_bad
            self.diagnostics.skip("nan_rows", n_bad)
            self.get_logger().warning(f"cloud of stamp {stamp_ns} ns: dropped {n_bad} of {len(xyz_mm)} points "
                                      "with NaN/inf coordinates", throttle_duration_sec=2.0)
            xyz_mm = xyz_mm[finite]
        if len(points) == 0:
            self.empty_clouds += 1
            self.diagnostics.set("empty_clouds", self.empty_clouds)
        if msg.header.frame_id:
            self._frame_id = msg.header.frame_id
        status, released = self.reorder.push(stamp_ns, xyz_mm, time.monotonic())
        if status != "ok":
            self.diagnostics.skip(f"{status}_frames")
            self.get_logger().warning(f"{status} cloud of stamp {stamp_ns} ns dropped (the tracker is already "
                                      f"past it by less than segment_jump_s; raise reorder_depth_frames for more "
                                      "locator shards)", throttle_duration_sec=2.0)
        self._hand_over(released)

    def _on_skipped(self, header: Header) -> None:
        """A frame a locator skipped: a hole in the stream, so the frames after it need not wait for it."""
        heapq.heappush(self._pending_holes, (stamp_to_ns(header.stamp), time.monotonic()))
        self._push_holes()

    def _push_holes(self, before_ns: int | None = None) -> None:
        """Holes into the reorder buffer: those before ``before_ns`` (default: the newest cloud), and any
        that waited ``reorder_max_wait_s``; a hole ahead of every cloud waits, as a hole announced
        before the cloud of an earlier frame must not push that frame out as late."""
        limit = self._newest_cloud_ns if before_ns is None else before_ns
        now = time.monotonic()
        while self._pending_holes and ((limit is not None and self._pending_holes[0][0] < limit)
                                       or now - self._pending_holes[0][1] >= self.config.reorder_max_wait_s):
            stamp_ns, _ = heapq.heappop(self._pending_holes)
            status, released = self.reorder.push(stamp_ns, SKIPPED_FRAME, now)
            if status != "ok":  # already passed (then counted as a gap) or announced twice: nothing to hold
                self.late_skipped_notices += 1
                self.diagnostics.set("late_skipped_notices", self.late_skipped_notices)
            self._hand_over(released)

    def _flush(self) -> None:
        # the cloud publishers this node's reader has matched (its side of discovery, which the locators'
        # own matched count does not show): a graph can wait for it before its first frame
        self.diagnostics.set("matched_cloud_publishers", self.subscription.get_publisher_count())
        self._push_holes()
        self._hand_over(self.reorder.due(time.monotonic()))

    def _hand_over(self, frames: list[ReleasedFrame]) -> None:
        """Queue released frames for the worker; waits while it is behind (back-pressure into DDS)."""
        for frame in frames:
            while not self.stop_requested:
                try:
                    self._released.put(frame, timeout=0.1)
                    break
                except queue.Full:
                    continue

    # ------------------------------------------------------------------ tracking and output
    def _track_loop(self) -> None:
        while not self.worker.stopping:
            try:
                frame = self._released.get(timeout=0.1)
            except queue.Empty:
                continue
            self._track(frame)

    def _track(self, frame: ReleasedFrame) -> None:
        t0 = time.perf_counter()
        if frame.new_segment:
            self._start_segment(frame.stamp_ns)
        if frame.missing_before:
            self.diagnostics.skip("gap_frames", frame.missing_before)
            self.get_logger().warning(f"{frame.missing_before} frame(s) missing before stamp {frame.stamp_ns} ns "
                                      f"(period {self.reorder.period_s * 1e3:.3f} ms)", throttle_duration_sec=2.0)
        if frame.item is SKIPPED_FRAME:
            self.frames_bridged += 1  # the next frame's index jumps past it: the tracker predicts across
            self.diagnostics.set("bridged_frames", self.frames_bridged)
            return
        with self._tracker_lock:
            cpu_s = time.thread_time()
            result = self.tracker.next_frame(frame.item, frame.stamp_ns, frame.frame_index)
            cpu_s = time.thread_time() - cpu_s
            max_ratio = self.tracker.max_displacement_to_spacing
        self._last_tracked_stamp_ns = frame.stamp_ns
        with self.worker.guard:
            if self.worker.closed:
                return
            self.frames_tracked += 1
            self.tracks_publisher.publish(self._track_array(result))
            self._update_lines(result)
            now = time.monotonic()
            if (self.markers_publisher.get_subscription_count() > 0
                    and now - self._last_markers_s >= self.config.marker_period_s):
                self._last_markers_s = now
                self.markers_publisher.publish(self._markers(result))
        self.diagnostics.set("tracks", int((result.state != TrackState.ENDED).sum()))
        self.diagnostics.set("frame_period_ms", self.reorder.period_s * 1e3)
        self.diagnostics.set("reordered_frames", self.reorder.reordered_frames)
        # the displacement-to-spacing ratio the tracker met (NaN: too few links to tell) and the worst so far
        if np.isfinite(result.displacement_to_spacing):
            self.diagnostics.set("displacement_to_spacing", float(result.displacement_to_spacing))
        self.diagnostics.set("max_displacement_to_spacing", float(max_ratio))
        self.diagnostics.stage_times({"track": cpu_s * 1e3})   # Tracker.next_frame, CPU ms of the worker thread
        self.diagnostics.frame_out(time.perf_counter() - t0)

    def _start_segment(self, stamp_ns: int) -> None:
        """A fresh tracker for a stream whose stamps jumped; the old segment's tracks are dropped."""
        with self._tracker_lock:
            # the ids go on from the last segment's: a track id stays unique over the node's run
            self.tracker = Tracker(self.config.tracker, first_track_id=self.tracker.next_track_id)
        self._lines = {}
        self.diagnostics.set("segments_started", self.reorder.segments_started)
        self.get_logger().warning(
            f"stamps jumped from {self._last_tracked_stamp_ns} to {stamp_ns} ns (a restarted source?): new track "
            f"segment {self.reorder.segments_started}, its track ids start at {self.tracker.next_track_id}")

    def _header(self, stamp_ns: int) -> Header:
        return Header(stamp=ns_to_stamp(stamp_ns), frame_id=self._frame_id)

    def _track_array(self, result) -> bytes:
        """The TrackArray of a frame, serialised (see `plen_track.track_cdr`), in SI units."""
        period = self.reorder.period_s
        per_s = 1.0 / period if period > 0 else 0.0
        stamp = ns_to_stamp(result.stamp_ns)
        return serialize_track_array(
            stamp.sec, stamp.nanosec, self._frame_id, int(result.frame_index), result.track_id,
            result.position_mm / MM_PER_M, result.velocity_mm_per_frame * (per_s / MM_PER_M),
            result.acceleration_mm_per_frame2 * (per_s * per_s / MM_PER_M), result.n_frames,
            result.first_stamp_ns, result.state)

    def _update_lines(self, result) -> None:
        alive = result.state != TrackState.ENDED
        history = self.config.marker_history_frames
        lines = {}
        for track_id, p in zip(result.track_id[alive].tolist(), (result.position_mm[alive] / MM_PER_M).tolist()):
            line = self._lines.get(track_id)
            if line is None or line.maxlen != history:
                line = deque(line or (), maxlen=history)
            line.append(p)
            lines[track_id] = line
        self._lines = lines

    def _markers(self, result) -> MarkerArray:
        header = self._header(result.stamp_ns)
        markers = [Marker(header=header, ns="plen_tracks", action=Marker.DELETEALL)]
        period = self.reorder.period_s
        speed = np.linalg.norm(result.velocity_mm_per_frame, axis=1) / MM_PER_M / period if period > 0 else \
            np.zeros(len(result.track_id))
        speed_of = dict(zip(result.track_id.tolist(), speed.tolist()))
        width = self.config.marker_line_width_m
        top = self.config.marker_speed_max_m_per_s
        for track_id, line in self._lines.items():
            if len(line) < 2:
                continue
            marker = Marker(header=header, ns="plen_tracks", id=track_id % 2**31, type=Marker.LINE_STRIP,
                            action=Marker.ADD, color=speed_colour(speed_of.get(track_id, 0.0) / top))
            marker.scale.x = width
            marker.pose.orientation.w = 1.0
            marker.points = [Point(x=x, y=y, z=z) for x, y, z in line]
            markers.append(marker)
        return MarkerArray(markers=markers)

    def close(self) -> None:
        # frames still held or queued are not tracked any more: the graph is shutting down
        self.worker.stop(timeout_s=1.0)
        if not hasattr(self, "reorder"):  # construction failed
            return
        self.get_logger().info(
            f"tracked {self.frames_tracked} frames ({len(self.reorder) + self._released.qsize()} still buffered "
            f"at shutdown, {self.reorder.segments_started} new segment(s)); "
            f"skipped: {dict(self.diagnostics.skipped)}; NaN rows dropped {self.nan_rows_dropped}; "
            f"empty clouds {self.empty_clouds}")


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(TrackerNode, args)
