"""Seeded white images of cameras unlike the presets: a view of the camera family (`synth.family`).

`white_case` is one camera of the family (lattice shifted anywhere, so the outer micro-images are
cut by the sensor edge, rotated within +-0.5 degrees, per-type vignetting of several shapes, cos^4
on or off, different dark offsets, 8 or 16 bit, 1-3 whites to average) with its whites and the
true lattice, for the cases `calibrate_mla` must handle (issue #14.2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_driver.synth.family import DrawnCamera, draw_camera
from plen_locate.camera import MicroLensArray

__all__ = ["WhiteCase", "white_case"]


@dataclass(frozen=True)
class WhiteCase:
    """White images of one drawn camera and the lattice that made them.

    Attributes
    ----------
    whites : list of (H, W) uint8 or uint16 arrays
    camera : DrawnCamera
        The camera of the family (its truth, `describe()`).
    """

    whites: list
    camera: DrawnCamera

    @property
    def microlens(self) -> MicroLensArray:
        """The true lattice."""
        return self.camera.microlens


def white_case(seed: int, preset: str = "macro_f2.4", size_px: tuple[int, int] | None = None,
               **overrides) -> WhiteCase:
    """The whites of camera ``seed`` of the family.

    Parameters
    ----------
    seed : int
    preset : str
        The preset the family is drawn around.
    size_px : (width, height), optional
        A sensor size instead of the drawn one (small sensors for quick tests).
    **overrides
        Drawn parameters to replace (`draw_camera`), e.g. ``lens_vignetting=(0.01, 0.01, 0.01)``.
    """
    if size_px is not None:
        overrides["size_px"] = tuple(size_px)
    camera = draw_camera(seed, preset, **overrides)
    return WhiteCase(camera.render_white(np.random.default_rng([int(seed), 1])), camera)
