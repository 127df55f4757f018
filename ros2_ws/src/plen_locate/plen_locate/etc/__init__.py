"""The ETC particle locator (thesis 3.3 and 3.5): numpy/scipy/opencv, no rclpy.

`EtcLocator(calibration, white, EtcConfig())` is built once; ``locate(frame)`` returns the
particle table of `plen_locate.particles`.
"""
from plen_locate.etc.config import BestEstimate, BorderMode, EtcConfig, TypeFit
from plen_locate.etc.locator import STAGES, EtcLocator, ParticleImages, TypeEstimates

__all__ = ["STAGES", "BestEstimate", "BorderMode", "EtcConfig", "EtcLocator", "ParticleImages", "TypeEstimates",
           "TypeFit"]
