"""Particle clouds as the node tests read them back: stamps, fields, positions in mm."""
from __future__ import annotations

import numpy as np

#: the fields every particle cloud carries (docs/interfaces.md)
PARTICLE_CLOUD_FIELDS = {"x", "y", "z", "intensity", "residual_px", "virtual_depth", "lens_type", "n_views"}


def stamps_ns(messages) -> list[int]:
    """The header stamps of ``messages`` in integer nanoseconds."""
    from plen_locate.common.stamps import stamp_to_ns

    return [stamp_to_ns(m.header.stamp) for m in messages]


def cloud_points_mm(cloud) -> tuple[np.ndarray, np.ndarray]:
    """The points of a particle cloud (structured array) and their positions [x, y, z] in mm (float64)."""
    from plen_locate.common.clouds import cloud_to_array

    points = cloud_to_array(cloud)
    return points, np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64) * 1000.0
