"""record: writes chosen topics to a rosbag2 recording with rosbags (ros2 bag is not on PyPI).

Messages are written as received (serialized CDR, log time = the middleware's receive time in ns,
system clock: the recorder's own queueing does not shift it). The
recording is split into segments of ``max_segment_mb`` or ``max_segment_s``; each closed segment
is a complete bag, SIGINT/SIGTERM close the open one cleanly, and a kill -9 loses at most the
open segment. Topics that do not exist yet are subscribed once they appear.
"""
from __future__ import annotations

import importlib
import time
from collections import Counter
from dataclasses import dataclass

from plen_locate.bags import FRAME_CHUNK_BYTES, SegmentedBagWriter
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.node_main import PlenNode, run_node
from plen_locate.common.params import declare_parameters, validator
from plen_locate.common.qos import data_qos
from plen_locate.common.rcl_serialized import subscribe_serialized
from plen_locate.settings import check_settings, setting, settings_of
from plen_locate.topics import RECORDED_BY_DEFAULT


@dataclass
class RecordConfig:
    """Everything record is built from, each setting declared once (its ROS parameters)."""

    topics: tuple[str, ...] = setting(list(RECORDED_BY_DEFAULT),
                                      "Topics to record (absolute names).", read_only=True)
    output: str = setting("", "Recording directory to create (segments are bags inside it).", read_only=True)
    storage: str = setting("mcap", "Bag storage format.", choices=("mcap", "sqlite3"), read_only=True)
    max_segment_mb: float = setting(512.0, "Start a new segment after this many MB (0 = no size limit).",
                                    minimum=0.0, read_only=True)
    max_segment_s: float = setting(0.0, "Start a new segment after this many seconds (0 = no time limit).",
                                   minimum=0.0, read_only=True)
    qos_depth: int = setting(100, "Subscription queue depth (reliable).", minimum=1, maximum=100000, read_only=True)

    def __post_init__(self) -> None:
        check_settings(self)


PARAMS = settings_of(RecordConfig)


def message_class(type_name: str):
    """The Python class of 'pkg/msg/Type'."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class RecordNode(PlenNode):
    """Subscribes the configured topics raw and writes them to a segmented recording."""

    def __init__(self):
        super().__init__("record")
        self.writer: SegmentedBagWriter | None = None
        self.config = RecordConfig(**declare_parameters(self, PARAMS))
        self.add_on_set_parameters_callback(validator(PARAMS))
        if not self.config.output:
            raise ValueError("parameter 'output' is empty: give the recording directory to create")
        self.writer = SegmentedBagWriter(self.config.output, self.config.storage,
                                         max_segment_bytes=int(self.config.max_segment_mb * 1e6),
                                         max_segment_s=self.config.max_segment_s)
        self.diagnostics = StageDiagnostics(self)
        self.message_counts: Counter[str] = Counter()
        self._subscriptions_by_topic = {}
        try:   # the graph's names of the wanted topics, after the node's remap rules (-r /plen/x:=/cam2/x)
            self._wanted = {self.resolve_topic_name(topic) for topic in self.config.topics}
        except RuntimeError as error:
            raise ValueError(f"parameter 'topics': {error}") from error
        self._discovery_timer = self.create_timer(0.2, self._subscribe_new_topics)
        self.get_logger().info(f"recording {self.config.topics} into {self.config.output}")

    def _subscribe_new_topics(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic not in self._wanted or topic in self._subscriptions_by_topic:
                continue
            type_name = types[0]
            try:
                self.writer.add_topic(topic, type_name)
                cls = message_class(type_name)
            except (ValueError, ImportError, AttributeError) as error:
                self.get_logger().error(f"cannot record {topic} ({type_name}): {error}")
                self.diagnostics.skip("unknown_type")
                self._subscriptions_by_topic[topic] = None
                continue
            # taken by rcl into reused buffers: no new buffer per raw frame (`common.rcl_serialized`)
            self._subscriptions_by_topic[topic] = subscribe_serialized(
                self, cls, topic, data_qos(self.config.qos_depth),
                lambda data, received_ns, topic=topic: self._write(topic, data, received_ns))
            self.get_logger().info(f"recording {topic} ({type_name})")

    def _write(self, topic: str, data: bytes | memoryview, received_ns: int = 0) -> None:
        """Write one message; its log time is when the middleware received it (else now), system clock ns."""
        self.diagnostics.frame_in()
        started_cpu_s = time.thread_time()
        self.writer.write(topic, received_ns if received_ns > 0 else self.get_clock().now().nanoseconds, data)
        if len(data) >= FRAME_CHUNK_BYTES:  # the raw frames' cost (CPU ms), not the small messages'
            self.diagnostics.stage_times({"write_large": 1e3 * (time.thread_time() - started_cpu_s)})
        self.message_counts[topic] += 1
        self.diagnostics.frame_out(0.0)
        self.diagnostics.set(f"messages.{topic}", self.message_counts[topic])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.get_logger().info(
                f"recording closed: {dict(self.message_counts)} in {self.writer.segments_closed} segment(s)")
            self.writer = None


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(RecordNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
