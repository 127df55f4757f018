"""Synthetic recordings: frames of a flow seen by a preset camera, plus everything to check them.

A recording directory holds::

    frames/000000.png ...   or  frames/000000.tiff ...   or  bag/ (rosbag2, MCAP or sqlite3)
    white.png | white.tiff       flat-field image of the micro-lens array (calibrate_mla input)
    calibration.yaml             the preset's exact calibration (calibration.save_calibration)
    ground_truth.csv             one row per particle and frame (columns: GROUND_TRUTH_COLUMNS)
    ground_truth.npz             optional: the same plus every micro-image of every particle
    recording.yaml               what produced it (preset, flow, seed, camera parameters)

Frames are stamped ``start_ns + round(k * 1e9 / fps)`` (the stamps replay_node gives image
files at that fps). Bags carry sensor_msgs/msg/Image on ``/plen/image_raw`` with frame_id
``plen_camera_optical``, log time = stamp. Same configuration and seed, same bytes.
"""
from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import yaml

from plen_driver.synth.flows import FLOW_NAMES, Flow, make_flow
from plen_driver.synth.render import OpticsParams, SensorParams, SyntheticCamera
from plen_driver.synth.truth import FrameTruth, MicroImages
from plen_locate import topics
from plen_locate.calibration import save_calibration
from plen_locate.camera import N_LENS_TYPES
from plen_locate.ground_truth import GROUND_TRUTH_COLUMNS
from plen_locate.presets import PRESETS, get_preset
from plen_locate.settings import check_settings, setting

__all__ = [
    "FORMATS",
    "RecordingConfig",
    "RecordingSummary",
    "SimulatedFrame",
    "Simulator",
    "write_recording",
]

NS_PER_S = 1_000_000_000
FORMATS = ("png", "tiff", "mcap", "sqlite3")
FRAME_ID = "plen_camera_optical"

@dataclass(frozen=True)
class RecordingConfig:
    """What to simulate (each setting declared once, `plen_locate.settings.setting`)."""

    preset: str = setting("macro_f2.4", "Camera preset (plen_locate.presets).", choices=tuple(sorted(PRESETS)))
    flow: str = setting("vortex_ring", "Flow seen by the camera, sized for the preset volume.", choices=FLOW_NAMES)
    n_particles: int = setting(1000, "Particles of the advected flows (the fixed-field target brings its own "
                               "dots).", minimum=0)
    n_frames: int = setting(10, "Frames to write.", minimum=1)
    fps: float = setting(10.0, "Frame rate (Hz): sets the stamps.", minimum=0.0, exclusive_minimum=True, unit="Hz")
    seed: int = setting(0, "Random seed: same seed, same bytes.")
    fmt: str = setting("png", "Image files or rosbag2 storage.", choices=FORMATS)
    bit_depth: int = setting(8, "8 (mono8) or 16 (mono16).", choices=(8, 16))
    start_ns: int = setting(0, "Stamp of frame 0.", minimum=0)
    write_npz: bool = setting(False, "Also write ground_truth.npz with all micro-images.")

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class SimulatedFrame:
    """One simulated frame: index, stamp, pixels, exact truth and truth velocities (mm/frame)."""

    index: int
    stamp_ns: int
    image: np.ndarray
    truth: FrameTruth
    velocity_mm_per_frame: np.ndarray


class Simulator:
    """A preset camera looking at a flow: frame k on demand, deterministic for a seed.

    Parameters
    ----------
    preset : str
    flow : str or Flow
        A flow name (sized for the preset volume) or a ready flow.
    n_particles, seed, n_frames : int
        Passed to `flows.make_flow` (n_frames sizes the fixed-field target).
    fps : float
    bit_depth : {8, 16}
    start_ns : int
    optics, sensor : optional camera parameters (defaults: the preset's).

    Notes
    -----
    Frame k's noise comes from ``default_rng([seed, 1, k])``, the white image's from
    ``default_rng([seed, 2])``: any frame can be rendered alone and comes out identical.
    """

    def __init__(self, preset: str, flow: str | Flow, n_particles: int = 1000, seed: int = 0, n_frames: int = 101,
                 fps: float = 10.0, bit_depth: int = 8, start_ns: int = 0, optics: OpticsParams | None = None,
                 sensor: SensorParams | None = None):
        self.preset = get_preset(preset)
        self.camera = SyntheticCamera.from_preset(preset, optics, sensor)
        if isinstance(flow, Flow):
            self.flow = flow
        else:
            self.flow = make_flow(flow, self.preset.volume_mm, n_particles=n_particles, seed=seed, n_frames=n_frames,
                                  particle_diameters_mm=self.preset.particle_diameters_mm)
        if bit_depth not in (8, 16):
            raise ValueError(f"bit depth must be 8 or 16, got {bit_depth}")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self._arguments = (preset, flow, n_particles, seed, n_frames, fps, bit_depth, start_ns, optics, sensor)
        self.seed = int(seed)
        self.fps = float(fps)
        self.bit_depth = int(bit_depth)
        self.start_ns = int(start_ns)

    def stamp_ns(self, frame_index: int) -> int:
        """Acquisition time of frame k (ns)."""
        return self.start_ns + round(int(frame_index) * NS_PER_S / self.fps)

    def frame(self, frame_index: int) -> SimulatedFrame:
        """Render frame k of the flow."""
        k = int(frame_index)
        particles = self.flow.particles(k)
        _, velocity = self.flow.velocity(k)
        rng = np.random.default_rng([self.seed, 1, k])
        image, truth = self.camera.render(particles, rng, self.bit_depth, k, self.stamp_ns(k))
        return SimulatedFrame(k, self.stamp_ns(k), image, truth, velocity)

    def frames(self, n_frames: int, jobs: int = 1) -> Iterator[SimulatedFrame]:
        """Frames 0 .. n_frames-1 in order, rendered in ``jobs`` processes (same bytes for any ``jobs``)."""
        if jobs <= 1:
            for k in range(int(n_frames)):
                yield self.frame(k)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        window = 2 * jobs  # bounded: frames are 4 MB each
        # spawn, not fork: a forked child of a process with threads (DDS, OpenCV) can deadlock
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_render_worker, initargs=(self._arguments,)) as pool:
            pending = []
            for k in range(int(n_frames)):
                pending.append(pool.submit(_render_in_worker, k))
                if len(pending) >= window:
                    yield pending.pop(0).result()
            for future in pending:
                yield future.result()

    def white(self) -> np.ndarray:
        """The white (flat-field) image at the recording's bit depth."""
        return self.camera.render_white(np.random.default_rng([self.seed, 2]), bit_depth=self.bit_depth)


_WORKER_SIMULATOR: Simulator | None = None


def _init_render_worker(arguments: tuple) -> None:
    global _WORKER_SIMULATOR
    import cv2

    cv2.setNumThreads(1)  # the processes are the parallelism
    _WORKER_SIMULATOR = Simulator(*arguments)


def _render_in_worker(frame_index: int) -> SimulatedFrame:
    return _WORKER_SIMULATOR.frame(frame_index)


@dataclass(frozen=True)
class RecordingSummary:
    """What `write_recording` wrote."""

    directory: Path
    frames: int
    particle_rows: int
    frames_path: Path
    ground_truth_csv: Path
    calibration: Path
    white: Path


def _truth_rows(frame: SimulatedFrame) -> Iterator[list[str]]:
    truth = frame.truth

    def num(value: float, digits: int) -> str:
        return f"{value:.{digits}f}" if np.isfinite(value) else ""

    for row in range(len(truth)):
        cells = [str(frame.index), str(frame.stamp_ns), str(int(truth.particle_id[row]))]
        cells += [num(c, 6) for c in truth.xyz_mm[row]]
        cells.append(num(truth.diameter_mm[row], 6))
        cells += [num(c, 7) for c in frame.velocity_mm_per_frame[row]]
        for t in range(N_LENS_TYPES):
            cells += [num(truth.x_px[row, t], 4), num(truth.y_px[row, t], 4), num(truth.virtual_depth[row, t], 6),
                      str(int(truth.n_views[row, t]))]
        yield cells


def _micro_table(frames: list[int], tables: list[MicroImages]) -> dict[str, np.ndarray]:
    if not tables:
        return {}
    merged = MicroImages.concatenate(tables)
    out = {f"micro_{name}": getattr(merged, name) for name in MicroImages.__dataclass_fields__}
    out["micro_frame"] = np.concatenate([np.full(len(t), k, dtype=np.int64) for k, t in zip(frames, tables)])
    return out


def write_recording(directory, config: RecordingConfig,
                    progress: Callable[[int, int], None] | None = None, jobs: int = 1) -> RecordingSummary:
    """Simulate and write a recording (layout in the module docstring).

    Parameters
    ----------
    directory : path
        Created if missing; must not already hold frames or a bag.
    config : RecordingConfig
    progress : callable(done, total), optional
    jobs : int
        Render in this many processes; the recording is the same for any value.

    Returns
    -------
    RecordingSummary
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    frames_path = directory / ("bag" if config.fmt in ("mcap", "sqlite3") else "frames")
    if frames_path.exists():
        raise FileExistsError(f"{frames_path}: already exists; choose an empty output directory")
    simulator = Simulator(config.preset, config.flow, config.n_particles, config.seed, config.n_frames, config.fps,
                          config.bit_depth, config.start_ns)
    suffix = "tiff" if config.fmt == "tiff" else "png"
    white_path = directory / f"white.{suffix}"
    _write_image(white_path, simulator.white())
    calibration_path = directory / "calibration.yaml"
    save_calibration(simulator.preset.calibration, calibration_path)

    csv_path = directory / "ground_truth.csv"
    npz_frames: list[SimulatedFrame] = []
    rows_written = 0
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(GROUND_TRUTH_COLUMNS)

    def frames() -> Iterator[SimulatedFrame]:
        nonlocal rows_written
        for frame in simulator.frames(config.n_frames, jobs):
            for cells in _truth_rows(frame):
                writer.writerow(cells)
                rows_written += 1
            if config.write_npz:
                npz_frames.append(_light(frame))
            if progress:
                progress(frame.index + 1, config.n_frames)
            yield frame

    if config.fmt in ("mcap", "sqlite3"):
        _write_bag(frames_path, frames(), config.fmt)
    else:
        frames_path.mkdir(parents=True)
        for frame in frames():
            _write_image(frames_path / f"{frame.index:06d}.{suffix}", frame.image)
    csv_path.write_text(buffer.getvalue())
    if config.write_npz:
        _write_npz(directory / "ground_truth.npz", npz_frames)
    manifest = {
        "plen_recording": 1,
        "config": asdict(config),
        "frames": str(frames_path.name),
        "topic": topics.IMAGE_RAW if config.fmt in ("mcap", "sqlite3") else None,
        "frame_id": FRAME_ID,
        "camera": {"optics": _plain(asdict(simulator.camera.optics)), "sensor": asdict(simulator.camera.sensor),
                   "f_number": simulator.camera.f_number, "spot_sigma_px": simulator.camera.spot_sigma_px},
        "flow": _flow_description(simulator.flow),
        "volume_mm": np.asarray(simulator.preset.volume_mm).tolist(),
    }
    (directory / "recording.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return RecordingSummary(directory, config.n_frames, rows_written, frames_path, csv_path, calibration_path,
                            white_path)


def _light(frame: SimulatedFrame) -> SimulatedFrame:
    """The frame without its pixels (kept for the npz)."""
    return SimulatedFrame(frame.index, frame.stamp_ns, np.zeros((0, 0), np.uint8), frame.truth,
                          frame.velocity_mm_per_frame)


def _write_npz(path: Path, frames: list[SimulatedFrame]) -> None:
    truths = [f.truth for f in frames]
    data = {
        "frame": np.concatenate([np.full(len(t), t.frame_index, np.int64) for t in truths]),
        "stamp_ns": np.concatenate([np.full(len(t), t.stamp_ns, np.int64) for t in truths]),
        "particle_id": np.concatenate([t.particle_id for t in truths]),
        "xyz_mm": np.concatenate([t.xyz_mm for t in truths]),
        "diameter_mm": np.concatenate([t.diameter_mm for t in truths]),
        "velocity_mm_per_frame": np.concatenate([f.velocity_mm_per_frame for f in frames]),
        "x_px": np.concatenate([t.x_px for t in truths]),
        "y_px": np.concatenate([t.y_px for t in truths]),
        "virtual_depth": np.concatenate([t.virtual_depth for t in truths]),
        "n_views": np.concatenate([t.n_views for t in truths]),
    }
    data.update(_micro_table([t.frame_index for t in truths], [t.micro_images for t in truths]))
    with open(path, "wb") as stream:
        np.savez_compressed(stream, **data)


def _write_image(path: Path, pixels: np.ndarray) -> None:
    if not cv2.imwrite(str(path), pixels):
        raise OSError(f"{path}: could not write image")


def _write_bag(path: Path, frames: Iterator[SimulatedFrame], storage: str) -> int:
    from plen_locate.bags import image_bag_message, typestore, write_bag

    store = typestore()

    def messages():
        for frame in frames:
            yield topics.IMAGE_RAW, frame.stamp_ns, image_bag_message(store, frame.image, frame.stamp_ns, FRAME_ID)

    return write_bag(path, {topics.IMAGE_RAW: "sensor_msgs/msg/Image"}, messages(), storage=storage)


def _flow_description(flow: Flow) -> dict:
    out = {"name": flow.name, "class": type(flow).__name__}
    for key, value in vars(flow).items():
        if key.startswith("_") or key in ("grid_ij", "target_mm", "pose"):
            continue
        if isinstance(value, (int, float, str, bool, tuple, list, np.ndarray, np.generic)):
            out[key] = _plain(value)
    return out


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
