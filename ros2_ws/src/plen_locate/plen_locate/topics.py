"""The name of every topic in the plen graph; nodes, tools and the launch file take them from here.

Each node creates its publishers and subscriptions under these names, so the standard ROS remap
moves any of them, e.g. a second camera's graph::

    ros2 run plen_locate etc_node --ros-args -r /plen/image_raw:=/cam2/image_raw \
        -r /plen/particles:=/cam2/particles

The nodes' older ``*_topic`` parameters (etc_node, refocus_node, replay_node, sim_node,
camera_node, frame_sink, record) take their defaults from here and still work; a remap applies
on top of whatever name a parameter gives. Names are absolute, so a node's namespace does not
change them. No rclpy here: offline tools (bags, CSV) use the same names.
"""
from __future__ import annotations

#: Prefix of every plen topic (all but /diagnostics).
PREFIX = "/plen"

#: Raw frames, sensor_msgs/Image mono8 or mono16, stamp = acquisition time (camera, replay, sim).
IMAGE_RAW = f"{PREFIX}/image_raw"
#: Per-frame camera bookkeeping, plen_msgs/FrameInfo (camera_node).
FRAME_INFO = f"{PREFIX}/frame_info"
#: The synthetic camera's truth, sensor_msgs/PointCloud2 with the frame's header (sim_node).
GROUND_TRUTH = f"{PREFIX}/ground_truth"
#: Located particles, sensor_msgs/PointCloud2 with the frame's header (etc_node, refocus_node).
PARTICLES = f"{PREFIX}/particles"
#: The header of every frame a locator skipped on purpose (behind in live mode, refused input), std_msgs/Header:
#: the tracker bridges these frames at once instead of waiting for them, and the demo counts them.
SKIPPED_FRAMES = f"{PREFIX}/skipped_frames"
#: Tracks, plen_msgs/TrackArray (tracker_node).
TRACKS = f"{PREFIX}/tracks"
#: Track lines for RViz2/Foxglove, visualization_msgs/MarkerArray (tracker_node).
TRACK_MARKERS = f"{PREFIX}/track_markers"

#: Namespace of the four images of one refocused set (RxLive exports, or replay_node's refocus_set mode).
REFOCUS_PREFIX = f"{PREFIX}/refocus"
#: Suffixes of a refocused set: total-focus image, then the far, mid and near lens types' depth maps.
REFOCUS_SUFFIXES = ("focus", "depth_far", "depth_mid", "depth_near")

#: The channels the Foxglove bridge (plen_driver foxglove_bridge) serves to Foxglove clients, by kind; they are
#: WebSocket channels of the bridge, not ROS topics, and its layout file names them too.
FOXGLOVE_CHANNELS = {"particles": f"{PREFIX}/particles", "tracks": f"{PREFIX}/tracks", "preview": f"{PREFIX}/preview",
                     "marks": f"{PREFIX}/preview/particles", "diagnostics": f"{PREFIX}/diagnostics",
                     "log": f"{PREFIX}/log", "tf": f"{PREFIX}/tf"}

#: Node status, diagnostic_msgs/DiagnosticArray, once a second from every node (the ROS convention's name).
DIAGNOSTICS = "/diagnostics"


def refocus_topics(prefix: str = REFOCUS_PREFIX) -> tuple[str, str, str, str]:
    """The focus, depth_far, depth_mid and depth_near topics under ``prefix`` (trailing '/' ignored)."""
    base = prefix.rstrip("/")
    focus, far, mid, near = (f"{base}/{suffix}" for suffix in REFOCUS_SUFFIXES)
    return focus, far, mid, near


REFOCUS_FOCUS, REFOCUS_DEPTH_FAR, REFOCUS_DEPTH_MID, REFOCUS_DEPTH_NEAR = refocus_topics()

#: What the recorder writes when not told otherwise: frames, particles, tracks.
RECORDED_BY_DEFAULT = (IMAGE_RAW, PARTICLES, TRACKS)

#: Every topic under `PREFIX`, i.e. all of the graph's own topics.
PLEN_TOPICS = (IMAGE_RAW, FRAME_INFO, GROUND_TRUTH, PARTICLES, SKIPPED_FRAMES, TRACKS, TRACK_MARKERS,
               REFOCUS_FOCUS, REFOCUS_DEPTH_FAR, REFOCUS_DEPTH_MID, REFOCUS_DEPTH_NEAR)


def remappings(prefix: str) -> list[tuple[str, str]]:
    """Remap rules (from, to) that move every topic of `PLEN_TOPICS` from ``/plen`` to ``prefix``.

    ``remappings("/cam2")`` turns ``/plen/particles`` into ``/cam2/particles`` and so on, e.g. for a
    second camera's graph beside the first; the default prefix (or an empty one) gives no rules.
    /diagnostics is shared by every graph and stays where it is.
    """
    base = "/" + prefix.strip("/")
    if base in ("/", PREFIX):
        return []
    return [(name, base + name[len(PREFIX):]) for name in PLEN_TOPICS]
