"""foxglove_bridge: a live view of the plen graph in Foxglove, over its WebSocket protocol, without ROS tools.

On the pip-wheel install there is neither RViz2 nor the ROS foxglove_bridge; this node serves
the graph's data with the Foxglove SDK's WebSocket server (``ws://host:port``, protocol
``foxglove.websocket.v1``), in Foxglove's own schemas:

=========================== ================================ =========================================
Foxglove topic              schema                           from
=========================== ================================ =========================================
``/plen/particles``         foxglove.PointCloud              /plen/particles (all numeric fields, m)
``/plen/tracks``            foxglove.SceneUpdate             /plen/tracks: a line strip per live track
                                                             over its last ``trail_frames`` positions,
                                                             coloured by speed (viridis)
``/plen/preview``           foxglove.RawImage (mono8)        /plen/image_raw, block maximum over
                                                             ``preview_downsample`` px
``/plen/preview/particles`` foxglove.ImageAnnotations        the particles projected through
                                                             ``calibration_file`` (circles)
``/plen/diagnostics``       JSON                             /diagnostics: one line per node (monitor)
``/plen/log``               foxglove.Log                     /diagnostics: a line per level change
``/plen/tf``                foxglove.FrameTransform          plen_camera (x forward, z up) -> the
                                                             optical frame, once a second
=========================== ================================ =========================================

Frames and clouds are subscribed best-effort, keep-last 1 (tracks: keep-last 100, as every one
extends the trails), so that a slow viewer never slows the instrument; at most ``max_rate_hz``
times a second the newest cloud and track lines are sent, and a frame is made a preview, only
while a client subscribes (``superseded.*`` on /diagnostics counts what was not shown). A
preview waits for the cloud of its own frame (the locator's latency) and goes out with its
marks, so that marks and image always show the same frame; without a calibration, or while no
cloud arrives (no locator), previews go out at once. The layout
`config/foxglove_layout.json` arranges these topics in Foxglove.

The SDK's server speaks the protocol under the name ``foxglove.sdk.v1`` (the messages of
``foxglove.websocket.v1``): current Foxglove and Lichtblick connect; clients that offer only the
old name are refused in the handshake.
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass

import foxglove
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from foxglove.channels import (
    FrameTransformChannel,
    ImageAnnotationsChannel,
    LogChannel,
    PointCloudChannel,
    RawImageChannel,
    SceneUpdateChannel,
)
from foxglove.messages import Log, LogLevel
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2

from plen_driver import live_view
from plen_driver.live_view import DEFAULT_FRAME, VIEW_TOPICS
from plen_driver.monitor import LEVELS, StageState, format_line, update_stages, warnings
from plen_locate import topics
from plen_locate.common.clouds import CloudFormatError, cloud_to_array
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.images import ImageFormatError, image_to_array
from plen_locate.common.node_main import PlenNode, run_node
from plen_locate.common.params import declare_parameters, validator
from plen_locate.common.qos import diagnostics_qos
from plen_locate.common.stamps import stamp_to_ns
from plen_locate.settings import check_settings, setting, settings_of
from plen_msgs.msg import TrackArray

TRACKS_QUEUE_DEPTH = 100
#: previews held for the cloud of their frame (at max_rate_hz, 5 Hz: 3 s of locator latency)
PREVIEWS_WAITING = 16
#: without a cloud for this long, and for three frame intervals (no locator running), previews go out unmarked, s
CLOUDLESS_AFTER_S = 2.0
_LOG_LEVELS = {0: LogLevel.Info, 1: LogLevel.Warning, 2: LogLevel.Error, 3: LogLevel.Warning}
_DIAGNOSTICS_SCHEMA = {
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "nodes": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "level": {"type": "string"}, "line": {"type": "string"},
            "values": {"type": "object", "additionalProperties": {"type": "string"}}}}},
        "warnings": {"type": "array", "items": {"type": "string"}},
    },
}

@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge is built from, each setting declared once (its ROS parameters)."""

    host: str = setting("127.0.0.1", "Address the WebSocket server binds to (0.0.0.0 serves other machines; the "
                        "protocol has no authentication).", read_only=True)
    port: int = setting(8765, "WebSocket port; 0 picks a free one (logged at start).", minimum=0, maximum=65535,
                        read_only=True)
    max_rate_hz: float = setting(5.0, "Most messages per second on each view topic (the newest wins).",
                                 minimum=0.1, maximum=200.0, read_only=True)
    preview_downsample: int = setting(4, "Preview pixel = maximum of N x N frame pixels.", minimum=1, maximum=64)
    calibration_file: str = setting("", "Calibration YAML with a metric section: the preview marks the particles "
                                    "at their projected image positions ('' = no marks).", read_only=True)
    trail_frames: int = setting(20, "Positions per track line.", minimum=2, maximum=10000, read_only=True)
    max_tracks_drawn: int = setting(2000, "Most tracks drawn (the longest trails); the rest are counted as "
                                    "tracks_not_drawn.", minimum=1, maximum=1000000)
    speed_max_m_per_s: float = setting(0.0, "Speed at the top of the colour scale; 0 = the fastest track shown.",
                                       minimum=0.0, maximum=1000.0)
    line_width_px: float = setting(2.0, "Width of the track lines on screen.", minimum=0.1, maximum=50.0)
    mark_diameter_px: float = setting(6.0, "Diameter of the particle circles in the preview.", minimum=0.5,
                                      maximum=200.0)

    def __post_init__(self) -> None:
        check_settings(self)

    @staticmethod
    def from_parameters(values: dict) -> "BridgeConfig":
        """The config of the declared parameters' values (by name)."""
        return BridgeConfig(**{spec.name: values[spec.name] for spec in PARAMS})


PARAMS = settings_of(BridgeConfig)


def view_qos(depth: int = 1) -> QoSProfile:
    """Best effort, keep-last ``depth``: the viewer never holds back a publisher."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


def load_metric(path: str):
    """The metric model of a calibration file, or None for ''; ValueError when the file has no metric section."""
    if not path:
        return None
    from plen_locate.calibration import load_calibration

    metric = load_calibration(path).metric
    if metric is None:
        raise ValueError(f"{path} has no metric section: the particles cannot be projected into the preview")
    return metric


class FoxgloveBridge(PlenNode):
    """Subscribes the graph's topics and serves their views to Foxglove clients; see the module docstring."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("foxglove_bridge")
        self._server = None
        values = declare_parameters(self, PARAMS)
        self.config = BridgeConfig.from_parameters(values)
        self.add_on_set_parameters_callback(validator(PARAMS, self._apply))
        self.metric = load_metric(self.config.calibration_file)
        self.diagnostics = StageDiagnostics(self)
        self.superseded: Counter[str] = Counter()
        self._cloud = None                       # the newest cloud, not yet sent
        self._previews: OrderedDict = OrderedDict()  # stamp_ns -> preview waiting for its frame's cloud
        self._paired = None                      # (preview, cloud) of one frame, to send together
        self._recent_clouds: OrderedDict = OrderedDict()  # stamp_ns -> cloud, for a frame that comes after it
        self._next_preview_s = 0.0
        self._last_cloud_s = -float("inf")
        self._last_image_s = -float("inf")
        self._image_interval_s = 0.0
        self.trails = live_view.TrackTrails(self.config.trail_frames)
        self._tracks_header = None
        self.stages: dict[str, StageState] = {}
        self._stages_changed = False

        self.foxglove_context = foxglove.Context()
        ctx = self.foxglove_context
        self.channels = {
            "particles": PointCloudChannel(VIEW_TOPICS["particles"], context=ctx),
            "tracks": SceneUpdateChannel(VIEW_TOPICS["tracks"], context=ctx),
            "preview": RawImageChannel(VIEW_TOPICS["preview"], context=ctx),
            "marks": ImageAnnotationsChannel(VIEW_TOPICS["marks"], context=ctx),
            "diagnostics": foxglove.Channel(VIEW_TOPICS["diagnostics"], schema=_DIAGNOSTICS_SCHEMA, context=ctx),
            "log": LogChannel(VIEW_TOPICS["log"], context=ctx),
            "tf": FrameTransformChannel(VIEW_TOPICS["tf"], context=ctx),
        }
        self._frames_seen = {DEFAULT_FRAME}
        qos = qos or view_qos()
        self.create_subscription(Image, topics.IMAGE_RAW, self._on_image, qos)
        self.create_subscription(PointCloud2, topics.PARTICLES, self._on_cloud, qos)
        # every TrackArray extends the trails, so a burst is queued rather than replaced
        self.create_subscription(TrackArray, topics.TRACKS, self._on_tracks, view_qos(TRACKS_QUEUE_DEPTH))
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diagnostics, diagnostics_qos())
        self._server = foxglove.start_server(name="plen", host=self.config.host, port=self.config.port,
                                             context=ctx)
        self.create_timer(1.0 / self.config.max_rate_hz, self._send)
        self.create_timer(1.0, self._send_transforms)
        marks = "marks the particles" if self.metric is not None else "no particle marks (no calibration_file)"
        self.get_logger().info(f"serving ws://{self.config.host}:{self._server.port} "
                               f"(Foxglove: open connection, Foxglove WebSocket, or {self._server.app_url()}); "
                               f"preview {marks}")

    def _apply(self, changed: dict) -> None:
        self.config = dataclasses.replace(self.config, **changed)

    # ---- input: keep the newest, count what is replaced unseen --------------------------------
    def _on_image(self, msg: Image) -> None:
        """Make a preview at most max_rate_hz; with marks to draw, it waits for its frame's cloud."""
        self.diagnostics.frame_in()
        now = time.monotonic()
        if self._last_image_s > -float("inf"):
            self._image_interval_s = now - self._last_image_s
        self._last_image_s = now
        if now < self._next_preview_s or not self.channels["preview"].has_sinks():
            self.superseded["image"] += 1
            return
        self._next_preview_s = now + 1.0 / self.config.max_rate_hz
        preview = self._preview(msg)
        if preview is None:
            return
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if stamp_ns in self._recent_clouds:                 # the cloud came first
            self._paired = (preview, self._recent_clouds[stamp_ns])
            return
        # no locator running (no cloud for three frame intervals, at least 2 s), or nothing to mark
        if self.metric is None or now - self._last_cloud_s > max(CLOUDLESS_AFTER_S, 3.0 * self._image_interval_s):
            self.channels["preview"].log(preview)
            return
        self._previews[stamp_ns] = preview
        while len(self._previews) > PREVIEWS_WAITING:
            self._previews.popitem(last=False)
            self.superseded["preview_unpaired"] += 1

    def _on_cloud(self, msg: PointCloud2) -> None:
        self.diagnostics.frame_in()
        self._last_cloud_s = time.monotonic()
        stamp_ns = stamp_to_ns(msg.header.stamp)
        preview = self._previews.pop(stamp_ns, None)
        if preview is not None:
            self._paired = (preview, msg)
        self._recent_clouds[stamp_ns] = msg
        while len(self._recent_clouds) > PREVIEWS_WAITING:
            self._recent_clouds.popitem(last=False)
        if self._cloud is not None:
            self.superseded["cloud"] += 1
        self._cloud = msg

    def _on_tracks(self, msg: TrackArray) -> None:
        if not self.channels["tracks"].has_sinks():
            return
        n = len(msg.tracks)
        ids = np.fromiter((t.id for t in msg.tracks), np.uint64, n)
        xyz = np.array([(t.position.x, t.position.y, t.position.z) for t in msg.tracks], float).reshape(n, 3)
        velocity = np.array([(t.velocity.x, t.velocity.y, t.velocity.z) for t in msg.tracks], float).reshape(n, 3)
        self.trails.update(ids, xyz, np.linalg.norm(velocity, axis=1))
        self._tracks_header = msg.header

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for previous, state in update_stages(self.stages, msg.status, time.monotonic()):
            message = state.status.message
            if previous is None or (previous.level, previous.status.message) != (state.level, message):
                self.channels["log"].log(Log(timestamp=live_view.timestamp(stamp_to_ns(msg.header.stamp)),
                                             level=_LOG_LEVELS.get(state.level, LogLevel.Unknown),
                                             message=f"{LEVELS.get(state.level, '?')}: {message}",
                                             name=state.status.name))
        self._stages_changed = True

    # ---- output, at most max_rate_hz ---------------------------------------------------------
    def _send(self) -> None:
        started = time.perf_counter()
        cloud, self._cloud = self._cloud, None
        paired, self._paired = self._paired, None
        sent = 0
        if cloud is not None and self.channels["particles"].has_sinks():
            sent += self._send_cloud(cloud)
        if paired is not None:
            sent += self._send_marked_preview(*paired)
        if self._tracks_header is not None:
            lines, left_out = self.trails.lines(self.config.max_tracks_drawn)
            header, self._tracks_header = self._tracks_header, None
            self.channels["tracks"].log(live_view.track_scene(
                lines, stamp_to_ns(header.stamp), self._frame_of(header), self.config.speed_max_m_per_s,
                self.config.line_width_px))
            self.diagnostics.set("tracks_not_drawn", left_out)
        if self._stages_changed:
            self._stages_changed = False
            self.channels["diagnostics"].log(self.diagnostics_summary())
        for kind, n in self.superseded.items():
            self.diagnostics.set(f"superseded.{kind}", n)
        if sent:
            self.diagnostics.frame_out(time.perf_counter() - started)

    def _send_transforms(self) -> None:
        now_ns = time.time_ns()
        for frame in sorted(self._frames_seen - {live_view.BODY_FRAME}):
            self.channels["tf"].log(live_view.optical_frame_transform(frame, now_ns))

    def _frame_of(self, header) -> str:
        frame = header.frame_id or DEFAULT_FRAME
        self._frames_seen.add(frame)
        return frame

    def _preview(self, msg: Image):
        """The frame's preview as a foxglove.RawImage, or None (counted) for a frame plen cannot read."""
        try:
            pixels = image_to_array(msg)
        except ImageFormatError as error:
            self.diagnostics.skip(f"image_{error.kind}", message=f"frame not shown: {error}")
            return None
        preview = live_view.preview_pixels(pixels, self.config.preview_downsample)
        return live_view.raw_image(preview, stamp_to_ns(msg.header.stamp), self._frame_of(msg.header))

    def _points(self, msg: PointCloud2) -> np.ndarray | None:
        try:
            return live_view.finite_points(cloud_to_array(msg))
        except CloudFormatError as error:
            self.diagnostics.skip(f"cloud_{error.kind}", message=f"cloud not shown: {error}")
            return None

    def _send_cloud(self, msg: PointCloud2) -> int:
        points = self._points(msg)
        if points is None:
            return 0
        self.channels["particles"].log(live_view.point_cloud(points, stamp_to_ns(msg.header.stamp),
                                                             self._frame_of(msg.header)))
        return 1

    def _send_marked_preview(self, preview, cloud: PointCloud2) -> int:
        """A preview and the marks of its own frame's particles, one after the other."""
        self.channels["preview"].log(preview)
        points = self._points(cloud) if self.channels["marks"].has_sinks() else None
        if points is None:
            return 1
        try:
            x_px, y_px = live_view.project_particles(self.metric, points)
        except ArithmeticError as error:
            self.diagnostics.skip("marks_projection", message=f"particles not marked: {error}")
            return 1
        self.channels["marks"].log(live_view.particle_marks(x_px, y_px, self.config.preview_downsample,
                                                            stamp_to_ns(cloud.header.stamp),
                                                            self.config.mark_diameter_px))
        return 1

    def diagnostics_summary(self) -> dict:
        """The JSON message of /plen/diagnostics: every node's status line (as `monitor` prints it) and warnings."""
        now = time.monotonic()
        nodes = [{"name": name, "level": LEVELS.get(state.level, "?"), "line": format_line(name, state, now),
                  "values": state.values} for name, state in sorted(self.stages.items())]
        return {"stamp_ns": time.time_ns(), "nodes": nodes, "warnings": warnings(self.stages)}

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()


def main(args: list[str] | None = None) -> int:
    """Run the bridge until Ctrl-C (`ros2 run plen_driver foxglove_bridge`)."""
    return run_node(FoxgloveBridge, args)


if __name__ == "__main__":
    raise SystemExit(main())
