"""The refocus locator (thesis 3.2) and plen's own depth maps from raw frames: numpy/opencv, no rclpy.

`RefocusLocator(calibration, RefocusConfig())` turns a total-focus image and one virtual-depth
map per lens type (RxLive exports, `rxlive_io`) into the particle table of
`plen_locate.particles`; `RawDepthEstimator` makes such inputs from a raw frame by
cross-correlating micro-images (`raw_depth`).
"""
from plen_locate.refocus.config import CorrelationEtcConfig, RawDepthConfig, RefocusConfig
from plen_locate.refocus.locator import RefocusInputError, RefocusLocator

__all__ = ["CorrelationEtcConfig", "RawDepthConfig", "RefocusConfig", "RefocusInputError", "RefocusLocator"]
