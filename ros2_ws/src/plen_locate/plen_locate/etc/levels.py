"""A raw frame's levels against its white image: the significant bit depth and the exposure check.

sensor_msgs/Image has no bit-depth field, and 10-, 12- and 14-bit cameras (or their 16-bit PNG
files) deliver their values in 16-bit containers. plen's rule: a live camera_node publishes
mono16 MSB-aligned (`plen_driver.camera.buffer_to_pixels` shifts the camera's bits to the top),
so a mono16 frame on a topic or in a recording is full-scale 16 bit and needs no side channel.
Where a uint16 frame may hold fewer significant bits (files of another tool, a set bit_depth
of 0 in the locator), `FrameLevels` infers them: the smallest of `STANDARD_BIT_DEPTHS` whose
full scale covers both the white image's brightest value and the frame's. A white far below its
full scale (a 12-bit white at a fifth of its range) would look like 10 bits; the frame's own
maximum only raises the inferred depth, and the exposure check below names the mismatch.

The exposure check compares the frame with its white in the same units: a frame whose brightest
pixel is below `DARK_FRACTION` of the white's bright level (a lens cap, a 12-bit frame with a
16-bit white), or above `BRIGHT_FACTOR` times it (a 16-bit frame with a 12-bit white, another
exposure), cannot be located against that white; the locator then reports a warning.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.detection import WHITE_REFERENCE_PERCENTILE

#: significant bit depths of monochrome machine-vision cameras (GenICam Mono8..Mono16)
STANDARD_BIT_DEPTHS = (8, 10, 12, 14, 16)
#: a frame whose brightest pixel is below this fraction of the white's bright level is "far darker"
DARK_FRACTION = 1.0 / 16.0
#: a frame whose brightest pixel exceeds this multiple of the white's bright level is "far brighter"
BRIGHT_FACTOR = 4.0
#: percentile of the white image that is its bright level (robust to hot pixels): the white correction's own
BRIGHT_PERCENTILE = WHITE_REFERENCE_PERCENTILE


def bits_covering(value: float) -> int:
    """The smallest of `STANDARD_BIT_DEPTHS` whose full scale ``2**bits - 1`` is at least ``value``."""
    for bits in STANDARD_BIT_DEPTHS:
        if value <= (1 << bits) - 1:
            return bits
    return STANDARD_BIT_DEPTHS[-1]


@dataclass(frozen=True)
class LevelCheck:
    """The outcome of `FrameLevels.check` for one frame.

    Attributes
    ----------
    bit_depth : int
        Significant bits to read the frame with (0: a float frame, already in [0, 1]).
    warning : str
        Short stable key of the problem ('frame_far_darker_than_white', 'frame_far_brighter_than_white'),
        empty when none.
    message : str
        One line saying what is wrong, with the numbers; empty when none.
    """

    bit_depth: int
    warning: str = ""
    message: str = ""


class FrameLevels:
    """Significant bit depth and exposure check of the frames located against one white image.

    Parameters
    ----------
    white : (H, W) array
        The white image in the frames' pixel values (any dtype; the average of several is float).
    bit_depth : int
        The configured significant bit depth (`EtcConfig.bit_depth`); 0: infer it for uint16 frames.
    """

    def __init__(self, white: np.ndarray, bit_depth: int = 0):
        white = np.asarray(white)
        self.configured_bit_depth = int(bit_depth)
        self.white_max = float(np.max(white)) if white.size else 0.0
        self.white_bright = float(np.percentile(white, BRIGHT_PERCENTILE)) if white.size else 0.0
        #: bits the white image's brightest value needs (the frames share its units)
        self.white_bit_depth = bits_covering(self.white_max)

    def bit_depth_of(self, frame: np.ndarray, frame_max: float) -> int:
        """The significant bits of ``frame`` (its dtype and brightest value ``frame_max``)."""
        if self.configured_bit_depth:
            return self.configured_bit_depth
        if frame.dtype == np.uint8:
            return 8
        if frame.dtype == np.uint16:
            return max(self.white_bit_depth, bits_covering(frame_max))
        return 0

    def check(self, frame: np.ndarray) -> LevelCheck:
        """The bit depth of ``frame`` ((H, W) raw pixels) and whether its level fits the white's."""
        frame_max = float(np.max(frame)) if frame.size else 0.0
        bits = self.bit_depth_of(frame, frame_max)
        if frame.dtype.kind == "f" or self.white_bright <= 0:
            return LevelCheck(bits)
        if frame_max < DARK_FRACTION * self.white_bright:
            return LevelCheck(bits, "frame_far_darker_than_white",
                              f"the frame's brightest pixel ({frame_max:.6g}) is below {DARK_FRACTION:.3g} of the "
                              f"white image's bright level ({self.white_bright:.6g}): a covered lens, or frame and "
                              "white in different bit depths (set bit_depth)")
        if frame_max > BRIGHT_FACTOR * self.white_bright:
            return LevelCheck(bits, "frame_far_brighter_than_white",
                              f"the frame's brightest pixel ({frame_max:.6g}) exceeds {BRIGHT_FACTOR:g} times the "
                              f"white image's bright level ({self.white_bright:.6g}): frame and white in different "
                              "bit depths or exposures (set bit_depth, or record a white of this set-up)")
        return LevelCheck(bits)
