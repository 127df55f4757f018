"""frame_sink: subscribes a frame topic and reports what arrived (frames, order, rate, digests).

A check tool for replays and the demo: it prints one summary line when it ends (after
``expect`` frames, ``idle_timeout_s`` without frames, or Ctrl-C) and, with ``log``, writes one
JSON line per frame (index, stamp_ns, size, sha256 of the pixel rows) for comparisons.
"""
from __future__ import annotations

import hashlib
import json
import time

from sensor_msgs.msg import Image

from plen_locate import topics
from plen_locate.common.images import ImageFormatError, image_to_array
from plen_locate.common.node_main import PlenNode, run_node
from plen_locate.common.params import ParamSpec, declare_parameters, validator
from plen_locate.common.qos import data_qos
from plen_locate.common.stamps import stamp_to_ns

PARAMS = (
    ParamSpec("topic", topics.IMAGE_RAW, "Image topic to receive.", read_only=True),
    ParamSpec("expect", 0, "End after this many frames (0 = run until idle or Ctrl-C).", minimum=0),
    ParamSpec("idle_timeout_s", 0.0, "End when no frame arrived for this long after the first (0 = never).",
              minimum=0.0),
    ParamSpec("log", "", "Write one JSON line per frame here.", read_only=True),
    ParamSpec("qos_depth", 100, "Subscription queue depth (reliable).", minimum=1, read_only=True),
)


class FrameSink(PlenNode):
    """Counts, digests and optionally logs the frames of one topic."""

    def __init__(self):
        super().__init__("frame_sink")
        self._log = None
        self.settings: dict = {}
        self.settings = declare_parameters(self, PARAMS)
        self.add_on_set_parameters_callback(validator(PARAMS))
        self.received = 0
        self.bad = 0
        self.out_of_order = 0
        self.bytes = 0
        self._last_stamp = -1
        self._first_wall = None
        self._last_wall = None
        self._log = open(self.settings["log"], "w") if self.settings["log"] else None
        self.create_subscription(Image, self.settings["topic"], self._on_image, data_qos(self.settings["qos_depth"]))
        self.create_timer(0.1, self._check_end)

    def _on_image(self, msg: Image) -> None:
        now = time.monotonic()
        self._first_wall = self._first_wall or now
        self._last_wall = now
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            pixels = image_to_array(msg)
            digest = hashlib.sha256(pixels.tobytes()).hexdigest()
        except ImageFormatError as error:
            self.bad += 1
            self.get_logger().error(f"frame {stamp}: {error}")
            digest = None
        if stamp <= self._last_stamp:
            self.out_of_order += 1
        self._last_stamp = max(stamp, self._last_stamp)
        self.bytes += len(msg.data)
        if self._log:
            self._log.write(json.dumps({"index": self.received, "stamp_ns": stamp, "width": msg.width,
                                        "height": msg.height, "encoding": msg.encoding, "sha256": digest}) + "\n")
        self.received += 1

    def _check_end(self) -> None:
        expect, idle = self.settings["expect"], self.settings["idle_timeout_s"]
        if (expect and self.received >= expect) or (
                idle and self._last_wall and time.monotonic() - self._last_wall > idle):
            self.request_shutdown()

    def summary(self) -> str:
        span = (self._last_wall - self._first_wall) if self.received > 1 else 0.0
        rate = (self.received - 1) / span if span > 0 else 0.0
        return (f"frame_sink: {self.received} frames on {self.settings['topic']}, {self.bad} unreadable, "
                f"{self.out_of_order} out of order, {self.bytes / 1e6:.1f} MB, {rate:.1f} frames/s")

    def close(self) -> None:
        if self._log:
            self._log.close()
        if self.settings:  # fully constructed
            print(self.summary(), flush=True)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(FrameSink, args)


if __name__ == "__main__":
    raise SystemExit(main())
