"""replay_node: publishes recorded frames (image files or a rosbag2 bag) as sensor_msgs/Image.

Stamps (``stamps``): by default a bag's frames keep their recorded stamps and image files get
``wall clock at start + index / fps`` (``ros2 topic delay`` then means something); ``wall_clock``
shifts a bag's stamps to start at the wall clock too, ``source`` keeps ``index / fps`` from 0 for
files. Pacing follows the stamps over all passes (``repeat``), so a wrap keeps the frame period. With
``mode`` ``refocus_set`` the source is a directory of RxLive export sets
(`plen_locate.refocus.rxlive_io`: ``<name>_Focus_Depth`` and ``_Depth_Far|Mid|Near`` files) and
each set goes out as four images with one stamp: the total focus (mono8/mono16) on
``<refocus_topic_prefix>/focus`` and the three depth maps (32FC1) on ``.../depth_far``,
``.../depth_mid``, ``.../depth_near``, what refocus_node subscribes. With
reliable QoS the node waits until ``wait_for_subscribers`` subscribers are matched and, at
``rate`` 0 (as fast as possible), waits for each frame to be acknowledged before the next, so
that replay drops nothing. Unreadable frames are logged, counted (``/diagnostics``) and skipped.
"""
from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass

from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image

from plen_driver.mapped_bag import NotMapped, mapped_messages
from plen_locate import topics
from plen_locate.bags import BagError, typestore
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.image_cdr import SerializedImage, image_cdr
from plen_locate.common.node_main import SUBSCRIBER_POLL_S, PlenNode, Worker, run_node
from plen_locate.common.params import declare_parameters, validator
from plen_locate.common.qos import data_qos
from plen_locate.common.rcl_serialized import publish_serialized
from plen_locate.settings import check_settings, setting, settings_of
from plen_locate.sources import (
    SourceFrame,
    bag_frames,
    image_file_frames,
    image_message_frame,
    is_bag,
    list_image_files,
)

NS_PER_S = 1_000_000_000

@dataclass
class ReplayConfig:
    """Everything replay_node is built from, each setting declared once (its ROS parameters)."""

    source: str = setting("", "Image directory, image file, or rosbag2 bag (directory or .mcap/.db3) to replay "
                          "(mode refocus_set: a directory of RxLive export sets).", read_only=True)
    bag_topic: str = setting(topics.IMAGE_RAW, "Image topic to read from a bag.", read_only=True)
    topic: str = setting(topics.IMAGE_RAW, "Topic the frames are published on.", read_only=True)
    frame_id: str = setting("", "frame_id of published frames; empty keeps the bag's, or plen_camera_optical for "
                            "image files.", read_only=True)
    fps: float = setting(10.0, "Frame rate of image files: sets their stamps and the replay timing.",
                         minimum=0.001, maximum=100000.0, unit="Hz")
    rate: float = setting(1.0, "Replay speed relative to the recorded timing; 0 = as fast as the subscribers "
                          "acknowledge.", minimum=0.0, maximum=1000.0)
    repeat: int = setting(1, "Passes over the recording (0 = endless); later passes keep increasing stamps.",
                          minimum=0)
    stamps: str = setting("auto", "Frame stamps: auto (a bag's recorded ones, wall clock at start + index/fps for "
                          "image files), wall_clock (both start at the wall clock), source (a bag's, or index/fps "
                          "from 0).", choices=("auto", "wall_clock", "source"), read_only=True)
    start_offset_s: float = setting(0.0, "Skip the frames of the first seconds of the recording.", minimum=0.0)
    wait_for_subscribers: int = setting(1, "Subscribers to wait for before the first frame.", minimum=0,
                                        maximum=1000)
    qos_depth: int = setting(20, "Publisher queue depth (reliable, keep-last); at rate 0 at most half of it is "
                             "unacknowledged at any time.", minimum=2, maximum=10000, read_only=True)
    shutdown_when_done: bool = setting(True, "End the process after the last frame was acknowledged.")
    flow_control_topic: str = setting("", "End-to-end flow control: a downstream topic whose messages carry the "
                                      "frames' stamps (e.g. " + topics.TRACKS + "); at most max_in_flight frames are "
                                      "published ahead of it. Empty = off.", read_only=True)
    max_in_flight: int = setting(4, "Frames published but not yet seen on flow_control_topic.", minimum=1,
                                 maximum=10000)
    flow_control_timeout_s: float = setting(10.0, "A frame not seen downstream after this long is counted as "
                                            "'downstream_timeout' and no longer waited for.", minimum=0.1,
                                            maximum=3600.0)
    mode: str = setting("frames", "frames: raw frames from image files or a bag; refocus_set: a directory of RxLive "
                        "export sets, each published as focus + three depth maps with one stamp.",
                        choices=("frames", "refocus_set"), read_only=True)
    refocus_topic_prefix: str = setting(topics.REFOCUS_PREFIX, "refocus_set mode: the four topics are <prefix>/focus, "
                                        "<prefix>/depth_far, <prefix>/depth_mid, <prefix>/depth_near (topic is not "
                                        "used).", read_only=True)
    refocus_byte_order: str = setting("little", "refocus_set mode: byte order of the float32 depth in the RGBA "
                                      "channels (little: R holds the least significant byte).",
                                      choices=("little", "big"), read_only=True)

    def __post_init__(self) -> None:
        check_settings(self)


PARAMS = settings_of(ReplayConfig)


def refocus_set_frames(directory: str, fps: float, byte_order: str = "little"):
    """SourceFrame items of a directory of RxLive export sets, stamped ``index / fps``.

    ``pixels`` is (focus, far, mid, near): the total focus and the depth maps of the
    ``_Depth_Far``, ``_Depth_Mid``, ``_Depth_Near`` files, as read; an unreadable set has
    ``pixels`` None and ``error`` naming the file.
    """
    from plen_locate.refocus.rxlive_io import RxLiveFormatError, find_rxlive_sets, read_rxlive_set

    for index, name in enumerate(find_rxlive_sets(directory)):
        stamp_ns = round(index * NS_PER_S / fps)
        try:
            export = read_rxlive_set(directory, name, byte_order)  # maps 0, 1, 2 = Far, Mid, Near files
            yield SourceFrame(index, stamp_ns, (export.focus, *export.depth_maps), name)
        except (RxLiveFormatError, OSError) as error:
            yield SourceFrame(index, stamp_ns, None, name, error=str(error))


def _check_source(source: str, mode: str) -> None:
    """Raise FileNotFoundError / ValueError, naming the source, when it holds nothing to replay."""
    from pathlib import Path

    from plen_locate.bags import bag_paths

    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"source {source}: no such file or directory")
    if mode == "refocus_set":
        return
    if is_bag(path):
        try:
            bag_paths(path)
        except BagError as error:
            raise ValueError(str(error)) from None
    else:
        list_image_files(path)  # an empty directory: "no PNG or TIFF files"


class ReplayNode(PlenNode):
    """Publishes a recording's frames on ``config.topic``; the work runs in its own thread."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("replay_node")
        self.worker = Worker(self._replay, "replay")
        self.config = ReplayConfig(**declare_parameters(self, PARAMS))
        self.add_on_set_parameters_callback(validator(PARAMS, self._apply))
        if not self.config.source:
            raise ValueError("parameter 'source' is empty: give an image directory or a bag")
        _check_source(self.config.source, self.config.mode)  # nothing to replay: one line, exit 2
        self.diagnostics = StageDiagnostics(self, expected_rate_hz=0.0)
        qos = qos or data_qos(self.config.qos_depth)
        self.depth_publishers = []
        if self.config.mode == "refocus_set":
            focus, *depths = topics.refocus_topics(self.config.refocus_topic_prefix)
            self.publisher = self.create_publisher(Image, focus, qos)
            self.depth_publishers = [self.create_publisher(Image, topic, qos) for topic in depths]
        else:
            self.publisher = self.create_publisher(Image, self.config.topic, qos)
        self.frames_published = 0
        self.flow = DownstreamFlow(self, self.config) if self.config.flow_control_topic else None
        self.done = threading.Event()
        self._stamp_shift_ns = 0  # added to the source's stamps: wall-clock start, then one span per pass
        self._pacing_origin: tuple[float, int] | None = None  # (monotonic s, stamp ns) of the first frame
        self._last_paced: tuple[float, int] | None = None  # the same of the frame last sent
        self._read_ms = 0.0  # how long the source took to give the current frame
        self.worker.start()

    def _apply(self, changed: dict) -> str | None:
        for name, value in changed.items():
            setattr(self.config, name, value)
        if "rate" in changed and self._last_paced is not None:
            self._set_pacing_origin(*self._last_paced)  # a new speed from the frame last sent on, not from the start
        return None

    def _frames(self):
        source = self.config.source
        if self.config.mode == "refocus_set":
            return refocus_set_frames(source, self.config.fps, self.config.refocus_byte_order)
        if is_bag(source):
            return self._bag_frames(source, self.config.bag_topic)
        return image_file_frames(list_image_files(source), self.config.fps)

    def _bag_frames(self, source: str, topic: str):
        """A bag's frames as recorded (serialized, republished as they are): views on the mapped file where it can.

        `plen_driver.mapped_bag` reads uncompressed MCAP in place; any other bag is read with rosbags.
        """
        try:
            messages = mapped_messages(source, [topic])
        except NotMapped as reason:
            self.get_logger().info(f"reading {source} with rosbags, not in place: {reason}")
            return bag_frames(source, topic, serialized=True)
        store = typestore()
        return (image_message_frame(store, message, index, f"{source}:{topic}#{index}", serialized=True)
                for index, message in enumerate(messages))

    def _timed_frames(self):
        """`_frames`, keeping the time each took to read (``_read_ms``) for the per-frame stage times."""
        frames = iter(self._frames())
        while True:
            started = time.thread_time()  # CPU time, like the locators' node_ms (common.diagnostics.FrameClock)
            frame = next(frames, None)
            self._read_ms = 1e3 * (time.thread_time() - started)
            if frame is None:
                return
            yield frame

    def _wait_for_subscribers(self) -> bool:
        wanted = self.config.wait_for_subscribers
        if wanted:
            self.get_logger().info(f"waiting for {wanted} subscriber(s) on "
                                   f"{', '.join(p.topic_name for p in self._image_publishers())}")
        while not self.worker.stopping and min(p.get_subscription_count() for p in self._image_publishers()) < wanted:
            time.sleep(SUBSCRIBER_POLL_S)
        return not self.worker.stopping

    def _replay(self) -> None:
        try:
            if not self._wait_for_subscribers():
                return
            passes = 0
            while not self.worker.stopping:
                span = self._replay_once()
                passes += 1
                if span is None or (self.config.repeat and passes >= self.config.repeat):
                    break
                # the next pass continues one frame period after this one, so stamps keep increasing
                first, last, period = span
                self._stamp_shift_ns += last - first + period
            self._wait_for_acks()
            if self.flow is not None:
                self.flow.drain(self.worker.stop_event)
            with self.worker.guard:
                if not self.worker.closed:
                    self.get_logger().info(
                        f"replay {'stopped' if self.worker.stopping else 'finished'}: {self.frames_published} "
                        f"frames published, {sum(self.diagnostics.skipped.values())} skipped")
        except (BagError, FileNotFoundError, ValueError) as error:
            self.diagnostics.error = str(error)
            self.diagnostics.skip("source_error")
            self.get_logger().error(f"replay stopped: {error}")
        finally:
            with self.worker.guard:
                if not self.worker.closed:
                    self.diagnostics.publish_final()
            self.done.set()
            if self.config.shutdown_when_done and not self.worker.stopping:
                self.request_shutdown()

    def _wall_clock_stamps(self) -> bool:
        return self.config.stamps == "wall_clock" or (
            self.config.stamps == "auto" and (self.config.mode == "refocus_set" or not is_bag(self.config.source)))

    def _replay_once(self) -> tuple[int, int, int] | None:
        """Publish every frame once; returns (first published, last source stamp, last period), None if none."""
        first_stamp = None
        first_published = None
        last_stamp = None
        period_ns = round(NS_PER_S / self.config.fps)
        for frame in self._timed_frames():
            if self.worker.stopping:
                break
            if first_stamp is None:
                first_stamp = frame.stamp_ns
            if frame.stamp_ns - first_stamp < self.config.start_offset_s * NS_PER_S:
                continue
            if first_published is None:
                first_published = frame.stamp_ns
            if self._pacing_origin is None:
                if self._wall_clock_stamps():
                    self._stamp_shift_ns = self.get_clock().now().nanoseconds - frame.stamp_ns
                # one origin for every pass: the first frame of a pass is due one period after the
                # last of the previous pass, as its stamp says
                self._set_pacing_origin(time.monotonic(), frame.stamp_ns + self._stamp_shift_ns)
            if last_stamp is not None and frame.stamp_ns > last_stamp:
                period_ns = frame.stamp_ns - last_stamp
            last_stamp = frame.stamp_ns
            self.diagnostics.frame_in()
            if frame.pixels is None:
                self.diagnostics.skip("unreadable_frame")
                self.get_logger().error(f"skipping frame {frame.index}: {frame.error}")
                continue
            stamp_ns = frame.stamp_ns + self._stamp_shift_ns
            self._pace(stamp_ns)
            if self.flow is not None and not self.flow.wait_for_room(self.worker.stop_event):
                break
            started = time.perf_counter()
            frame_id = self.config.frame_id or frame.frame_id or "plen_camera_optical"
            if self.flow is not None:
                self.flow.sent(stamp_ns)
            with self.worker.guard:
                if self.worker.closed:
                    break
                convert_ms, publish_ms = self._publish(frame.pixels, stamp_ns, frame_id)
            if self.config.rate == 0 and (self.frames_published + 1) % max(1, self.config.qos_depth // 2) == 0:
                # flow control: never more than half the queue unacknowledged, so keep-last drops nothing
                self._wait_for_acks()
            self.frames_published += 1
            self.diagnostics.frame_out(time.perf_counter() - started)
            self.diagnostics.stage_times({"read": self._read_ms, "convert": convert_ms, "publish": publish_ms,
                                          "total": self._read_ms + convert_ms + publish_ms})
        return None if first_published is None else (first_published, last_stamp, period_ns)

    def _image_publishers(self) -> list:
        return [self.publisher, *self.depth_publishers]

    def _publish(self, pixels, stamp_ns: int, frame_id: str) -> tuple[float, float]:
        """One frame, or a refocus set's depth maps and then its focus image, all with one stamp.

        Published serialized (`plen_locate.common.image_cdr`: one copy of the pixels, none for a
        bag's frame that keeps its header) and handed to rcl in place
        (`plen_locate.common.rcl_serialized`); returns the CPU ms spent serializing and publishing.
        """
        started = time.thread_time()
        messages = []
        if self.depth_publishers:
            focus, *maps = pixels
            messages = [(publisher, image_cdr(depth, stamp_ns, frame_id))
                        for publisher, depth in zip(self.depth_publishers, maps)]
            pixels = focus
        if isinstance(pixels, SerializedImage):
            messages.append((self.publisher, pixels.with_header(stamp_ns, frame_id)))
        else:
            messages.append((self.publisher, image_cdr(pixels, stamp_ns, frame_id)))
        serialized = time.thread_time()
        for publisher, message in messages:
            publish_serialized(publisher, message)  # rcl reads the buffer in place
        return 1e3 * (serialized - started), 1e3 * (time.thread_time() - serialized)

    def _wait_for_acks(self) -> None:
        self.worker.wait_for_acks(self._image_publishers())

    def _set_pacing_origin(self, monotonic_s: float, stamp_ns: int) -> None:
        """Frames are due from (``monotonic_s``, ``stamp_ns``) on; the schedule goes to /diagnostics.

        ``schedule_origin_monotonic_ns`` (CLOCK_MONOTONIC, comparable between the processes of one
        host) and ``schedule_origin_stamp_ns``: with ``rate`` > 0 the frame of stamp s is due at
        origin + (s - origin stamp) / rate, whenever it actually goes out (the demo's latencies).
        """
        self._pacing_origin = (monotonic_s, stamp_ns)
        self.diagnostics.set("schedule_origin_monotonic_ns", round(monotonic_s * NS_PER_S))
        self.diagnostics.set("schedule_origin_stamp_ns", stamp_ns)

    def _pace(self, stamp_ns: int) -> None:
        """Wait until the frame of this (shifted) stamp is due; the origin is the replay's first frame."""
        if self.config.rate > 0:
            wall_s, origin_ns = self._pacing_origin
            self.worker.sleep_until(wall_s + (stamp_ns - origin_ns) / NS_PER_S / self.config.rate)
        self._last_paced = (time.monotonic(), stamp_ns)

    def close(self) -> None:
        self.worker.stop()


class DownstreamFlow:
    """Keeps replay at most ``max_in_flight`` frames ahead of a downstream topic.

    Every message on the flow-control topic starts with a std_msgs/Header (PointCloud2,
    TrackArray, Image...): only its stamp is read from the serialized bytes, so any such type
    works. Frames never seen downstream (skipped by a stage) stop being waited for after
    ``flow_control_timeout_s`` and are counted as ``downstream_timeout``.
    """

    def __init__(self, node: "ReplayNode", config: ReplayConfig):
        self.node = node
        self.config = config
        self.pending: dict[int, float] = {}
        self.condition = threading.Condition()
        self.subscription = None
        self.seen = 0
        try:   # the graph's name of the topic, after the node's remap rules
            self.topic = node.resolve_topic_name(config.flow_control_topic)
        except RuntimeError as error:
            raise ValueError(f"parameter 'flow_control_topic': {error}") from error
        node.create_timer(0.2, self._subscribe_when_published)

    def _subscribe_when_published(self) -> None:
        if self.subscription is not None:
            return
        for topic, types in self.node.get_topic_names_and_types():
            if topic == self.topic:
                from plen_driver.record import message_class
                self.subscription = self.node.create_subscription(
                    message_class(types[0]), topic, self._on_downstream, data_qos(100), raw=True)
                self.node.get_logger().info(f"flow control on {topic} ({types[0]}), "
                                            f"{self.config.max_in_flight} frames in flight")

    def _on_downstream(self, data: bytes) -> None:
        order = "<" if data[1] == 1 else ">"  # CDR encapsulation: 0x0001 little-endian
        sec, nanosec = struct.unpack_from(order + "iI", data, 4)
        with self.condition:
            if self.pending.pop(sec * NS_PER_S + nanosec, None) is not None:
                self.seen += 1
            self.condition.notify_all()

    def sent(self, stamp_ns: int) -> None:
        with self.condition:
            self.pending[stamp_ns] = time.monotonic()

    def _expire(self) -> None:
        limit = time.monotonic() - self.config.flow_control_timeout_s
        for stamp, sent_at in list(self.pending.items()):
            if sent_at < limit:
                del self.pending[stamp]
                self.node.diagnostics.skip("downstream_timeout")
                self.node.get_logger().warning(f"frame {stamp} not seen on {self.config.flow_control_topic} "
                                               f"after {self.config.flow_control_timeout_s} s")

    def wait_for_room(self, stop: threading.Event) -> bool:
        """Block until the subscription hears a publisher and fewer than max_in_flight frames are pending.

        The topic in the graph is not enough: until discovery has matched our subscription with
        its publisher, the downstream stamps of the first frames would go unheard and those frames
        be counted as timed out although they arrived.
        """
        with self.condition:
            while not stop.is_set():
                self._expire()
                if (self.subscription is not None and self.subscription.get_publisher_count() > 0
                        and len(self.pending) < self.config.max_in_flight):
                    return True
                self.condition.wait(0.1)
        return False

    def drain(self, stop: threading.Event) -> None:
        """Wait until every published frame was seen downstream or timed out."""
        with self.condition:
            while self.pending and not stop.is_set():
                self._expire()
                self.condition.wait(0.1)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(ReplayNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
