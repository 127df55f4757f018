"""refocus_node: live particle location from RxLive-style refocus outputs (thesis 3.2).

Subscribes four sensor_msgs/Image topics that a refocusing package (RxLive, or replay_node in
``refocus_set`` mode) publishes per frame with one header stamp:

* ``/plen/refocus/focus``: the total-focus image, mono8 or mono16;
* ``/plen/refocus/depth_far``, ``depth_mid``, ``depth_near``: the virtual-depth maps of the
  far-, mid- and near-field lenses, 32FC1, 0 = no depth (lens types 0, 1, 2 by default:
  ``lens_type_of_far_mid_near``).

The four images are paired by header stamp. A set is located as soon as it is complete
(`plen_locate.refocus.RefocusLocator`) and published on ``/plen/particles`` as PointCloud2 with
the focus image's header and the fields of `plen_locate.common.clouds.PARTICLE_DTYPE` (x, y, z
in metres in the camera optical frame, as etc_node publishes them).

Bad input is refused and counted on /diagnostics (``skipped.<kind>``), and the node keeps
running: a set still missing an image ``pairing_timeout_s`` after its first one arrived
(``incomplete_set``; also when more than ``max_pending_sets`` sets wait), an image of the wrong
encoding or with a short buffer (``encoding``, ``buffer``), a depth map whose size differs from
its focus image (``size_mismatch``), a focus image that is not the sensor at one scale
(``scale``), an image for a stamp already located or given up (``late_image``), a second image
for the same slot of a set (``duplicate_image``). The first refusal of each kind is logged with
its reason, later ones are counted only.

Sharding as etc_node (`plen_locate.common.locator_node.shard_of`): a node takes the sets whose
stamp falls in its ``shard_index``.

Live mode as etc_node (`LocatorNode.subscribe_frames`, `plen_locate.common.live_input`): with
``max_waiting_frames`` n > 0 the node, each time it comes to a set, takes every image waiting in
its four subscriptions, keeps the newest n focus images of its shard and skips the sets of the
older ones (``skipped.behind``, announced by header on ``/plen/skipped_frames``, so the tracker
bridges them); their depth maps, whenever they come, go with them (counted as
``images_of_skipped_sets``). 0 locates every set. A set refused for any other reason is
announced too, so ``frames_in`` = ``frames_out`` + the sets refused. A live step takes every
waiting depth map, up to ``qos_depth`` sets ahead of their focus images, so live mode needs
``max_pending_sets`` > ``qos_depth``.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from plen_locate import topics
from plen_locate.common.images import DEPTH_ENCODINGS, ENCODINGS, ImageFormatError, image_to_array
from plen_locate.common.live_input import take_waiting
from plen_locate.common.locator_node import LocatorNode, LocatorNodeConfig
from plen_locate.common.node_main import run_node
from plen_locate.common.stamps import stamp_to_ns
from plen_locate.refocus.config import (
    DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR,
    RefocusConfig,
    check_lens_type_mapping,
    config_from_mapping,
)
from plen_locate.refocus.locator import RefocusInputError, RefocusLocator
from plen_locate.settings import setting, settings_of

#: slot names of a set, in subscription order
SLOTS = topics.REFOCUS_SUFFIXES
#: stamps remembered after their set was located or given up (late images of them are refused)
FINISHED_MEMORY = 256
#: how a finished set ended when its later images are dropped without a refusal: skipped by the live queue
SKIPPED_BEHIND = "behind"

REFOCUS_PARAMS = settings_of(RefocusConfig)


@dataclass(frozen=True, kw_only=True)
class RefocusNodeConfig(LocatorNodeConfig):
    """Everything the node is built from (the ROS parameters of `PARAMS`)."""

    calibration_file: str = setting("", "Calibration YAML (sensor size; metric for x, y, z; microlens for "
                                    "residual_px).", read_only=True)
    focus_topic: str = setting(topics.REFOCUS_FOCUS, "Total-focus images (sensor_msgs/Image mono8/mono16).",
                               read_only=True)
    depth_far_topic: str = setting(topics.REFOCUS_DEPTH_FAR, "Far-field lenses' virtual depth (32FC1).", read_only=True)
    depth_mid_topic: str = setting(topics.REFOCUS_DEPTH_MID, "Mid-field lenses' virtual depth (32FC1).", read_only=True)
    depth_near_topic: str = setting(topics.REFOCUS_DEPTH_NEAR, "Near-field lenses' virtual depth (32FC1).",
                                    read_only=True)
    lens_type_of_far_mid_near: tuple[int, int, int] = setting(
        list(DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR), "Lens type (0, 1, 2) of the far, mid and near depth maps.",
        read_only=True)
    pairing_timeout_s: float = setting(2.0, "A set still missing an image this long after its first image is "
                                       "refused as incomplete.", minimum=0.01, maximum=3600.0)
    max_pending_sets: int = setting(16, "Sets waiting for their other images; beyond, the oldest is refused.",
                                    minimum=1, maximum=10000)
    refocus: RefocusConfig = RefocusConfig()

    @staticmethod
    def from_parameters(values: dict) -> "RefocusNodeConfig":
        """Config from parameter values; ValueError for a bad value or combination."""
        RefocusNodeConfig.require_calibration_file(values)
        RefocusNodeConfig.check_shard(values)
        refocus = config_from_mapping(RefocusConfig, {spec.name: values[spec.name] for spec in REFOCUS_PARAMS},
                                      source="refocus_node parameters")
        far_mid_near = check_lens_type_mapping(values["lens_type_of_far_mid_near"])
        if values["max_waiting_frames"] and values["max_pending_sets"] <= values["qos_depth"]:
            # a live step takes every waiting depth map: up to qos_depth sets ahead of their focus images
            raise ValueError(f"max_pending_sets ({values['max_pending_sets']}) must exceed qos_depth "
                             f"({values['qos_depth']}) in live mode (max_waiting_frames > 0)")
        return RefocusNodeConfig.with_values(values, refocus=refocus, lens_type_of_far_mid_near=far_mid_near)

    @property
    def topics(self) -> tuple[str, str, str, str]:
        """Topics of the four slots (`SLOTS` order)."""
        return self.focus_topic, self.depth_far_topic, self.depth_mid_topic, self.depth_near_topic

    @property
    def input_topics(self) -> tuple[str, str, str, str]:
        return self.topics

    @property
    def locator_settings(self) -> RefocusConfig:
        return self.refocus


NODE_PARAMS = settings_of(RefocusNodeConfig)
PARAMS = NODE_PARAMS + REFOCUS_PARAMS


@dataclass
class PendingSet:
    """The images of one stamp received so far (decoded arrays, or the reason one was unusable).

    ``header`` is the focus image's, until it comes the first image's (the set's stamp and frame).
    """

    first_arrival_s: float
    header: Header | None = None
    images: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)

    def missing(self) -> list[str]:
        return [slot for slot in SLOTS if slot not in self.images]


class RefocusNode(LocatorNode):
    """Thin ROS shell around `RefocusLocator`; see the module docstring."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("refocus_node", PARAMS, RefocusNodeConfig, qos)

    def make_locator(self, config: RefocusNodeConfig) -> RefocusLocator:
        return RefocusLocator(self.calibration, config.refocus)

    def start_inputs(self, qos: QoSProfile) -> None:
        # slot -> lens type of the map it carries (focus: None)
        far_mid_near = self.config.lens_type_of_far_mid_near
        self._slot_type = {"focus": None, "depth_far": far_mid_near[0], "depth_mid": far_mid_near[1],
                           "depth_near": far_mid_near[2]}
        self.pending: OrderedDict[int, PendingSet] = OrderedDict()
        self._finished: OrderedDict[int, str] = OrderedDict()  # stamp -> how its set ended
        self.sets_located = 0
        self.refusals = 0
        self.images_other_shard = 0
        self.images_of_skipped_sets = 0
        # one focus image per set: it carries the set through the shell's live queue (stamp gaps, shard,
        # frames_in, skipping when behind); the depth maps join their set in `pending`
        focus_topic, *depth_topics = self.config.topics
        self.subscriptions_by_slot = {"focus": self.subscribe_frames(
            Image, focus_topic, qos, self._on_focus, _read_focus, self.config.max_waiting_frames)}
        for slot, topic in zip(SLOTS[1:], depth_topics):
            self.subscriptions_by_slot[slot] = self.create_subscription(
                Image, topic, lambda msg, s=slot: self._on_depth(s, msg), qos)
        self._timer = self.create_timer(min(0.1, self.config.pairing_timeout_s / 2), self._expire)

    # ------------------------------------------------------------------ pairing
    def _on_focus(self, msg: Image, header: Header, stamp_ns: int) -> None:
        """A focus image of this shard, its turn come: its set is located once its depth maps are in."""
        self._add_image("focus", stamp_ns, msg)
        if self.config.max_waiting_frames:  # live: the depth maps waiting now join their sets (this one's too)
            for slot in SLOTS[1:]:
                for waiting in take_waiting(self.subscriptions_by_slot[slot]):
                    self._on_depth(slot, waiting)

    def _on_depth(self, slot: str, msg: Image) -> None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if not self.config.takes(stamp_ns):
            self.images_other_shard += 1
            return
        self._add_image(slot, stamp_ns, msg)

    def _add_image(self, slot: str, stamp_ns: int, msg: Image) -> None:
        ended = self._finished.get(stamp_ns)
        if ended == SKIPPED_BEHIND:  # counted once, as its set, under skipped.behind
            self._dropped_with_skipped_set(1)
            return
        if ended is not None:
            self._refuse("late_image", f"{slot} image of stamp {stamp_ns} ns arrived after its set was located or "
                                       "given up; dropped")
            return
        pending = self.pending.get(stamp_ns)
        if pending is None:
            pending = self.pending[stamp_ns] = PendingSet(time.monotonic())
        if slot in pending.images:
            self._refuse("duplicate_image", f"second {slot} image for stamp {stamp_ns} ns; the first is kept")
            return
        encodings = ENCODINGS if slot == "focus" else DEPTH_ENCODINGS
        try:
            pending.images[slot] = np.array(image_to_array(msg, encodings=encodings))
        except ImageFormatError as error:
            pending.images[slot] = None
            pending.errors.append((error.kind, f"{slot} image: {error}"))
        if slot == "focus" or pending.header is None:
            pending.header = msg.header
        if not pending.missing():
            del self.pending[stamp_ns]
            self._finish(stamp_ns, "located")
            self._locate(stamp_ns, pending)
        while len(self.pending) > self.config.max_pending_sets:  # (live mode keeps it above qos_depth)
            oldest, stale = self.pending.popitem(last=False)
            self._give_up(oldest, stale, f"set of stamp {oldest} ns given up (more than {self.config.max_pending_sets} "
                                         f"sets pending): missing {', '.join(stale.missing())}")

    def _expire(self) -> None:
        limit = time.monotonic() - self.config.pairing_timeout_s
        for stamp_ns in [s for s, p in self.pending.items() if p.first_arrival_s < limit]:
            stale = self.pending.pop(stamp_ns)
            self._give_up(stamp_ns, stale, f"set of stamp {stamp_ns} ns incomplete after "
                                           f"{self.config.pairing_timeout_s} s: missing {', '.join(stale.missing())}")

    def _give_up(self, stamp_ns: int, stale: PendingSet, message: str) -> None:
        """Refuse an incomplete set; one whose focus never came counts in here (its focus would have)."""
        self._finish(stamp_ns, "incomplete_set")
        if "focus" not in stale.images:
            self.diagnostics.frame_in()
        self._refuse("incomplete_set", message, stale.header)

    def _finish(self, stamp_ns: int, ended: str) -> None:
        self._finished[stamp_ns] = ended
        while len(self._finished) > FINISHED_MEMORY:
            self._finished.popitem(last=False)

    def skip(self, kind: str, message: str, header: Header | None = None) -> None:
        """`LocatorNode.skip`; a set the live queue skipped (``behind``) takes its depth maps with it."""
        super().skip(kind, message, header)
        if kind == SKIPPED_BEHIND and header is not None:
            stamp_ns = stamp_to_ns(header.stamp)
            self._finish(stamp_ns, SKIPPED_BEHIND)
            stale = self.pending.pop(stamp_ns, None)
            self._dropped_with_skipped_set(len(stale.images) if stale else 0)

    def _dropped_with_skipped_set(self, n_images: int) -> None:
        self.images_of_skipped_sets += n_images
        self.diagnostics.set("images_of_skipped_sets", self.images_of_skipped_sets)

    # ------------------------------------------------------------------ location
    def _locate(self, stamp_ns: int, pending: PendingSet) -> None:
        if pending.errors:
            kind, reason = pending.errors[0]
            self._refuse(kind, f"set of stamp {stamp_ns} ns refused: {reason}", pending.header)
            return
        start = time.perf_counter()
        maps = [None] * 3
        for slot, lens_type in self._slot_type.items():
            if lens_type is not None:
                maps[lens_type] = pending.images[slot]
        try:
            table = self.locator.locate(pending.images["focus"], maps)
        except RefocusInputError as error:
            self._refuse(error.kind, f"set of stamp {stamp_ns} ns refused: {error}", pending.header)
            return
        invalid = self.locator.last_counts.get("invalid_depth_samples", 0)
        if invalid:
            self.diagnostics.skip("invalid_depth_samples", invalid)
        self.publish_particles(table, pending.header, start, pending_sets=len(self.pending))
        self.sets_located += 1

    def _refuse(self, kind: str, message: str, header: Header | None = None) -> None:
        """Count a refusal; a refused set (``header``) is also announced on /plen/skipped_frames."""
        self.refusals += 1
        self.skip(kind, message, header)


def _read_focus(msg: Image) -> tuple[Image, Header]:
    """The focus image as the frame of the live queue (decoded when its set is complete), and its header."""
    return msg, msg.header


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(RefocusNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
