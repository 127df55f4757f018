"""Live GenICam camera acquisition without ROS: buffers -> frames, stamps, lost frames, reconnects.

`HarvesterAcquirer` talks to a camera through a GenTL producer (``.cti``) with harvesters;
anything with the same three methods (`open`, `fetch`, `close`) can stand in for it, which is
how the conversion, timestamp and error paths are tested without hardware. `CameraStream`
turns buffers into `CameraFrame` items, one per call of `next_frame`, like the other sources.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

#: GenICam pixel formats plen accepts -> (ROS encoding, significant bits)
PIXEL_FORMATS = {
    "Mono8": ("mono8", 8), "Mono10": ("mono16", 10), "Mono12": ("mono16", 12), "Mono16": ("mono16", 16),
    "Mono10p": ("mono16", 10), "Mono12p": ("mono16", 12),
}


class CameraError(RuntimeError):
    """A camera that cannot be opened or read: no producer, no such camera, lost connection."""


class FetchTimeout(CameraError):
    """No buffer arrived within the fetch timeout (the camera may simply be waiting for a trigger)."""


@dataclass(frozen=True)
class RawBuffer:
    """One buffer as the camera delivered it.

    ``data`` is the payload as bytes (1-D uint8); ``frame_id`` the camera's block/frame counter;
    ``timestamp_ticks`` the device timestamp (None when the camera gives none) and
    ``timestamp_frequency_hz`` its tick rate.
    """

    frame_id: int
    width: int
    height: int
    pixel_format: str
    data: np.ndarray
    timestamp_ticks: int | None = None
    timestamp_frequency_hz: float = 1e9


class Acquirer(Protocol):
    def open(self) -> None: ...
    def fetch(self, timeout_s: float) -> RawBuffer: ...
    def close(self) -> None: ...


def _unpack_lsb(data: np.ndarray, bits: int, n_pixels: int) -> np.ndarray:
    """Unpack PFNC 'p' formats (Mono10p, Mono12p): pixels packed LSB first without padding."""
    needed = (n_pixels * bits + 7) // 8
    if data.size < needed:
        raise ValueError(f"packed buffer holds {data.size} B, {needed} B needed")
    bitstream = np.unpackbits(data[:needed], bitorder="little")[: n_pixels * bits].reshape(n_pixels, bits)
    weights = (1 << np.arange(bits, dtype=np.uint16)).astype(np.uint16)
    return (bitstream.astype(np.uint16) * weights).sum(axis=1, dtype=np.uint16)


def buffer_to_pixels(buffer: RawBuffer) -> np.ndarray:
    """The (height, width) pixels of a buffer: uint8 for Mono8, uint16 otherwise, MSB-aligned.

    sensor_msgs/Image has no bit-depth field: a 10- or 12-bit camera's values are shifted to the
    top of the 16 bits (value * 2**(16 - bits)), so that every consumer of a mono16 frame, live or
    recorded, reads it as full-scale 16 bit.

    Raises `ValueError` for an unsupported pixel format or a payload of the wrong size.
    """
    if buffer.pixel_format not in PIXEL_FORMATS:
        raise ValueError(f"pixel format {buffer.pixel_format} is not one of {sorted(PIXEL_FORMATS)}")
    n = buffer.width * buffer.height
    data = np.ascontiguousarray(buffer.data).view(np.uint8).reshape(-1)
    fmt = buffer.pixel_format
    if fmt == "Mono8":
        if data.size < n:
            raise ValueError(f"Mono8 buffer holds {data.size} B, {n} B needed")
        return data[:n].reshape(buffer.height, buffer.width)
    bits = PIXEL_FORMATS[fmt][1]
    if fmt.endswith("p"):
        pixels = _unpack_lsb(data, bits, n)
    elif data.size < 2 * n:
        raise ValueError(f"{fmt} buffer holds {data.size} B, {2 * n} B needed")
    else:
        pixels = data[: 2 * n].view("<u2").astype(np.uint16)
    if bits < 16:  # MSB-aligned: a mono16 frame is full-scale 16 bit (plen_locate.etc.levels)
        np.left_shift(pixels, 16 - bits, out=pixels)
    return pixels.reshape(buffer.height, buffer.width)


class LostFrameCounter:
    """Counts frames lost between consecutive camera frame ids (with counter wrap-around)."""

    def __init__(self, id_bits: int = 64):
        self.modulus = 1 << id_bits
        self.last_id: int | None = None
        self.lost = 0

    def update(self, frame_id: int) -> int:
        """Register ``frame_id``; returns how many frames were lost just before it."""
        gap = 0
        if self.last_id is not None:
            gap = (frame_id - self.last_id - 1) % self.modulus
            if gap > self.modulus // 2:  # an id that went backwards: a camera restart, not a loss
                gap = 0
        self.last_id = frame_id
        self.lost += gap
        return gap

    def reset(self) -> None:
        """Forget the last id (after a reconnection the camera may count from 0 again)."""
        self.last_id = None


class Timestamper:
    """Acquisition stamps in host nanoseconds: device ticks mapped onto the host clock.

    The first hardware-stamped frame fixes the offset (host receive time minus device time);
    later stamps follow the device clock, so they keep the camera's exposure spacing. Without
    device timestamps the host receive time is used.
    """

    def __init__(self, host_clock_ns: Callable[[], int] = time.time_ns):
        self.host_clock_ns = host_clock_ns
        self._offset_ns: int | None = None
        self.hardware = False

    def stamp_ns(self, buffer: RawBuffer) -> int:
        now = self.host_clock_ns()
        if buffer.timestamp_ticks is None or buffer.timestamp_ticks <= 0:
            self.hardware = False
            return now
        device_ns = round(buffer.timestamp_ticks * 1e9 / buffer.timestamp_frequency_hz)
        if self._offset_ns is None:
            self._offset_ns = now - device_ns
        self.hardware = True
        return device_ns + self._offset_ns

    def reset(self) -> None:
        self._offset_ns = None


@dataclass
class CameraFrame:
    """A converted frame: pixels, acquisition stamp (ns), camera frame id, frames lost before it."""

    pixels: np.ndarray
    stamp_ns: int
    frame_id: int
    lost_before: int
    hardware_stamp: bool


class CameraStream:
    """Buffers -> frames with lost-frame counting and reconnection after errors.

    `next_frame` returns a `CameraFrame`, or None after a timeout or a dropped connection (then
    ``state`` says which and the next call reconnects, at most every ``reconnect_interval_s``).
    Bad buffers are counted in ``bad_buffers`` with ``last_error``.
    """

    def __init__(self, acquirer: "Acquirer", reconnect_interval_s: float = 1.0, fetch_timeout_s: float = 1.0,
                 monotonic: Callable[[], float] = time.monotonic, host_clock_ns: Callable[[], int] = time.time_ns):
        self.acquirer = acquirer
        self.reconnect_interval_s = reconnect_interval_s
        self.fetch_timeout_s = fetch_timeout_s
        self.monotonic = monotonic
        self.lost = LostFrameCounter()
        self.timestamper = Timestamper(host_clock_ns)
        self.connected = False
        self.reconnects = 0
        self.timeouts = 0
        self.bad_buffers = 0
        self.last_error = ""
        self._next_attempt = 0.0
        self.state = "closed"

    def connect(self) -> None:
        """Open the camera; raises `CameraError` with the reason."""
        self.acquirer.open()
        self.connected = True
        self.state = "streaming"
        self.lost.reset()
        self.timestamper.reset()

    def next_frame(self) -> CameraFrame | None:
        if not self.connected:
            if self.monotonic() < self._next_attempt:
                return None
            try:
                self.connect()
                self.reconnects += 1
            except CameraError as error:
                self.last_error = str(error)
                self._next_attempt = self.monotonic() + self.reconnect_interval_s
                self.state = "reconnecting"
                return None
        try:
            buffer = self.acquirer.fetch(self.fetch_timeout_s)
        except FetchTimeout:
            self.timeouts += 1
            self.state = "waiting"
            return None
        except CameraError as error:
            self.last_error = str(error)
            self.connected = False
            self.state = "reconnecting"
            self._next_attempt = self.monotonic() + self.reconnect_interval_s
            try:
                self.acquirer.close()
            except CameraError:
                pass
            return None
        try:
            pixels = buffer_to_pixels(buffer)
        except ValueError as error:
            self.bad_buffers += 1
            self.last_error = f"frame {buffer.frame_id}: {error}"
            self.lost.update(buffer.frame_id)
            return None
        self.state = "streaming"
        lost = self.lost.update(buffer.frame_id)
        return CameraFrame(pixels, self.timestamper.stamp_ns(buffer), buffer.frame_id, lost, self.timestamper.hardware)

    def close(self) -> None:
        if self.connected:
            self.acquirer.close()
        self.connected = False
        self.state = "closed"


class HarvesterAcquirer:
    """A GenICam camera through a GenTL producer, with harvesters.

    Parameters
    ----------
    cti_path : str
        The GenTL producer file (``.cti``) of the camera's vendor.
    serial_number : str
        Camera to open; empty opens the only camera found (an error if there are several).
    exposure_us, frame_rate_hz : float
        Set on the camera when > 0 (GenICam ``ExposureTime`` in us, ``AcquisitionFrameRate`` in Hz).
    pixel_format : str
        GenICam ``PixelFormat`` to set (one of `PIXEL_FORMATS`).
    """

    def __init__(self, cti_path: str, serial_number: str = "", exposure_us: float = 0.0,
                 frame_rate_hz: float = 0.0, pixel_format: str = "Mono8"):
        if pixel_format not in PIXEL_FORMATS:
            raise CameraError(f"pixel format {pixel_format} is not one of {sorted(PIXEL_FORMATS)}")
        self.cti_path, self.serial_number = cti_path, serial_number
        self.exposure_us, self.frame_rate_hz, self.pixel_format = exposure_us, frame_rate_hz, pixel_format
        self._harvester = None
        self._acquirer = None

    def open(self) -> None:
        """Load the producer, open the camera, apply the settings and start acquisition.

        Every failure, GenICam's and GenTL's exceptions included, is raised as `CameraError`
        naming the step, after releasing whatever was opened (a camera left created stays
        locked by this process until it exits).
        """
        if not self.cti_path or not Path(self.cti_path).is_file():
            raise CameraError(f"GenTL producer not found: '{self.cti_path}' (set cti_path to the vendor's .cti file)")
        try:
            from harvesters.core import Harvester
        except ImportError as error:
            raise CameraError(f"harvesters is not installed: {error}") from error
        harvester = Harvester()
        acquirer = None
        step = f"cannot load GenTL producer {self.cti_path}"
        try:
            harvester.add_file(self.cti_path)
            harvester.update()
            step = f"cannot open a camera through {self.cti_path}"
            acquirer = harvester.create(self._device_to_open(harvester.device_info_list))
            node_map = acquirer.remote_device.node_map
            for name, value in self._settings():
                step = f"cannot set {name} = {value} on the camera"
                getattr(node_map, name).value = value
            step = "cannot start acquisition"
            acquirer.start()
        except Exception as error:  # noqa: BLE001 - GenICam/GenTL raise vendor- and feature-specific types
            self._release(acquirer, harvester)
            if isinstance(error, CameraError):
                raise
            raise CameraError(f"{step}: {type(error).__name__}: {error}") from error
        self._harvester, self._acquirer = harvester, acquirer

    def _device_to_open(self, devices) -> dict | int:
        """What `Harvester.create` opens: the camera of ``serial_number``, or the only one found."""
        serials = [getattr(d, "serial_number", "?") for d in devices]
        if not devices:
            raise CameraError(f"no camera found through {self.cti_path}")
        if self.serial_number:
            if self.serial_number not in serials:
                raise CameraError(f"camera {self.serial_number} not found; found {serials}")
            return {"serial_number": self.serial_number}
        if len(devices) > 1:
            raise CameraError(f"several cameras found {serials}: set serial_number")
        return 0

    def _settings(self) -> list[tuple[str, str | float]]:
        """The GenICam feature writes of `open`, in order: (feature name, value)."""
        settings: list[tuple[str, str | float]] = [("PixelFormat", self.pixel_format)]
        if self.exposure_us > 0:
            settings.append(("ExposureTime", float(self.exposure_us)))
        if self.frame_rate_hz > 0:
            settings.append(("AcquisitionFrameRate", float(self.frame_rate_hz)))
        return settings

    @staticmethod
    def _release(acquirer, harvester) -> list[str]:
        """Stop and destroy the camera, then reset the harvester, each tried whatever the others raise.

        Returns what failed, one 'step: error' each.
        """
        steps = [("stop", acquirer.stop), ("destroy", acquirer.destroy)] if acquirer is not None else []
        if harvester is not None:
            steps.append(("reset", harvester.reset))
        failed = []
        for name, step in steps:
            try:
                step()
            except Exception as error:  # noqa: BLE001 - GenTL raises many types; the rest must still run
                failed.append(f"{name}: {type(error).__name__}: {error}")
        return failed

    def fetch(self, timeout_s: float) -> RawBuffer:
        from genicam.gentl import TimeoutException

        try:
            with self._acquirer.fetch(timeout=timeout_s) as buffer:
                component = buffer.payload.components[0]
                frequency = getattr(buffer, "timestamp_frequency", 0) or 1e9
                return RawBuffer(frame_id=int(buffer.frame_id), width=int(component.width),
                                 height=int(component.height), pixel_format=str(component.data_format),
                                 data=np.array(component.data, copy=True).view(np.uint8).reshape(-1),
                                 timestamp_ticks=int(buffer.timestamp) or None, timestamp_frequency_hz=float(frequency))
        except TimeoutException as error:
            raise FetchTimeout(f"no frame within {timeout_s} s") from error
        except Exception as error:  # noqa: BLE001 - GenTL raises many types on a pulled cable
            raise CameraError(f"camera connection lost: {type(error).__name__}: {error}") from error

    def close(self) -> None:
        """Release the camera and the producer; `CameraError` afterwards if any step failed."""
        acquirer, harvester = self._acquirer, self._harvester
        self._acquirer = self._harvester = None
        failed = self._release(acquirer, harvester)
        if failed:
            raise CameraError(f"closing the camera failed: {'; '.join(failed)}")
