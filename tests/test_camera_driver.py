"""camera_node's core against a fake acquirer: pixel formats, stamps, lost frames, reconnection."""
from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from conftest import executable, spin_until
from plen_driver.camera import (
    CameraError,
    CameraStream,
    FetchTimeout,
    LostFrameCounter,
    RawBuffer,
    Timestamper,
    buffer_to_pixels,
)

RNG = np.random.default_rng(3)


def pack_lsb(values: np.ndarray, bits: int) -> np.ndarray:
    """Reference PFNC packing, one pixel at a time (slow, obviously right)."""
    out = bytearray((values.size * bits + 7) // 8)
    position = 0
    for value in values.tolist():
        for bit in range(bits):
            if value >> bit & 1:
                out[position // 8] |= 1 << (position % 8)
            position += 1
    return np.frombuffer(bytes(out), np.uint8)


@pytest.mark.parametrize("fmt, bits", [("Mono10p", 10), ("Mono12p", 12)])
def test_packed_formats_unpack_to_camera_values_msb_aligned(fmt, bits):
    pixels = RNG.integers(0, 2**bits, size=(6, 10), dtype=np.uint16)
    buffer = RawBuffer(0, 10, 6, fmt, pack_lsb(pixels.reshape(-1), bits))
    assert np.array_equal(buffer_to_pixels(buffer), pixels << (16 - bits))


def test_mono8_and_mono12_containers():
    mono8 = RNG.integers(0, 256, size=(4, 5), dtype=np.uint8)
    assert np.array_equal(buffer_to_pixels(RawBuffer(0, 5, 4, "Mono8", mono8.reshape(-1))), mono8)
    mono12 = RNG.integers(0, 4096, size=(4, 5), dtype=np.uint16)
    out = buffer_to_pixels(RawBuffer(0, 5, 4, "Mono12", mono12.astype("<u2").view(np.uint8)))
    # MSB-aligned: the full scale of a mono16 frame is 16 bit whatever the camera's depth
    assert out.dtype == np.uint16 and np.array_equal(out, mono12 * 16)
    full = np.full(20, 4095, "<u2").view(np.uint8)
    assert buffer_to_pixels(RawBuffer(0, 5, 4, "Mono12", full)).max() == 0xFFF0


@pytest.mark.parametrize("buffer, message", [
    (RawBuffer(0, 5, 4, "BayerRG8", np.zeros(20, np.uint8)), "not one of"),
    (RawBuffer(0, 5, 4, "Mono8", np.zeros(19, np.uint8)), "20 B needed"),
    (RawBuffer(0, 5, 4, "Mono12", np.zeros(39, np.uint8)), "40 B needed"),
    (RawBuffer(0, 5, 4, "Mono12p", np.zeros(29, np.uint8)), "30 B needed"),
])
def test_bad_buffers_are_refused(buffer, message):
    with pytest.raises(ValueError, match=message):
        buffer_to_pixels(buffer)


def test_lost_frames_with_wrap_and_restart():
    counter = LostFrameCounter(id_bits=16)
    gaps = [counter.update(i) for i in (65533, 65534, 1, 2, 5)]  # 65535 and 0 lost over the wrap, then 3, 4
    assert gaps == [0, 0, 2, 0, 2] and counter.lost == 4
    assert counter.update(0) == 0  # went backwards: a restart, not 65k lost frames


def test_hardware_stamps_keep_the_camera_spacing():
    host = iter([1_000_000_000_000, 1_000_900_000_000, 1_002_000_000_000])
    stamper = Timestamper(host_clock_ns=lambda: next(host))
    frequency = 125e6  # 8 ns ticks
    stamps = [stamper.stamp_ns(RawBuffer(k, 1, 1, "Mono8", np.zeros(1, np.uint8), 10_000 + k * 694_444, frequency))
              for k in range(3)]
    assert stamps[0] == 1_000_000_000_000 and stamper.hardware
    assert np.diff(stamps).tolist() == [round(694_444 * 8)] * 2  # exposure spacing, not host jitter
    assert Timestamper(host_clock_ns=lambda: 42).stamp_ns(RawBuffer(0, 1, 1, "Mono8", np.zeros(1, np.uint8))) == 42


class FakeAcquirer:
    """Plays a script: ints are frame ids, 'timeout', 'pull' (connection lost), 'open_fail:N'."""

    def __init__(self, script, width=8, height=6):
        self.script = list(script)
        self.width, self.height = width, height
        self.open_failures = 0
        self.opened = 0
        self.closed = 0

    def open(self):
        if self.script and isinstance(self.script[0], str) and self.script[0].startswith("open_fail"):
            self.script.pop(0)
            raise CameraError("no camera found through fake.cti")
        self.opened += 1

    def fetch(self, timeout_s):
        item = self.script.pop(0) if self.script else "timeout"
        if item == "timeout":
            time.sleep(min(timeout_s, 0.02))
            raise FetchTimeout("no frame")
        if item == "pull":
            raise CameraError("camera connection lost: cable pulled")
        if item == "bad":
            return RawBuffer(99, self.width, self.height, "Mono8", np.zeros(3, np.uint8))
        pixels = np.full(self.width * self.height, item % 256, np.uint8)
        return RawBuffer(item, self.width, self.height, "Mono8", pixels, 1000 + 100 * item, 1e3)

    def close(self):
        self.closed += 1


def test_stream_survives_timeouts_cable_pull_and_failed_reopens():
    clock = [0.0]
    fake = FakeAcquirer([0, 1, "timeout", 3, "pull", "open_fail", "open_fail", 0, 1, "bad", 2])
    stream = CameraStream(fake, reconnect_interval_s=0.5, monotonic=lambda: clock[0], host_clock_ns=lambda: 5)
    stream.connect()
    frames = []
    for _ in range(40):
        frame = stream.next_frame()
        clock[0] += 0.2
        if frame is not None:
            frames.append(frame)
        if not fake.script and frame is None and stream.state == "waiting":
            break
    assert [f.frame_id for f in frames] == [0, 1, 3, 0, 1, 2]
    assert [f.lost_before for f in frames] == [0, 0, 1, 0, 0, 0]
    assert stream.reconnects == 1 and fake.opened == 2 and fake.closed == 1
    assert stream.timeouts >= 1 and stream.bad_buffers == 1 and "frame 99" in stream.last_error
    assert np.all(frames[3].pixels == 0) and frames[3].pixels.shape == (6, 8)


def test_camera_node_without_producer_fails_with_one_clear_message(ros_env, tmp_path):
    result = subprocess.run([executable("plen_driver", "camera_node")], env=ros_env, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2
    assert "GenTL producer not found: ''" in result.stderr
    assert "Traceback" not in result.stderr
    not_a_producer = tmp_path / "vendor.cti"
    not_a_producer.write_bytes(b"not a shared library")
    command = [executable("plen_driver", "camera_node"), "--ros-args", "-p", f"cti_path:={not_a_producer}"]
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "vendor.cti" in result.stderr and "Traceback" not in result.stderr


def test_camera_node_publishes_frames_and_frame_info_from_an_injected_acquirer(rclpy_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from plen_driver.camera_node import CameraNode
    from plen_locate.common.images import image_to_array
    from plen_locate.common.qos import data_qos
    from plen_msgs.msg import FrameInfo

    listener = Node("listener", context=rclpy_context)
    images, infos = [], []
    listener.create_subscription(Image, "/plen/image_raw", images.append, data_qos(50))
    listener.create_subscription(FrameInfo, "/plen/frame_info", infos.append, data_qos(50))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(listener)
    assert spin_until(listener, lambda: True, 0.5, executor)
    fake = FakeAcquirer(["timeout"] * 50 + [10, 11, 14, 15])  # 1 s for discovery, then frames; 12, 13 lost
    node = CameraNode(acquirer=fake, context=rclpy_context)
    executor.add_node(node)
    try:
        assert spin_until(listener, lambda: len(infos) >= 4 and len(images) >= 4, 30, executor)
    finally:
        node.destroy_node()
    assert [i.frame_id_camera for i in infos] == [10, 11, 14, 15]
    assert [i.frames_lost for i in infos] == [0, 0, 2, 2]
    assert [int(image_to_array(m)[0, 0]) for m in images] == [10, 11, 14, 15]
    assert images[0].header.frame_id == "plen_camera_optical" and images[0].encoding == "mono8"
    listener.destroy_node()


class FakeFeature:
    """One GenICam feature of a fake node map; writing it raises ``error`` when given."""

    def __init__(self, log: list, name: str, error: Exception | None = None):
        self.log, self.name, self.error = log, name, error

    @property
    def value(self):
        return None

    @value.setter
    def value(self, value):
        if self.error is not None:
            raise self.error
        self.log.append(f"{self.name}={value}")


class FakeImageAcquirer:
    """What `Harvester.create` returns, with genicam exceptions where a test puts them."""

    def __init__(self, log: list, feature_errors: dict, start_error: Exception | None, stop_error: Exception | None):
        names = ("PixelFormat", "ExposureTime", "AcquisitionFrameRate")
        node_map = type("NodeMap", (), {})()
        for name in names:
            setattr(node_map, name, FakeFeature(log, name, feature_errors.get(name)))
        self.remote_device = type("RemoteDevice", (), {"node_map": node_map})()
        self.log, self.start_error, self.stop_error = log, start_error, stop_error

    def start(self):
        if self.start_error is not None:
            raise self.start_error
        self.log.append("start")

    def stop(self):
        self.log.append("stop")
        if self.stop_error is not None:
            raise self.stop_error

    def destroy(self):
        self.log.append("destroy")


def fake_harvesters(monkeypatch, feature_errors=None, start_error=None, stop_error=None, create_error=None):
    """Install a fake `harvesters.core` whose Harvester logs its calls; returns the log."""
    import sys
    import types

    log: list[str] = []

    class Harvester:
        device_info_list = [types.SimpleNamespace(serial_number="R5-1")]

        def add_file(self, path):
            log.append("add_file")

        def update(self):
            log.append("update")

        def create(self, which):
            if create_error is not None:
                raise create_error
            log.append(f"create {which}")
            return FakeImageAcquirer(log, feature_errors or {}, start_error, stop_error)

        def reset(self):
            log.append("reset")

    core = types.ModuleType("harvesters.core")
    core.Harvester = Harvester
    monkeypatch.setitem(sys.modules, "harvesters", types.ModuleType("harvesters"))
    monkeypatch.setitem(sys.modules, "harvesters.core", core)
    return log


@pytest.fixture
def cti(tmp_path):
    path = tmp_path / "vendor.cti"
    path.write_bytes(b"")
    return str(path)


def test_harvester_acquirer_opens_sets_features_and_closes_everything(monkeypatch, cti):
    from plen_driver.camera import HarvesterAcquirer

    log = fake_harvesters(monkeypatch)
    camera = HarvesterAcquirer(cti, serial_number="R5-1", exposure_us=500.0, frame_rate_hz=90.0, pixel_format="Mono12")
    camera.open()
    assert log == ["add_file", "update", "create {'serial_number': 'R5-1'}", "PixelFormat=Mono12",
                   "ExposureTime=500.0", "AcquisitionFrameRate=90.0", "start"]
    camera.close()
    assert log[-3:] == ["stop", "destroy", "reset"]


@pytest.mark.parametrize("where", ["PixelFormat", "ExposureTime", "AcquisitionFrameRate", "start", "create"])
def test_genicam_errors_while_opening_become_camera_errors_and_release_the_camera(monkeypatch, cti, where):
    """A feature write the camera refuses, a failing start or create: CameraError, nothing left open."""
    from genicam.genapi import AccessException, LogicalErrorException, OutOfRangeException
    from genicam.gentl import ResourceInUseException

    from plen_driver.camera import HarvesterAcquirer

    errors = {"PixelFormat": LogicalErrorException("Mono12 is not an entry of PixelFormat"),
              "ExposureTime": OutOfRangeException("value 5e+06 greater than max 1e+06"),
              "AcquisitionFrameRate": AccessException("node is not writable")}
    log = fake_harvesters(monkeypatch, feature_errors={where: errors.get(where)},
                          start_error=ResourceInUseException("stream in use") if where == "start" else None,
                          create_error=ResourceInUseException("device in use") if where == "create" else None)
    camera = HarvesterAcquirer(cti, exposure_us=5e6, frame_rate_hz=90.0, pixel_format="Mono12")
    with pytest.raises(CameraError) as info:
        camera.open()
    message = str(info.value)
    if where == "create":
        assert message.startswith("cannot open a camera through") and "device in use" in message
        assert log[-1] == "reset" and "destroy" not in log
    else:
        expected = "cannot start acquisition" if where == "start" else f"cannot set {where} = "
        assert message.startswith(expected), message
        assert type(errors.get(where, ResourceInUseException("x"))).__name__ in message
        assert log[-2:] == ["destroy", "reset"]     # the half-opened camera and the producer are released
    assert camera._acquirer is None and camera._harvester is None


def test_a_camera_stream_reconnects_after_a_refused_feature_write(monkeypatch, cti):
    """Through CameraStream: the open fails with CameraError (not a genicam type), the stream keeps going."""
    from genicam.genapi import OutOfRangeException

    from plen_driver.camera import HarvesterAcquirer

    fake_harvesters(monkeypatch, feature_errors={"ExposureTime": OutOfRangeException("too long")})
    stream = CameraStream(HarvesterAcquirer(cti, exposure_us=5e6), reconnect_interval_s=0.5, monotonic=lambda: 0.0)
    assert stream.next_frame() is None
    assert stream.state == "reconnecting" and "cannot set ExposureTime" in stream.last_error


def test_close_releases_the_producer_even_when_stop_fails(monkeypatch, cti):
    from genicam.gentl import IoException

    from plen_driver.camera import HarvesterAcquirer

    log = fake_harvesters(monkeypatch, stop_error=IoException("cable pulled"))
    camera = HarvesterAcquirer(cti)
    camera.open()
    with pytest.raises(CameraError, match="stop: IoException: cable pulled"):
        camera.close()
    assert log[-3:] == ["stop", "destroy", "reset"]
