"""Image and PointCloud2 <-> numpy conversions: layouts, byte order, bad messages."""
import array

import numpy as np
import pytest
from sensor_msgs.msg import Image, PointCloud2, PointField

from plen_locate.common.clouds import PARTICLE_DTYPE, CloudFormatError, array_to_cloud, cloud_to_array
from plen_locate.common.images import ImageFormatError, array_to_image, image_to_array
from plen_locate.common.stamps import ns_to_stamp, stamp_to_ns

RNG = np.random.default_rng(20261213)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_image_round_trip(dtype):
    pixels = RNG.integers(0, np.iinfo(dtype).max, size=(37, 53), dtype=dtype)
    msg = array_to_image(pixels, 1_234_567_890_123, "plen_camera_optical")
    assert msg.encoding == ("mono8" if dtype == np.uint8 else "mono16")
    assert msg.step == 53 * np.dtype(dtype).itemsize and msg.is_bigendian == 0
    assert stamp_to_ns(msg.header.stamp) == 1_234_567_890_123
    back = image_to_array(msg)
    assert back.dtype == dtype and np.array_equal(back, pixels)


def _image(pixels_bytes: bytes, height, width, step, encoding, big=0) -> Image:
    msg = Image(height=height, width=width, step=step, encoding=encoding, is_bigendian=big)
    msg.data = array.array("B", pixels_bytes)
    return msg


def test_image_follows_step_padding_and_big_endian():
    pixels = RNG.integers(0, 65535, size=(5, 7), dtype=np.uint16)
    padded = np.zeros((5, 7 * 2 + 6), dtype=np.uint8)
    padded[:, :14] = pixels.astype(">u2").view(np.uint8).reshape(5, 14)
    msg = _image(padded.tobytes(), 5, 7, 20, "mono16", big=1)
    assert np.array_equal(image_to_array(msg), pixels)


@pytest.mark.parametrize("kwargs, kind", [
    (dict(encoding="rgb8"), "encoding"),
    (dict(step=3), "buffer"),
    (dict(data_len=10), "buffer"),
])
def test_image_refuses_bad_messages(kwargs, kind):
    height, width = 4, 6
    msg = _image(bytes(kwargs.get("data_len", height * width)), height, width,
                 kwargs.get("step", width), kwargs.get("encoding", "mono8"))
    with pytest.raises(ImageFormatError) as error:
        image_to_array(msg)
    assert error.value.kind == kind


def test_image_refuses_unexpected_size():
    msg = array_to_image(np.zeros((4, 6), np.uint8), 0, "f")
    with pytest.raises(ImageFormatError, match="expects 2048x2048") as error:
        image_to_array(msg, expected_shape=(2048, 2048))
    assert error.value.kind == "size"


def test_stamp_round_trip_and_negative():
    assert stamp_to_ns(ns_to_stamp(5_000_000_001)) == 5_000_000_001
    with pytest.raises(ValueError):
        ns_to_stamp(-1)


def test_cloud_round_trip():
    points = np.zeros(11, PARTICLE_DTYPE)
    for name in PARTICLE_DTYPE.names:
        points[name] = RNG.uniform(0, 200, size=11).astype(PARTICLE_DTYPE[name])
    msg = array_to_cloud(points, 42, "plen_camera_optical")
    assert [f.name for f in msg.fields] == list(PARTICLE_DTYPE.names)
    assert msg.point_step == PARTICLE_DTYPE.itemsize and msg.width == 11 and msg.height == 1
    back = cloud_to_array(msg)
    for name in PARTICLE_DTYPE.names:
        assert np.array_equal(back[name], points[name])


def test_cloud_padded_big_endian_from_another_producer():
    xyz = RNG.normal(size=(4, 3)).astype(np.float32)
    step = 16  # x y z then 4 bytes of padding, as PCL writes
    raw = np.zeros((4, step), np.uint8)
    raw[:, :12] = xyz.astype(">f4").view(np.uint8).reshape(4, 12)
    msg = PointCloud2(height=1, width=4, point_step=step, row_step=step * 4, is_bigendian=True, fields=[
        PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")])
    msg.data = array.array("B", raw.tobytes())
    back = cloud_to_array(msg)
    assert np.array_equal(np.stack([back["x"], back["y"], back["z"]], 1), xyz)


def test_cloud_errors_and_empty():
    points = np.zeros(3, np.dtype([("x", np.float32), ("y", np.float32)]))
    msg = array_to_cloud(points, 0, "f")
    with pytest.raises(CloudFormatError, match="lacks field") as error:
        cloud_to_array(msg)
    assert error.value.kind == "missing_field"
    msg.data = array.array("B", bytes(5))
    with pytest.raises(CloudFormatError) as error:
        cloud_to_array(msg, required_fields=("x",))
    assert error.value.kind == "buffer"
    empty = cloud_to_array(array_to_cloud(np.zeros(0, PARTICLE_DTYPE), 0, "f"))
    assert empty.shape == (0,) and set(PARTICLE_DTYPE.names) <= set(empty.dtype.names)


def test_depth_map_32fc1_round_trip_and_big_endian():
    from plen_locate.common.images import DEPTH_ENCODINGS

    depth = RNG.uniform(1.5, 12.0, size=(9, 11)).astype(np.float32)
    depth[0, :3] = 0.0  # no depth
    depth[1, 0] = np.nan
    msg = array_to_image(depth, 42, "plen_camera_optical")
    assert msg.encoding == "32FC1" and msg.step == 11 * 4
    back = image_to_array(msg, encodings=DEPTH_ENCODINGS)
    assert back.dtype == np.float32 and np.array_equal(back, depth, equal_nan=True)
    big = _image(depth.astype(">f4").tobytes(), 9, 11, 44, "32FC1", big=1)
    assert np.array_equal(image_to_array(big, encodings=DEPTH_ENCODINGS), depth, equal_nan=True)
    # raw-frame callers keep refusing depth maps, depth callers refuse raw frames
    with pytest.raises(ImageFormatError, match="32FC1") as error:
        image_to_array(msg)
    assert error.value.kind == "encoding"
    with pytest.raises(ImageFormatError, match="mono8") as error:
        image_to_array(array_to_image(np.zeros((4, 6), np.uint8), 0, "f"), encodings=DEPTH_ENCODINGS)
    assert error.value.kind == "encoding"


def test_particle_cloud_is_4_byte_aligned_and_older_26_byte_clouds_still_read():
    from plen_locate.bags import typestore

    points = np.zeros(5, PARTICLE_DTYPE)
    for name in PARTICLE_DTYPE.names:
        points[name] = RNG.uniform(0, 200, size=5).astype(PARTICLE_DTYPE[name])
    msg = array_to_cloud(points, 7, "plen_camera_optical")
    assert msg.point_step == 28 and msg.point_step % 4 == 0 and msg.row_step == 5 * 28
    assert [(f.name, f.offset) for f in msg.fields] == [
        ("x", 0), ("y", 4), ("z", 8), ("intensity", 12), ("residual_px", 16), ("virtual_depth", 20),
        ("lens_type", 24), ("n_views", 25)]
    assert bytes(msg.data)[26:28] == b"\0\0"  # the padding is zeros, not leftover memory
    # a recording made before the padding: same fields packed into point_step 26
    packed = np.dtype([(name, PARTICLE_DTYPE[name]) for name in PARTICLE_DTYPE.names])
    assert packed.itemsize == 26
    old = array_to_cloud(points.astype(packed), 7, "plen_camera_optical")
    assert old.point_step == 26
    store = typestore()  # and as a bag reader sees it (rosbags message, numpy data)
    raw = store.serialize_cdr(store.types["sensor_msgs/msg/PointCloud2"](
        header=store.types["std_msgs/msg/Header"](stamp=store.types["builtin_interfaces/msg/Time"](sec=0, nanosec=7),
                                                  frame_id="plen_camera_optical"),
        height=1, width=5, fields=[store.types["sensor_msgs/msg/PointField"](
            name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in old.fields],
        is_bigendian=False, point_step=26, row_step=130, data=np.frombuffer(bytes(old.data), np.uint8),
        is_dense=True), "sensor_msgs/msg/PointCloud2")
    from_bag = store.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    for cloud in (msg, old, from_bag):
        back = cloud_to_array(cloud)
        for name in PARTICLE_DTYPE.names:
            assert np.array_equal(back[name], points[name]), name
