"""Is the input what it claims? A white that lights the micro-images, a particle frame that is mostly dark.

The ETC locator finds bright spots and links those that line up across micro-images; fed with
input of the wrong kind it still finds spots and chance alignments among them, which look like
particles (#19.2: a frame of uniform noise gave 1082 "particles", a particle frame given as the
white 811). These checks refuse such input by name before it gets there:

- `check_white`: a white image lights every micro-image, so a large share of its pixels lies
  near its bright level (synthetic R5: 80 %); a particle frame has 1-4 % there. A white with most
  pixels at its maximum is saturated (its vignetting, which the correction divides out, is lost).
- `check_white_lattice`: a white is bright at the calibration's lens centres and dark between the
  micro-images; noise, a grey, or a white of another lattice is not.
- `FrameBackground`: a particle frame is dark background with particle images; over the
  micro-image pixels its median stays near the dark level (synthetic R5, 25-500 particles per
  512 x 512 px, i.e. up to 8000 on the full sensor: 3-7 % of the white's bright level). A frame
  of noise, a white, or a frame under strong stray light has its median at 50-90 %; it is refused
  (`FrameRefused`) when the median exceeds `MAX_BACKGROUND_FRACTION`.
- `check_peak_density`: fainter noise passes the median test but puts peaks everywhere (35-50 per
  micro-image against at most 14 at 16000 particles per frame); refused after the frame pass,
  before the 3D stages, which are what noise made expensive.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from plen_locate.etc.detection import WHITE_DARK_PERCENTILE, WHITE_REFERENCE_PERCENTILE

if TYPE_CHECKING:
    from plen_locate.calibration import Calibration

#: a white needs at least this share of its pixels at half its bright level or more
MIN_WHITE_LIT_FRACTION = 0.2
#: a white with this share of its pixels at its maximum value (or more) is saturated
MAX_WHITE_SATURATED_FRACTION = 0.25
#: a white's median at the lens centres must exceed its median between the micro-images by this
#: fraction of its range (synthetic R5: 0.96; uniform noise: 0)
MIN_WHITE_LATTICE_CONTRAST = 0.3
#: a frame whose median over the micro-image pixels exceeds this fraction of the white's bright
#: level (both above the dark level) is not a particle frame
MAX_BACKGROUND_FRACTION = 0.25
#: peaks per micro-image above which a frame is noise, not particle images (synthetic R5: 7 at 4000
#: particles per frame, 14 at 16000; uniform noise of 15-100 % of the white level: 35-47)
MAX_PEAKS_PER_LENS = 25.0
#: pixels sampled for the frame's median (a fixed spread over the micro-images: ~0.1 ms)
BACKGROUND_SAMPLES = 16384
#: percentiles of the white image that give its dark and bright levels: the white correction's own
DARK_PERCENTILE, BRIGHT_PERCENTILE = WHITE_DARK_PERCENTILE, WHITE_REFERENCE_PERCENTILE


class FrameRefused(ValueError):
    """A frame that cannot be a particle frame for this white; ``kind`` is a short stable key."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def check_calibration_white(calibration: Calibration, white: np.ndarray) -> np.ndarray:
    """The white as an array, after checking that a raw-frame locator can use it with ``calibration``.

    Raise ValueError, saying what is wrong, where the calibration has no micro-lens section or the
    white is not the size (px) of the calibration's sensor.
    """
    if calibration.microlens is None:
        raise ValueError("the calibration has no microlens section: run calibrate_mla first")
    width_px, height_px = int(calibration.sensor.width_px), int(calibration.sensor.height_px)
    white = np.asarray(white)
    if white.shape != (height_px, width_px):
        raise ValueError(f"white image is {white.shape[1]}x{white.shape[0]} px, the calibration's sensor "
                         f"{width_px}x{height_px} px")
    return white


def check_white(white: np.ndarray) -> None:
    """Raise ValueError, saying why, for a white image that is saturated or lights too few pixels.

    Parameters
    ----------
    white : (H, W) array
        The white image (any dtype), [row=y, col=x].
    """
    from plen_locate.etc.levels import bits_covering

    white = np.asarray(white, dtype=np.float64)
    top = float(white.max()) if white.size else 0.0
    at_top = float(np.mean(white >= top)) if white.size else 0.0
    # saturated: many pixels at the top, and the top at a sensor's full scale (255, 1023, 4095, ...)
    full_scale = float((1 << bits_covering(top)) - 1)
    if top >= 0.98 * full_scale and at_top >= MAX_WHITE_SATURATED_FRACTION:
        raise ValueError(f"the white image is saturated: {100 * at_top:.0f} % of its pixels are at its maximum "
                         f"{top:.6g} (expose it shorter: the micro-images' vignetting must be visible)")
    dark, bright = np.percentile(white, [DARK_PERCENTILE, BRIGHT_PERCENTILE])
    if bright <= dark:
        raise ValueError("the white image is black (its bright level does not exceed its dark level)")
    lit = float(np.mean(white - dark >= 0.5 * (bright - dark)))
    if lit < MIN_WHITE_LIT_FRACTION:
        raise ValueError(f"the white image does not look like a white: only {100 * lit:.1f} % of its pixels reach "
                         f"half its bright level (a white lights every micro-image: at least "
                         f"{100 * MIN_WHITE_LIT_FRACTION:.0f} %); is it a particle frame?")


def check_white_lattice(white: np.ndarray, lens_centres: np.ndarray, gaps: np.ndarray) -> None:
    """Raise ValueError when the white shows no micro-images where the calibration puts them.

    A white is bright at the lens centres and dark in the gaps between micro-images; uniform
    noise, a uniform grey or a white of another set-up (or the wrong calibration) is not. The
    median at the centres must exceed the median in the gaps by `MIN_WHITE_LATTICE_CONTRAST` of
    the white's range.

    Parameters
    ----------
    white : (H, W) array
    lens_centres, gaps : (H, W) bool arrays
        Pixels near the calibration's lens centres, and pixels outside every usable micro-image.
    """
    white = np.asarray(white, dtype=np.float64)
    if not lens_centres.any() or not gaps.any():
        return
    dark, bright = np.percentile(white, [DARK_PERCENTILE, BRIGHT_PERCENTILE])
    centre, gap = float(np.median(white[lens_centres])), float(np.median(white[gaps]))
    if centre - gap < MIN_WHITE_LATTICE_CONTRAST * (bright - dark):
        raise ValueError(f"the white image shows no micro-images where the calibration puts them (median "
                         f"{centre:.4g} at the lens centres, {gap:.4g} between the micro-images, range {dark:.4g}.."
                         f"{bright:.4g}): noise, not a white of this set-up, or the wrong calibration")


def check_peak_density(n_peaks: int, n_lenses: int) -> None:
    """Raise `FrameRefused` when the frame pass found peaks everywhere (`MAX_PEAKS_PER_LENS`): noise.

    Parameters
    ----------
    n_peaks : int
        Peaks inside usable micro-images (`EtcLocator.last_counts['peaks']`).
    n_lenses : int
        Lenses on the sensor.
    """
    per_lens = n_peaks / max(int(n_lenses), 1)
    if per_lens > MAX_PEAKS_PER_LENS:
        raise FrameRefused("not_a_particle_frame",
                           f"not a particle frame: {per_lens:.0f} peaks per micro-image (particle frames have a few, "
                           f"at most {MAX_PEAKS_PER_LENS:g} here; a frame of noise has 35-50)")


class FrameBackground:
    """The background test of frames against one white (see the module docstring).

    Parameters
    ----------
    white : (H, W) array
        The white image, in the frames' pixel values.
    usable : (H, W) bool array
        Pixels inside a usable micro-image.
    """

    def __init__(self, white: np.ndarray, usable: np.ndarray):
        white = np.asarray(white, dtype=np.float64)
        self.dark, self.bright = (float(v) for v in np.percentile(white, [DARK_PERCENTILE, BRIGHT_PERCENTILE]))
        pixels = np.flatnonzero(np.asarray(usable).reshape(-1))
        step = max(1, pixels.size // BACKGROUND_SAMPLES)
        self.samples = pixels[::step]

    def background_fraction(self, frame: np.ndarray) -> float:
        """Median of the sampled micro-image pixels above the dark level, as a fraction of the white's."""
        if self.samples.size == 0 or self.bright <= self.dark:
            return 0.0
        values = np.asarray(frame).reshape(-1)[self.samples].astype(np.float64)
        return (float(np.median(values)) - self.dark) / (self.bright - self.dark)

    def check(self, frame: np.ndarray) -> None:
        """Raise `FrameRefused` for a frame whose background is far too bright to be a particle frame."""
        fraction = self.background_fraction(frame)
        if fraction > MAX_BACKGROUND_FRACTION:
            raise FrameRefused("not_a_particle_frame",
                               f"not a particle frame: the median of its micro-image pixels is {100 * fraction:.0f} % "
                               f"of the white's bright level (a particle frame is mostly dark background, at most "
                               f"{100 * MAX_BACKGROUND_FRACTION:.0f} %): noise, a white, or strong stray light")
