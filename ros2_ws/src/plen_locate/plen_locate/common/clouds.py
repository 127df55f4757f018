"""sensor_msgs/PointCloud2 <-> numpy structured arrays.

plen's particle clouds carry one point per particle: ``x, y, z`` (float32, metres, camera optical
frame) plus per-particle fields (see `PARTICLE_DTYPE`). Reading follows ``point_step``,
``row_step``, field offsets and ``is_bigendian``, so clouds from other producers are read too, and
so are plen's own older recordings (``point_step`` 26, before the padding to 28).
"""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from plen_locate.common.stamps import ns_to_stamp

#: PointField datatype code -> numpy dtype (native order)
FIELD_DTYPES = {
    PointField.INT8: np.dtype(np.int8),
    PointField.UINT8: np.dtype(np.uint8),
    PointField.INT16: np.dtype(np.int16),
    PointField.UINT16: np.dtype(np.uint16),
    PointField.INT32: np.dtype(np.int32),
    PointField.UINT32: np.dtype(np.uint32),
    PointField.FLOAT32: np.dtype(np.float32),
    PointField.FLOAT64: np.dtype(np.float64),
}
_DTYPE_CODES = {dtype: code for code, dtype in FIELD_DTYPES.items()}

#: the fields every locator publishes on /plen/particles (x, y, z in metres): six float32 and two
#: uint8 (26 bytes), padded to a point_step of 28 so that every point starts 4-byte aligned (what
#: PCL-style and zero-copy readers expect); the two pad bytes belong to no field
PARTICLE_DTYPE = np.dtype([
    ("x", np.float32), ("y", np.float32), ("z", np.float32),
    ("intensity", np.float32), ("residual_px", np.float32), ("virtual_depth", np.float32),
    ("lens_type", np.uint8), ("n_views", np.uint8),
], align=True)


class CloudFormatError(ValueError):
    """A PointCloud2 that cannot be read as asked; ``kind`` is a stable counter key."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def array_to_cloud(points: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud2:
    """Return a structured array of N points as an unorganised (height 1) PointCloud2.

    Every field of ``points.dtype`` becomes a PointField (scalar fields of the types PointField
    knows); the buffer is little-endian with ``point_step = points.dtype.itemsize`` (padding
    bytes of the dtype included, and written as zeros).
    """
    points = np.asarray(points)
    if points.dtype.names is None or points.ndim != 1:
        raise ValueError("expected a 1-D structured array of points")
    fields = []
    for name in points.dtype.names:
        field_dtype, offset = points.dtype.fields[name][:2]
        code = _DTYPE_CODES.get(field_dtype.newbyteorder("="))
        if code is None or field_dtype.shape:
            raise ValueError(f"field '{name}' has type {field_dtype}, which PointField cannot describe")
        fields.append(PointField(name=name, offset=int(offset), datatype=code, count=1))
    little = np.zeros(points.shape, dtype=points.dtype.newbyteorder("<"))  # pad bytes zero, not leftovers
    for name in points.dtype.names:
        little[name] = points[name]
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = 1, int(points.shape[0])
    msg.fields = fields
    msg.is_bigendian = False
    msg.point_step = int(points.dtype.itemsize)
    msg.row_step = msg.point_step * msg.width
    msg.is_dense = True
    data = array.array("B")
    data.frombytes(np.ascontiguousarray(little).tobytes())
    msg.data = data
    return msg


def cloud_to_array(msg: PointCloud2, required_fields: tuple[str, ...] = ("x", "y", "z")) -> np.ndarray:
    """Return the points of a PointCloud2 as a 1-D structured array (native byte order, a copy).

    Raises `CloudFormatError` for a missing required field, a field type or count plen cannot
    read, or a buffer too short for ``row_step * height``. A cloud with zero points is valid
    and gives an empty array.
    """
    by_name = {f.name: f for f in msg.fields}
    missing = [name for name in required_fields if name not in by_name]
    if missing:
        raise CloudFormatError("missing_field", f"cloud lacks field(s) {missing}; has {sorted(by_name)}")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for field in msg.fields:
        dtype = FIELD_DTYPES.get(field.datatype)
        if dtype is None or field.count != 1:
            raise CloudFormatError("field_type", f"field '{field.name}' has datatype {field.datatype} x{field.count}")
        names.append(field.name)
        formats.append(dtype.newbyteorder(order))
        offsets.append(field.offset)
    point_step, height, width, row_step = int(msg.point_step), int(msg.height), int(msg.width), int(msg.row_step)
    if height * width == 0:
        return np.zeros(0, dtype=np.dtype({"names": names, "formats": [f.newbyteorder("=") for f in formats]}))
    if any(o + f.itemsize > point_step for o, f in zip(offsets, formats)) or row_step < point_step * width:
        raise CloudFormatError("layout", f"fields do not fit point_step {point_step} / row_step {row_step}")
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    if buffer.size < row_step * height:
        raise CloudFormatError("buffer",
                               f"data holds {buffer.size} B, expected row_step*height = {row_step * height} B")
    layout = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    rows = buffer[: row_step * height].reshape(height, row_step)[:, : point_step * width]
    points = np.ascontiguousarray(rows).view(layout).reshape(-1)
    native = np.dtype({"names": names, "formats": [f.newbyteorder("=") for f in formats]})
    out = np.empty(points.shape[0], dtype=native)
    for name in names:
        out[name] = points[name]
    return out


M_PER_MM = 1e-3


def table_to_points(table: np.ndarray) -> np.ndarray:
    """A locator's particle table (`plen_locate.particles`, mm) as `PARTICLE_DTYPE` points (x, y, z in metres)."""
    points = np.zeros(table.shape[0], dtype=PARTICLE_DTYPE)
    points["x"] = table["x_mm"] * M_PER_MM
    points["y"] = table["y_mm"] * M_PER_MM
    points["z"] = table["z_mm"] * M_PER_MM
    points["intensity"] = table["intensity"]
    points["residual_px"] = table["residual_px"]
    points["virtual_depth"] = table["virtual_depth"]
    points["lens_type"] = table["lens_type"]
    points["n_views"] = np.minimum(table["n_views"], np.iinfo(np.uint8).max)
    return points


def particle_cloud(table: np.ndarray, header) -> PointCloud2:
    """The /plen/particles cloud of one frame: the table's particles under the frame's header.

    ``is_dense`` is false when a position is NaN (a calibration without the metric section).
    """
    cloud = array_to_cloud(table_to_points(table), 0, header.frame_id)
    cloud.header = header
    cloud.is_dense = bool(np.isfinite(table["z_mm"]).all())
    return cloud
