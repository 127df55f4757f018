"""The shell shared by the particle-locator nodes (etc_node, refocus_node).

A locator node declares its parameters once, builds a frozen `LocatorNodeConfig` from them, loads
the calibration, builds its locator and publishes one particle cloud per located frame (or set of
images) on ``/plen/particles`` (sensor_msgs/PointCloud2 with the fields of
`plen_locate.common.clouds.PARTICLE_DTYPE`), counting frames, particles, stage timings and
skipped input on /diagnostics. What stays with each node is its input: the topics it subscribes
and how their messages become one call of its locator.

Sharding (scale-out over several locator processes on the same inputs): a node processes a frame
only when the frame's shard equals ``shard_index``. The shard is computed from the header stamp
alone, so nodes started at different times, or that missed frames, never disagree: with
``shard_period_s`` > 0 (the camera's frame period) it is
``round(stamp / shard_period_s) mod shard_count`` (exact round-robin for stamps on a regular
grid); with 0 it is a 64-bit mix of the stamp's nanoseconds mod ``shard_count`` (balanced on
average, any stamps).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from plen_locate import kernel_cache, topics
from plen_locate.calibration import load_calibration
from plen_locate.common.clouds import particle_cloud
from plen_locate.common.diagnostics import FrameClock, StageDiagnostics
from plen_locate.common.live_input import WaitingFrames, take_waiting
from plen_locate.common.node_main import SUBSCRIBER_POLL_S, PlenNode, process_age_s, ready_line
from plen_locate.common.params import ParamSpec, declare_parameters, misspelt_parameters, validator, with_guesses
from plen_locate.common.qos import SKIPPED_FRAMES_DEPTH, data_qos
from plen_locate.common.rcl_serialized import subscribe_serialized
from plen_locate.common.stamps import stamp_to_ns
from plen_locate.settings import setting


def shard_of(stamp_ns: int, shard_count: int, shard_period_s: float = 0.0) -> int:
    """The shard (0..shard_count-1) of a frame, from its stamp alone (see the module docstring)."""
    if shard_count <= 1:
        return 0
    if shard_period_s > 0:
        return int(round(stamp_ns / (shard_period_s * 1e9))) % shard_count
    # splitmix64 finaliser: neighbouring stamps land on unrelated shards
    z = (int(stamp_ns) + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    z ^= z >> 31
    return z % shard_count


@dataclass(frozen=True, kw_only=True)
class LocatorNodeConfig:
    """What every locator node is built from; a node's config adds its inputs and locator settings.

    Subclasses define `from_parameters`, `input_topics` and `locator_settings`; the fields declared
    with `plen_locate.settings.setting` are the node's own ROS parameters (`settings_of`).
    """

    calibration_file: str = setting("", "Calibration YAML file.", read_only=True)
    output_topic: str = setting(topics.PARTICLES, "Particle clouds (sensor_msgs/PointCloud2).", read_only=True)
    shard_index: int = setting(0, "Shard of the input (frames, or sets of one stamp) this node processes, "
                               "0..shard_count-1.", minimum=0, maximum=1023)
    shard_count: int = setting(1, "Number of nodes of this kind sharing the input as shards.", minimum=1,
                               maximum=1024)
    shard_period_s: float = setting(0.0, "Frame period for round-robin sharding by stamp (0: stamp hash).",
                                    minimum=0.0, maximum=3600.0)
    qos_depth: int = setting(10, "Queue depth of the subscriptions and the publisher (reliable, keep-last).",
                             minimum=1, maximum=10000, read_only=True)
    expected_rate_hz: float = setting(0.0, "Input rate the node should keep up with, for /diagnostics (0: no "
                                      "check).", minimum=0.0, maximum=100000.0)
    max_waiting_frames: int = setting(0, "Live input: frames (refocus_node: sets, by their focus image) of this "
                                      "shard kept waiting while the node works; when more arrive, the oldest are "
                                      "skipped (skipped.behind, announced on " + topics.SKIPPED_FRAMES + "), so "
                                      "latency stays bounded. 0 = locate every one (a replay that waits for the "
                                      "graph).", minimum=0, maximum=10000, read_only=True)
    wait_for_subscribers: int = setting(0, "Subscribers of output_topic to be matched before the node subscribes its "
                                        "input: clouds published before a subscriber is matched never reach it. "
                                        "0 = subscribe at once.", minimum=0, maximum=1000, read_only=True)

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> "LocatorNodeConfig":
        """Config from parameter values; ValueError for a bad value or combination."""
        raise NotImplementedError

    @property
    def input_topics(self) -> tuple[str, ...]:
        """The topics the node subscribes (named in its start-up log line)."""
        raise NotImplementedError

    @property
    def locator_settings(self) -> object:
        """The part of the config the locator is built from (a change rebuilds the locator)."""
        raise NotImplementedError

    def takes(self, stamp_ns: int) -> bool:
        """Whether the frame of this stamp falls in this node's shard."""
        return shard_of(stamp_ns, self.shard_count, self.shard_period_s) == self.shard_index

    @staticmethod
    def require_calibration_file(values: Mapping[str, Any]) -> None:
        if not values["calibration_file"]:
            raise ValueError("parameter calibration_file is required")

    @staticmethod
    def check_shard(values: Mapping[str, Any]) -> None:
        if values["shard_index"] >= values["shard_count"]:
            raise ValueError(f"shard_index {values['shard_index']} must be below shard_count {values['shard_count']}")

    @classmethod
    def with_values(cls, values: Mapping[str, Any], **converted: Any) -> "LocatorNodeConfig":
        """The config of ``cls``: ``converted`` fields as given, every other field the parameter value."""
        return cls(**{f.name: values[f.name] for f in fields(cls) if f.name not in converted}, **converted)


class LocatorNode(PlenNode):
    """Thin ROS shell of a locator: parameters, calibration, locator, particle clouds, diagnostics.

    The constructor declares ``params``, builds ``config_type.from_parameters`` of their values
    (`config`), loads the calibration (`calibration`), builds `locator` with `make_locator`,
    installs the parameter validator (a change of `LocatorNodeConfig.locator_settings` rebuilds the
    locator), creates `diagnostics` and the cloud `publisher`, calls `start_inputs` with the data
    QoS (``qos``, or reliable keep-last of ``qos_depth``) and logs what it locates.

    Subclasses implement `make_locator` and `start_inputs`; their callbacks use `config.takes` for
    the shard check (or `subscribe_frames` does it), `publish_particles` for a located frame and
    `skip` for refused input.
    """

    def __init__(self, node_name: str, params: Sequence[ParamSpec], config_type: type[LocatorNodeConfig],
                 qos: QoSProfile | None = None):
        super().__init__(node_name)
        self._config_type = config_type
        values = declare_parameters(self, params)
        try:
            self.config = config_type.from_parameters(values)
        except ValueError as error:
            raise ValueError(with_guesses(str(error), misspelt_parameters(self, params))) from None
        self._values = dict(values)
        self.log_startup(f"loading calibration {self.config.calibration_file}")
        self.calibration = load_calibration(self.config.calibration_file)
        self.load_inputs()
        self.log_startup("building the locator: loading its numba kernels (compiled by ./plen setup) or compiling them")
        self.kernels = self._make_first_locator()
        self.first_frame_logged = False
        self.add_on_set_parameters_callback(validator(params, self._apply))
        qos = qos or data_qos(self.config.qos_depth)
        self.diagnostics = StageDiagnostics(self, expected_rate_hz=self.config.expected_rate_hz)
        self.frame_clock = FrameClock()  # a node that times its frames calls begin(); see publish_particles
        self.publisher = self.create_publisher(PointCloud2, self.config.output_topic, qos)
        self.skipped_publisher = self.create_publisher(Header, topics.SKIPPED_FRAMES, data_qos(SKIPPED_FRAMES_DEPTH))
        self.frames_other_shard = 0
        if self.config.wait_for_subscribers:
            self._input_qos = qos
            self._input_gate = self.create_timer(SUBSCRIBER_POLL_S, self._start_inputs_once_matched)
            self.log_startup(f"waiting for {self.config.wait_for_subscribers} subscriber(s) of "
                             f"{self.config.output_topic} before subscribing the input")
        else:
            self.start_inputs(qos)
        metric = "metric" if self.calibration.metric is not None else "no metric calibration: x, y, z are NaN"
        self.get_logger().info(f"locating {', '.join(self.config.input_topics)} -> {self.config.output_topic} "
                               f"(shard {self.config.shard_index}/{self.config.shard_count}, {metric}; kernels "
                               f"{self.kernels.describe()})")
        if self.kernels.compiled:
            self.get_logger().warning(f"{self.kernels.compiled} numba kernels were compiled at start-up, not loaded "
                                      "from the cache: run ./plen setup once to compile them ahead")

    def _start_inputs_once_matched(self) -> None:
        """Subscribe the input once `wait_for_subscribers` subscribers of the clouds are matched (timer)."""
        if self.publisher.get_subscription_count() < self.config.wait_for_subscribers:
            return
        self.destroy_timer(self._input_gate)
        self.start_inputs(self._input_qos)
        self.get_logger().info(ready_line(self))

    def _make_first_locator(self) -> kernel_cache.KernelCounts:
        """Build `locator`; what its numba kernels cost (loaded from the cache or compiled)."""
        started = time.monotonic()
        hits, misses = kernel_cache.loaded_kernel_counts()
        self.locator = self.make_locator(self.config)
        after_hits, after_misses = kernel_cache.loaded_kernel_counts()
        return kernel_cache.KernelCounts(after_hits - hits, after_misses - misses, time.monotonic() - started)

    def load_inputs(self) -> None:
        """Read what the locator needs besides the calibration (white images), logging it with `log_startup`."""

    def make_locator(self, config: LocatorNodeConfig) -> Any:
        """The locator for ``config`` (after `calibration` is loaded); ValueError for bad settings.

        The locator has ``last_timing_ms`` (stage -> ms of the last call), reported by
        `publish_particles`.
        """
        raise NotImplementedError

    def start_inputs(self, qos: QoSProfile) -> None:
        """Create the node's subscriptions, and the state their callbacks need, with ``qos``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ parameters
    def _apply(self, changed: dict) -> str | None:
        values = {**self._values, **changed}
        try:
            config = self._config_type.from_parameters(values)
            locator = (self.locator if config.locator_settings == self.config.locator_settings
                       else self.make_locator(config))
        except ValueError as error:
            return str(error)
        self._values = values
        self.config = config
        self.locator = locator
        self.diagnostics.expected_rate_hz = config.expected_rate_hz
        return None

    # ------------------------------------------------------------------ output
    def publish_particles(self, table: np.ndarray, header: object, start_s: float, **values: object) -> None:
        """Publish the cloud of one located frame and report it on /diagnostics.

        Parameters
        ----------
        table : np.ndarray
            The locator's particle table (`plen_locate.common.clouds.particle_cloud` input).
        header : std_msgs/Header
            The frame's header (stamp and frame id of the cloud).
        start_s : float
            ``time.perf_counter()`` when the frame's processing began.
        **values
            Further /diagnostics values of the node (set after ``particles``).

        A node that began `frame_clock` for the frame gets its ``cloud`` and ``publish`` stages
        timed and the frame's stage times reported (``node_ms.<stage>``).
        """
        cloud = particle_cloud(table, header)
        self.frame_clock.lap("cloud")
        self.publisher.publish(cloud)
        self.frame_clock.lap("publish")
        self.diagnostics.frame_out(time.perf_counter() - start_s)
        if not self.first_frame_logged:
            self.first_frame_logged = True
            self.get_logger().info(f"first frame located {process_age_s():.1f} s after the process started")
        self.diagnostics.set("particles", int(table.shape[0]))
        for key, value in values.items():
            self.diagnostics.set(key, value)
        for stage, ms in self.locator.last_timing_ms.items():
            self.diagnostics.set(f"stage_ms.{stage}", round(ms, 2))
        self.diagnostics.stage_times(self.frame_clock.end())

    def skip(self, kind: str, message: str, header: Header | None = None) -> None:
        """Count refused input under ``skipped.<kind>``; the first of each kind logs ``message``.

        With the ``header`` of the refused frame, the frame is also announced on /plen/skipped_frames.
        """
        self.frame_clock.end()  # a refused frame's times are not a located frame's
        self.diagnostics.skip(kind, message=message)
        if header is not None:
            self.skipped_publisher.publish(header)

    # ------------------------------------------------------------------ live input
    def subscribe_frames(self, msg_type: type, topic: str, qos: QoSProfile,
                         locate: Callable[[Any, Header, int], None], read_frame: Callable[[Any], tuple[Any, Header]],
                         max_waiting_frames: int = 0, raw: bool = False) -> Any:
        """Subscribe ``topic``; every frame of this node's shard goes to ``locate(frame, header, stamp_ns)``.

        ``read_frame(msg)`` gives the frame to queue and its header (with ``raw``, ``msg`` is the
        serialized message, a read-only view on a buffer that is reused once nothing refers to it:
        a frame of another shard costs one copy, by rcl, and no allocation); a message it refuses
        with an error carrying ``kind`` is counted under ``skipped.<kind>``.

        Every frame's stamp goes to `StageDiagnostics.stamp_in` (gaps: frames lost upstream) and
        each frame of the shard counts as ``frames_in``. With ``max_waiting_frames`` n > 0 the
        node is live (`plen_locate.common.live_input`): each time it comes to a frame it takes
        every frame waiting in the subscription, keeps the newest n of its shard and skips the
        older ones (``skipped.behind``, announced on /plen/skipped_frames). 0 locates every frame.
        """
        self._waiting = WaitingFrames(max_waiting_frames)
        self._longest_wait_s = self._longest_step_s = 0.0  # live mode's bound: see `_locate_next`
        self._locate_frame, self._read_frame = locate, read_frame
        if raw:  # taken by rcl into reused buffers, ``msg`` a view on one (`common.rcl_serialized`)
            self._serialized_input = subscribe_serialized(self, msg_type, topic, qos, self._on_frame)
            subscription = self._serialized_input.subscription
        else:
            self._serialized_input = None
            subscription = self.create_subscription(msg_type, topic, self._on_typed_frame, qos)
        self._frame_subscription = subscription
        # the frames still waiting after one was located: handled in the next turn of the executor
        self._more_waiting = self.create_guard_condition(self._take_and_locate)
        return subscription

    def _on_typed_frame(self, msg: Any, info: dict) -> None:  # two parameters: rclpy passes the MessageInfo too
        self._on_frame(msg, info["received_timestamp"])

    def _on_frame(self, msg: Any, received_ns: int) -> None:
        self._receive(msg, received_ns)
        self._take_and_locate()

    def _frames_waiting(self):
        """(message, received ns) of every frame waiting in the subscription now, oldest first."""
        if self._serialized_input is not None:
            return self._serialized_input.take_all()
        return ((msg, info["received_timestamp"]) for msg, info in take_waiting(self._frame_subscription,
                                                                               with_info=True))

    def _take_and_locate(self) -> None:
        if self._waiting.max_waiting:
            for waiting, received_ns in self._frames_waiting():
                self._receive(waiting, received_ns)
        self._locate_next()

    def _receive(self, msg: Any, received_ns: int) -> None:
        try:
            frame, header = self._read_frame(msg)
        except ValueError as error:
            if not hasattr(error, "kind"):
                raise
            self.skip(error.kind, f"message skipped: {error}")
            return
        stamp_ns = stamp_to_ns(header.stamp)
        self.diagnostics.stamp_in(stamp_ns)  # every frame, of every shard: gaps are frames lost upstream
        if not self.config.takes(stamp_ns):
            self.frames_other_shard += 1
            return
        self.diagnostics.frame_in()
        received_ns = received_ns if received_ns > 0 else time.time_ns()  # 0: a middleware that does not tell
        for skipped_ns, (_, skipped_header, _) in self._waiting.add(stamp_ns, (frame, header, received_ns)):
            self.skip("behind", f"frame of stamp {skipped_ns} ns skipped: newer frames of this shard were waiting "
                      f"(max_waiting_frames {self._waiting.max_waiting}; the node is slower than its input)",
                      skipped_header)

    def _locate_next(self) -> None:
        waiting = self._waiting.pop()
        if waiting is None:
            return
        stamp_ns, (frame, header, received_ns) = waiting
        # from the middleware's reception (system clock) to the start of the frame's location: with n frames
        # kept waiting, a frame waits for about the n + 1 steps in front of it at most, however long the node
        # runs behind: waited_ms_max against step_ms_max shows the live queue bounded, on any machine load
        self._longest_wait_s = max(self._longest_wait_s, (time.time_ns() - received_ns) / 1e9)
        started_s = time.monotonic()
        self._locate_frame(frame, header, stamp_ns)
        self._longest_step_s = max(self._longest_step_s, time.monotonic() - started_s)
        self.diagnostics.set("waited_ms_max", round(1e3 * self._longest_wait_s, 1))
        self.diagnostics.set("step_ms_max", round(1e3 * self._longest_step_s, 1))
        if len(self._waiting):
            self._more_waiting.trigger()
