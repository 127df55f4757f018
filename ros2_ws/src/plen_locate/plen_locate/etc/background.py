"""`GapBackground`: each frame's own uniform background, measured between the micro-images.

Light that the white lacks lies on every pixel of a frame; every raw-frame locator (through
`plen_locate.etc.frame_pass.FramePass`) removes it with the dark level before centroiding.
"""
from __future__ import annotations

import numpy as np

from plen_locate.etc.detection import WHITE_DARK_PERCENTILE, WHITE_REFERENCE_PERCENTILE
from plen_locate.etc.lenses import LensGraph

#: pixels sampled between the micro-images for each frame's own background (~0.1 ms a frame)
GAP_SAMPLES = 16384
#: fewer gap pixels than this: no background estimate (micro-images that touch leave no gaps)
MIN_GAP_SAMPLES = 256
#: the gap samples' mean is taken between these percentiles (stray particle light, hot pixels)
GAP_TRIM_PERCENTILES = (5.0, 95.0)
#: ... their spread (the frame's noise floor) between these
GAP_NOISE_PERCENTILES = (0.5, 99.5)
#: gap pixels lie this far beyond the aperture radius of every lens (its rim blurs by about a pixel)
GAP_MARGIN_PX = 1.5
#: ... and at most this fraction of the white's bright level above its dark level
GAP_WHITE_FRACTION = 0.02


def _trimmed_mean(values: np.ndarray, bounds: tuple[float, float] | None = None) -> float:
    """Mean of ``values`` between their `GAP_TRIM_PERCENTILES` (``bounds``, where the caller has them)."""
    low, high = np.percentile(values, GAP_TRIM_PERCENTILES) if bounds is None else bounds
    inside = values[(values >= low) & (values <= high)]
    return float(inside.mean()) if inside.size else float(np.median(values))


class GapBackground:
    """Each frame's own uniform background: its level between the micro-images above the white's there.

    Light that the white lacks (ambient or scattered light, another dark offset) lies on every
    pixel of a frame. The white correction divides it by the vignetted white, so that it becomes a
    ring rising towards each micro-image's rim, a different one per lens type, which the eq. (13)
    band-pass does not remove: it pulls the centroids outwards (dot targets at 3 % of the white
    level: B_0, B_1, B_2 1.0, 3.0, 1.5 % off). The gaps between the micro-images see none of the
    white's light and none of the particles': there the frame shows its dark level plus that
    background, the white its dark level alone. The difference of their trimmed means is removed
    with the dark level (`frame_kernel`'s ``dark_level``: no extra work per pixel).

    Parameters
    ----------
    white : (H, W) array
        The white image, in the frames' pixel values.
    gaps : (H, W) bool array
        Pixels no micro-image reaches.
    """

    def __init__(self, white: np.ndarray, gaps: np.ndarray):
        pixels = np.flatnonzero(np.asarray(gaps).reshape(-1))
        self.samples = pixels[np.linspace(0, pixels.size - 1, min(pixels.size, GAP_SAMPLES)).astype(np.int64)]
        values = np.asarray(white).reshape(-1)[self.samples].astype(np.float64)
        self.white_level = _trimmed_mean(values) if self.samples.size >= MIN_GAP_SAMPLES else 0.0
        self.last_noise = 0.0

    @classmethod
    def between_lenses(cls, white: np.ndarray, graph: LensGraph, aperture_radius_px: float) -> "GapBackground":
        """The estimate of a camera's frames: gaps beyond every aperture (by `GAP_MARGIN_PX`) and dark in the white.

        Parameters
        ----------
        white : (H, W) array
            The white image, [row=y, col=x], in the frames' pixel values.
        graph : LensGraph
            The micro-lenses on that sensor.
        aperture_radius_px : float
            The micro-images' radius (`MicroLensArray.radius_px`).
        """
        white = np.asarray(white)
        height, width = white.shape
        gaps = graph.pixel_owner(width, height, aperture_radius_px + GAP_MARGIN_PX) < 0
        signal = white - np.percentile(white, WHITE_DARK_PERCENTILE)
        gaps &= signal <= GAP_WHITE_FRACTION * np.percentile(signal, WHITE_REFERENCE_PERCENTILE)
        return cls(white, gaps)

    def __call__(self, frame: np.ndarray) -> float:
        """The frame's background above the white's dark level, in its pixel values (0: no gaps).

        Also sets ``last_noise``: the standard deviation of the frame's gap pixels (its pixel
        values; read noise, the background's shot noise and quantisation), 0 without gaps.
        """
        self.last_noise = 0.0
        if self.samples.size < MIN_GAP_SAMPLES:
            return 0.0
        values = np.asarray(frame).reshape(-1)[self.samples].astype(np.float64)
        # both pairs of percentiles from one partition of the samples (two calls took 0.3 ms more a frame)
        low, high, *trim = np.percentile(values, GAP_NOISE_PERCENTILES + GAP_TRIM_PERCENTILES)
        self.last_noise = float(np.std(values[(values >= low) & (values <= high)]))
        return _trimmed_mean(values, trim) - self.white_level
