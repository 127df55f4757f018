"""What the Foxglove bridge shows, built from numpy arrays (no rclpy).

- `point_cloud`: the particles of one frame as a ``foxglove.PointCloud`` (every numeric field of
  the ROS cloud kept, x y z in metres, camera optical frame).
- `TrackTrails` + `track_scene`: the recent positions of each live track as one line strip per
  track in a ``foxglove.SceneUpdate``, each vertex coloured by the track's speed at that frame.
- `preview_pixels` + `particle_marks`: a raw frame shrunk by an integer factor (block maximum,
  so that particle images of a few pixels stay visible) as 8-bit grey, and circles at the
  particles' image positions as ``foxglove.ImageAnnotations`` in the preview's pixels.
- `project_particles`: object points (m) to image positions (px) through a metric calibration.
- `optical_frame_transform`: the camera body frame (x forward, y left, z up) above the optical
  frame, so that Foxglove's 3D view (z up) shows depth as depth.

Image positions: plen's x_px, y_px have their origin at the first pixel's centre; Foxglove's image
coordinates at that pixel's top-left corner, hence the half-pixel shift in `particle_marks`.
"""
from __future__ import annotations

from collections import deque

import numpy as np
from foxglove.messages import (
    CircleAnnotation,
    Color,
    FrameTransform,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point2,
    Point3,
    PointCloud,
    Pose,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from matplotlib import colormaps

from plen_locate import topics

#: the Foxglove topics the bridge serves, by kind (the layout file names them too)
VIEW_TOPICS = topics.FOXGLOVE_CHANNELS
#: the frame of plen's messages (REP 103 camera optical frame) where a message names none
DEFAULT_FRAME = "plen_camera_optical"
#: the colour map of speeds, the same as the offline track figures (plen_track.plots)
SPEED_COLORMAP = "viridis"
#: the camera's body frame (REP 103: x forward, y left, z up), parent of the optical frame
BODY_FRAME = "plen_camera"
#: the rotation from the body frame to the optical frame (z forward, x right, y down), x y z w
OPTICAL_IN_BODY = (-0.5, 0.5, -0.5, 0.5)
#: the one entity of the track scene (re-sent entities with the same id replace the old one)
TRACKS_ENTITY_ID = "plen_tracks"
NS_PER_S = 1_000_000_000

_NUMERIC_TYPES = {
    np.dtype(np.uint8): PackedElementFieldNumericType.Uint8,
    np.dtype(np.int8): PackedElementFieldNumericType.Int8,
    np.dtype(np.uint16): PackedElementFieldNumericType.Uint16,
    np.dtype(np.int16): PackedElementFieldNumericType.Int16,
    np.dtype(np.uint32): PackedElementFieldNumericType.Uint32,
    np.dtype(np.int32): PackedElementFieldNumericType.Int32,
    np.dtype(np.float32): PackedElementFieldNumericType.Float32,
    np.dtype(np.float64): PackedElementFieldNumericType.Float64,
}


def timestamp(stamp_ns: int) -> Timestamp:
    """Integer nanoseconds since the epoch as a Foxglove timestamp."""
    sec, nsec = divmod(int(stamp_ns), NS_PER_S)
    return Timestamp(sec, nsec)


def _identity_pose() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def finite_points(points: np.ndarray) -> np.ndarray:
    """The points of a structured array whose x, y and z are all finite."""
    return points[np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])]


def point_cloud(points: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud:
    """A structured array of points (fields x, y, z in metres, plus any numeric fields) as a PointCloud.

    Fields are repacked little-endian with natural alignment (Foxglove reads each field at its
    offset within ``point_stride``); fields of other types are left out.
    """
    names = [n for n in points.dtype.names if points.dtype.fields[n][0].newbyteorder("=") in _NUMERIC_TYPES]
    packed_dtype = np.dtype([(n, points.dtype.fields[n][0].newbyteorder("<")) for n in names], align=True)
    packed = np.zeros(len(points), dtype=packed_dtype)
    for name in names:
        packed[name] = points[name]
    fields = [PackedElementField(name=n, offset=int(packed_dtype.fields[n][1]),
                                 type=_NUMERIC_TYPES[packed_dtype.fields[n][0].newbyteorder("=")]) for n in names]
    return PointCloud(timestamp=timestamp(stamp_ns), frame_id=frame_id, pose=_identity_pose(),
                      point_stride=int(packed_dtype.itemsize), fields=fields, data=packed.tobytes())


_SPEED_LUT = np.asarray(colormaps[SPEED_COLORMAP](np.linspace(0.0, 1.0, 256)), dtype=float)


def speed_colours(speed: np.ndarray, top: float) -> np.ndarray:
    """RGBA in 0..1, shape (N, 4), for speeds on the scale 0..``top`` (same units; 256 steps); NaN is grey."""
    speed = np.asarray(speed, dtype=float).reshape(-1)
    with np.errstate(invalid="ignore"):
        fraction = np.clip(speed / top, 0.0, 1.0) if top > 0 else np.zeros_like(speed)
    rgba = _SPEED_LUT[np.rint(np.nan_to_num(fraction) * 255).astype(np.intp)]
    rgba[~np.isfinite(speed)] = (0.5, 0.5, 0.5, 1.0)
    return rgba


class TrackTrails:
    """The recent positions and speeds of each live track, updated once per TrackArray.

    Parameters
    ----------
    max_points : int
        Positions kept per track (the line's length in frames).
    """

    def __init__(self, max_points: int):
        self.max_points = int(max_points)
        self._trails: dict[int, deque] = {}

    def __len__(self) -> int:
        return len(self._trails)

    def update(self, track_id: np.ndarray, xyz_m: np.ndarray, speed_m_per_s: np.ndarray) -> None:
        """Append this frame's position and speed of every listed track; tracks not listed are dropped.

        The tracker lists every live track in every TrackArray (ended ones once, in the frame
        they end), so a track missing from the array has ended.
        """
        trails = {}
        for tid, xyz, speed in zip(np.asarray(track_id).tolist(), np.asarray(xyz_m, float), np.asarray(speed_m_per_s)):
            trail = self._trails.get(tid) or deque(maxlen=self.max_points)
            trail.append((float(xyz[0]), float(xyz[1]), float(xyz[2]), float(speed)))
            trails[tid] = trail
        self._trails = trails

    def lines(self, max_tracks: int) -> tuple[list[tuple[int, np.ndarray]], int]:
        """The (track id, (n, 4) array of x, y, z in m and speed in m/s) of the longest ``max_tracks`` trails.

        Returns the lines and the number of tracks left out.
        """
        items = sorted(self._trails.items(), key=lambda item: -len(item[1]))
        kept = [(tid, np.array(trail, dtype=float)) for tid, trail in items[:max_tracks]]
        return kept, max(0, len(items) - max_tracks)


def track_scene(lines: list[tuple[int, np.ndarray]], stamp_ns: int, frame_id: str, speed_top_m_per_s: float,
                line_width_px: float) -> SceneUpdate:
    """One SceneEntity holding a line strip per track, each vertex coloured by its speed.

    ``speed_top_m_per_s`` <= 0 scales the colours to the fastest speed in ``lines``.
    """
    speeds = np.concatenate([line[:, 3] for _, line in lines]) if lines else np.zeros(0)
    top = speed_top_m_per_s
    if top <= 0:
        finite = speeds[np.isfinite(speeds)]
        top = float(finite.max()) if finite.size else 1.0
    # building the SDK's message objects dominates: one colour lookup for all vertices, plain floats
    rgba = speed_colours(speeds, top).tolist()
    primitives, start = [], 0
    pose = _identity_pose()
    for _, line in lines:
        colours = [Color(r=r, g=g, b=b, a=a) for r, g, b, a in rgba[start:start + len(line)]]
        start += len(line)
        primitives.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=pose, thickness=line_width_px,
                                        scale_invariant=True, colors=colours,
                                        points=[Point3(x=x, y=y, z=z) for x, y, z in line[:, :3].tolist()]))
    entity = SceneEntity(timestamp=timestamp(stamp_ns), frame_id=frame_id, id=TRACKS_ENTITY_ID, lines=primitives)
    return SceneUpdate(entities=[entity])


def preview_pixels(pixels: np.ndarray, factor: int) -> np.ndarray:
    """A frame (height, width; uint8 or uint16) shrunk by ``factor`` as 8-bit grey.

    Each preview pixel is the maximum of a ``factor`` x ``factor`` block (the last partial row and
    column of blocks are cut off). uint8 frames keep their grey values; uint16 frames are scaled
    so that the frame's brightest pixel is 255 (bit depths below 16 fill the range too).
    """
    factor = int(factor)
    height, width = pixels.shape[0] // factor, pixels.shape[1] // factor
    cropped = np.asarray(pixels)[: height * factor, : width * factor]
    # maxima of strided views, rows then columns: ~10x faster than a reduction over a 4-D block view
    rows = np.maximum.reduce([cropped[i::factor] for i in range(factor)])
    small = np.maximum.reduce([rows[:, j::factor] for j in range(factor)])
    if small.dtype == np.uint8:
        return np.ascontiguousarray(small)
    top = int(small.max()) if small.size else 0
    return (small.astype(np.float32) * (255.0 / max(top, 1))).astype(np.uint8)


def raw_image(preview: np.ndarray, stamp_ns: int, frame_id: str) -> RawImage:
    """An 8-bit grey preview as a ``foxglove.RawImage`` (mono8)."""
    height, width = preview.shape
    return RawImage(timestamp=timestamp(stamp_ns), frame_id=frame_id, width=int(width), height=int(height),
                    encoding="mono8", step=int(width), data=np.ascontiguousarray(preview).tobytes())


def project_particles(metric, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image positions (x_px, y_px) of particles (x, y, z in metres) through a `plen_locate.camera.MetricModel`.

    The lateral position on the sensor does not depend on the lens type, so type 0 is used.
    Raises ArithmeticError where the distortion model cannot be inverted.
    """
    mm = 1e3
    x_px, y_px, _ = metric.object_to_image(points["x"] * mm, points["y"] * mm, points["z"] * mm, 0)
    return np.asarray(x_px, float), np.asarray(y_px, float)


def particle_marks(x_px: np.ndarray, y_px: np.ndarray, factor: int, stamp_ns: int,
                   diameter_px: float = 6.0) -> ImageAnnotations:
    """Circles at full-frame image positions (px, origin at the first pixel's centre), in preview pixels."""
    outline = Color(r=1.0, g=0.25, b=0.1, a=1.0)
    stamp = timestamp(stamp_ns)
    circles = [CircleAnnotation(timestamp=stamp, position=Point2(x=(x + 0.5) / factor, y=(y + 0.5) / factor),
                                diameter=diameter_px, thickness=1.0, outline_color=outline)
               for x, y in zip(np.asarray(x_px, float).tolist(), np.asarray(y_px, float).tolist())
               if np.isfinite(x) and np.isfinite(y)]
    return ImageAnnotations(circles=circles)


def optical_frame_transform(optical_frame: str, stamp_ns: int) -> FrameTransform:
    """The optical frame's pose in the camera body frame `BODY_FRAME`: same origin, axes turned (REP 103)."""
    x, y, z, w = OPTICAL_IN_BODY
    return FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=BODY_FRAME, child_frame_id=optical_frame,
                          translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=x, y=y, z=z, w=w))
