"""Geometric model of a multi-focus plenoptic camera (Raytrix R5 style).

Two layers, both pure numpy:

* **Image space** (:class:`MicroLensArray`, :func:`project_to_lenses`, :func:`visible`):
  the hexagonal micro-lens array with three interlaced lens types and the
  projection of a *virtual* point (x_px, y_px, v) into the micro-images.
* **Metric model** (:class:`MetricModel`): the thesis's calibration model
  (eq. 19-23) mapping image space (x_px, y_px, v, lens type) to object space
  in millimetres, and its exact inverse.

Conventions
-----------
Image space
    ``x_px`` to the right along image columns, ``y_px`` down along rows, pixel
    centres at integer coordinates, origin at the centre of the first pixel
    (array element ``[0, 0]``; arrays are indexed ``[row=y, col=x]``).
    Virtual depth ``v`` is dimensionless: the micro-lens array is at v = 0,
    the sensor at v = 1, the total covering plane (TCP) at v = 2; a virtual
    point at depth v lies ``v * B_i`` behind the micro-lens plane.
Object space
    Millimetres in the camera optical frame (REP 103 ``plen_camera_optical``):
    origin at the centre of the (thin) main lens, ``z_mm`` forward along the
    optical axis (the object distance from the lens), ``x_mm`` to the right
    and ``y_mm`` down as seen in the image, i.e. ``x_mm`` grows with ``x_px``
    and ``y_mm`` with ``y_px``.  The optical axis pierces the sensor at its
    geometric centre ``((W - 1) / 2, (H - 1) / 2)`` px.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LensTable",
    "MetricModel",
    "MicroLensArray",
    "N_LENS_TYPES",
    "SAME_TYPE_NEIGHBOUR_OFFSETS",
    "main_lens_image_distance_mm",
    "project_to_lenses",
    "thin_lens_conjugate_mm",
    "visible",
]

N_LENS_TYPES = 3

# (di, dj) lattice steps that keep (i + 2 j) mod 3: the six same-type neighbours,
# in order of increasing angle for the ideal lattice a1 = (1, 0), a2 = (1/2, sqrt(3)/2).
SAME_TYPE_NEIGHBOUR_OFFSETS = np.array(
    [(2, -1), (1, 1), (-1, 2), (-2, 1), (-1, -1), (1, -2)], dtype=np.int64
)
SAME_TYPE_NEIGHBOUR_OFFSETS.flags.writeable = False

# 3 x 3 window of candidate lattice points around the rounded lattice coordinates.
# The Voronoi cell of a 60 degree lattice spans at most 2/3 of a step in each lattice
# coordinate, so the true nearest lens is always within one step of the rounded one.
_NEIGHBOUR_WINDOW = np.array([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)], dtype=np.int64)


def _frozen_vector(value, name: str, length: int) -> np.ndarray:
    array = np.array(value, dtype=np.float64).reshape(-1)
    if array.shape != (length,):
        raise ValueError(f"{name} must have {length} elements, got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    array.flags.writeable = False
    return array


def lens_type(i, j):
    """Lens type ``(i + 2 j) mod 3`` of lattice index (i, j); arrays broadcast (int8)."""
    types = np.mod(np.asarray(i, dtype=np.int64) + 2 * np.asarray(j, dtype=np.int64), N_LENS_TYPES)
    return types.astype(np.int8) if types.ndim else int(types)


@dataclass(frozen=True)
class LensTable:
    """All lenses of an array that lie on a sensor.

    Attributes
    ----------
    centres_px : (N, 2) float64
        Micro-image centres [x_px, y_px].
    ij : (N, 2) int64
        Lattice indices (i, j): centre = origin + i * a1 + j * a2.
    types : (N,) int8
        Lens type (i + 2 j) mod 3.

    Rows are sorted by j, then i.
    """

    centres_px: np.ndarray
    ij: np.ndarray
    types: np.ndarray

    def __len__(self) -> int:
        return int(self.types.shape[0])


@dataclass(frozen=True, eq=False)
class MicroLensArray:
    """Hexagonal micro-lens array with three interlaced lens types, in pixels.

    Parameters
    ----------
    origin_px : (2,) array_like
        [x, y] centre of a lens of type 0 (lattice index (0, 0)).
    a1_px, a2_px : (2,) array_like
        [x, y] nearest-neighbour lattice vectors, about 60 degrees apart
        (|a| ~ 23.26 px on the R5 f/2.4).
    radius_px : float
        Usable micro-image radius (px) around each centre.

    Notes
    -----
    Lens (i, j) has centre ``origin + i * a1 + j * a2`` and type ``(i + 2 j) mod 3``.
    The steps (1, 1), (2, -1), (1, -2) and their negatives keep the type, so lenses
    of one type form a hexagonal lattice of pitch sqrt(3) |a|.
    """

    origin_px: np.ndarray
    a1_px: np.ndarray
    a2_px: np.ndarray
    radius_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_px", _frozen_vector(self.origin_px, "origin_px", 2))
        object.__setattr__(self, "a1_px", _frozen_vector(self.a1_px, "a1_px", 2))
        object.__setattr__(self, "a2_px", _frozen_vector(self.a2_px, "a2_px", 2))
        radius = float(self.radius_px)
        if not np.isfinite(radius) or radius <= 0.0:
            raise ValueError(f"radius_px must be a positive finite number, got {self.radius_px!r}")
        object.__setattr__(self, "radius_px", radius)
        basis = self.basis
        area = abs(float(np.linalg.det(basis)))
        if area <= 1e-6 * float(np.sum(basis**2)):
            raise ValueError(f"a1_px {self.a1_px.tolist()} and a2_px {self.a2_px.tolist()} are parallel")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MicroLensArray):
            return NotImplemented
        return (
            np.array_equal(self.origin_px, other.origin_px)
            and np.array_equal(self.a1_px, other.a1_px)
            and np.array_equal(self.a2_px, other.a2_px)
            and self.radius_px == other.radius_px
        )

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def from_same_type_vectors(cls, origin_px, s1_px, s2_px, radius_px: float) -> "MicroLensArray":
        """Build the array from two measured same-type lattice vectors.

        The thesis reports, per camera, the vectors from a lens to two neighbouring
        lenses of the same type (e.g. (40.28, -0.003) and (20.14, 34.88) px), about
        60 degrees apart.  The nearest-neighbour vectors follow exactly:
        with s2 the clockwise-in-maths-orientation partner of s1 (cross(s1, s2) < 0),
        ``s1 = a1 + a2`` and ``s2 = 2 a1 - a2``, so a1 = (s1 + s2) / 3 and
        a2 = (2 s1 - s2) / 3.  Both given vectors are then same-type steps of the result.
        """
        s1 = np.asarray(s1_px, dtype=np.float64)
        s2 = np.asarray(s2_px, dtype=np.float64)
        if s1[0] * s2[1] - s1[1] * s2[0] > 0.0:
            s1, s2 = s2, s1
        return cls(origin_px, (s1 + s2) / 3.0, (2.0 * s1 - s2) / 3.0, radius_px)

    @property
    def basis(self) -> np.ndarray:
        """(2, 2) matrix with columns a1, a2: centre = origin + basis @ [i, j]."""
        return np.column_stack([self.a1_px, self.a2_px])

    @property
    def pitch_px(self) -> float:
        """Mean nearest-neighbour distance (px)."""
        return 0.5 * float(np.linalg.norm(self.a1_px) + np.linalg.norm(self.a2_px))

    lens_type = staticmethod(lens_type)

    def centre(self, i, j) -> np.ndarray:
        """Centre [x_px, y_px] of lens (i, j); integer arrays broadcast to (..., 2)."""
        i = np.asarray(i, dtype=np.float64)[..., None]
        j = np.asarray(j, dtype=np.float64)[..., None]
        return self.origin_px + i * self.a1_px + j * self.a2_px

    def lattice_coordinates(self, xy_px) -> np.ndarray:
        """Real-valued lattice coordinates (i, j) of points [x_px, y_px], shape (..., 2)."""
        xy = np.asarray(xy_px, dtype=np.float64)
        return np.linalg.solve(self.basis, (xy - self.origin_px)[..., None])[..., 0]

    def nearest_lens(self, xy_px) -> tuple[np.ndarray, np.ndarray]:
        """Lens whose centre is nearest to each point (exact Voronoi assignment).

        Parameters
        ----------
        xy_px : (M, 2) array_like
            Points [x_px, y_px].

        Returns
        -------
        ij : (M, 2) int64
            Lattice indices of the nearest lens.
        centres : (M, 2) float64
            Its centre [x_px, y_px].
        """
        xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
        rounded = np.rint(self.lattice_coordinates(xy)).astype(np.int64)
        candidates = rounded[:, None, :] + _NEIGHBOUR_WINDOW[None, :, :]  # (M, 9, 2)
        centres = self.centre(candidates[..., 0], candidates[..., 1])
        best = np.argmin(np.sum((centres - xy[:, None, :]) ** 2, axis=-1), axis=1)
        rows = np.arange(xy.shape[0])
        return candidates[rows, best], centres[rows, best]

    def lenses(self, width_px: int, height_px: int, margin_px: float = 0.0) -> LensTable:
        """All lenses whose centre lies on a width x height sensor, shrunk by a margin.

        The sensor covers [-0.5, width - 0.5] x [-0.5, height - 0.5] px (pixel
        centres at integers); a lens is kept when its centre satisfies
        ``-0.5 + margin <= x <= width - 0.5 - margin`` and likewise for y.
        Use ``margin_px=radius_px`` for lenses whose whole micro-image is on the sensor.
        """
        lo = -0.5 + float(margin_px)
        hi_x = width_px - 0.5 - float(margin_px)
        hi_y = height_px - 0.5 - float(margin_px)
        if hi_x < lo or hi_y < lo:
            return LensTable(np.empty((0, 2)), np.empty((0, 2), np.int64), np.empty(0, np.int8))
        corners = np.array([[lo, lo], [hi_x, lo], [lo, hi_y], [hi_x, hi_y]])
        lattice = self.lattice_coordinates(corners)
        i_lo, j_lo = np.floor(lattice.min(axis=0)).astype(np.int64) - 1
        i_hi, j_hi = np.ceil(lattice.max(axis=0)).astype(np.int64) + 1
        jj, ii = np.meshgrid(np.arange(j_lo, j_hi + 1), np.arange(i_lo, i_hi + 1), indexing="ij")
        ij = np.column_stack([ii.ravel(), jj.ravel()])
        centres = self.centre(ij[:, 0], ij[:, 1])
        inside = (
            (centres[:, 0] >= lo) & (centres[:, 0] <= hi_x) & (centres[:, 1] >= lo) & (centres[:, 1] <= hi_y)
        )
        ij = ij[inside]
        return LensTable(centres[inside], ij, lens_type(ij[:, 0], ij[:, 1]))

    @staticmethod
    def same_type_neighbour_offsets() -> np.ndarray:
        """(6, 2) int64 lattice steps (di, dj) to the six neighbours of the same type."""
        return SAME_TYPE_NEIGHBOUR_OFFSETS.copy()

    def same_type_vectors(self) -> np.ndarray:
        """The two shortest same-type lattice vectors, rows [x_px, y_px], shape (2, 2).

        Candidates are a1 + a2, 2 a1 - a2 and a1 - 2 a2 (any two of them span the
        same-type lattice); the two shortest are returned, each signed so that it
        points to x > 0 (or straight down, y > 0, when x == 0), shorter first.
        Length sqrt(3) |a| (~40.28 px on the R5 f/2.4).
        """
        a1, a2 = self.a1_px, self.a2_px
        candidates = np.array([a1 + a2, 2.0 * a1 - a2, a1 - 2.0 * a2])
        flip = (candidates[:, 0] < 0.0) | ((candidates[:, 0] == 0.0) & (candidates[:, 1] < 0.0))
        candidates[flip] *= -1.0
        order = np.argsort(np.linalg.norm(candidates, axis=1), kind="stable")
        return candidates[order[:2]]


def project_to_lenses(p_xy_px, v, centres_px) -> np.ndarray:
    """Image of virtual points in each micro-lens: ``x = c + (p - c) / v``.

    Parameters
    ----------
    p_xy_px : (..., 2) array_like
        Virtual points [x_px, y_px] (lateral position on the sensor grid).
    v : (...) array_like
        Their virtual depths (broadcast against ``p_xy_px[..., 0]``).  v = 0 gives inf.
    centres_px : (M, 2) array_like
        Micro-image centres [x_px, y_px].

    Returns
    -------
    (..., M, 2) float64
        Image position [x_px, y_px] of every point in every lens (whether or not
        it falls inside that lens's micro-image; see :func:`visible`).
    """
    p = np.asarray(p_xy_px, dtype=np.float64)[..., None, :]
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    depth = np.asarray(v, dtype=np.float64)[..., None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return c + (p - c) / depth


def visible(x_px, centres_px, radius_px: float) -> np.ndarray:
    """Mask of projected images that fall inside their lens's micro-image.

    Parameters
    ----------
    x_px : (..., M, 2) array_like
        Output of :func:`project_to_lenses`.
    centres_px : (M, 2) array_like
        The same lens centres.
    radius_px : float
        Usable micro-image radius; an image exactly on the rim counts as visible.

    Returns
    -------
    (..., M) bool
    """
    offset = np.asarray(x_px, dtype=np.float64) - np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        return np.sum(offset * offset, axis=-1) <= float(radius_px) ** 2


def main_lens_image_distance_mm(focal_length_mm, focus_distance_mm, magnifying_conjugate: bool = False):
    """Main-lens-to-TCP distance B_L from the focus distance T_L (thesis eq. 19).

    ``B_L = T_L / 2 * (1 -/+ sqrt(1 - 4 f / T_L))``: the two thin-lens conjugates
    whose image and object distances sum to T_L.  The thesis's eq. 19 takes the
    minus sign (B_L < T_L / 2, the main lens reduces: macro set-ups);
    ``magnifying_conjugate=True`` takes the plus sign (B_L > T_L / 2, lateral
    magnification above 1, as the 6 x 6 x 2 mm micro set-up of thesis ch. 6 needs).

    Raises
    ------
    ValueError
        If T_L < 4 f (no real conjugate pair).
    """
    f = np.asarray(focal_length_mm, dtype=np.float64)
    t = np.asarray(focus_distance_mm, dtype=np.float64)
    discriminant = 1.0 - 4.0 * f / t
    if np.any(discriminant < 0.0) or np.any(t <= 0.0):
        raise ValueError(
            f"focus distance T_L = {focus_distance_mm} mm must be at least 4 f = {4.0 * f} mm"
        )
    sign = 1.0 if magnifying_conjugate else -1.0
    result = 0.5 * t * (1.0 + sign * np.sqrt(discriminant))
    return float(result) if result.ndim == 0 else result


def thin_lens_conjugate_mm(distance_mm, focal_length_mm):
    """Thin-lens conjugate distance ``d f / (d - f)`` (eq. 1 / 23a), both sides alike."""
    d = np.asarray(distance_mm, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return d * focal_length_mm / (d - focal_length_mm)


@dataclass(frozen=True, eq=False)
class MetricModel:
    """Thesis calibration model (eq. 19-23) between image space and object space.

    Parameters
    ----------
    focal_length_mm : float
        Main lens focal length f_L.
    focus_distance_mm : float
        T_L: distance from the TCP (v = 2) to its object-side conjugate.
    mla_sensor_distance_mm : (3,) array_like
        [B0, B1, B2] micro-lens-to-sensor distance per lens type.  Thesis tables
        list B1, B2, B3 = far-, mid-, near-field lenses (Appendix D); they map to
        our types 0, 1, 2 in that order.
    x0_mm, y0_mm : float
        Distortion centre, sensor-side mm relative to the sensor centre.
    k1, k2 : float
        Radial (Brown) distortion coefficients, 1/mm^2 and 1/mm^4.
    d1, d2 : float
        Petzval field-curvature coefficients, 1/mm and 1/mm^3.
    dD : float
        Depth dependence of the field curvature, 1/mm.
    pixel_size_mm : float
    sensor_width_px, sensor_height_px : int
    magnifying_conjugate : bool, default False
        Which root of eq. 19 gives B_L (see :func:`main_lens_image_distance_mm`).
        Not one of the thesis's parameters: it is False for the thesis's macro
        set-ups and True where the main lens magnifies (micro set-up).

    Notes
    -----
    Image to object, per point with lens type i (thesis eq. 20-23, 22c in the
    appendix-code form):

    * x' = (x_px - (W - 1) / 2) s_p, y' = (y_px - (H - 1) / 2) s_p, z' = B_L + (v - 2) B_i
    * r = |(x' - x0, y' - y0)|
    * x'' = x' (1 + k1 r^2 + k2 r^4), y'' likewise
    * z'' = z' + (1 + dD z') (d1 r^2 + d2 r^4)
    * z_mm = z'' f / (z'' - f), x_mm = x'' z_mm / z'', y_mm = y'' z_mm / z''

    Two deliberate differences from the thesis's text, both documented in the
    README: the principal point is the geometric sensor centre (W - 1) / 2 in
    0-based pixels (the thesis's Matlab uses R_x / 2 on 1-based pixels, half a
    pixel off), and x_mm, y_mm carry no minus sign (eq. 23b, c have one): our
    object frame is the thesis's rotated 180 degrees about the optical axis, so
    that it is the REP 103 optical frame of the image as read out.
    """

    focal_length_mm: float
    focus_distance_mm: float
    mla_sensor_distance_mm: np.ndarray
    x0_mm: float
    y0_mm: float
    k1: float
    k2: float
    d1: float
    d2: float
    dD: float
    pixel_size_mm: float
    sensor_width_px: int
    sensor_height_px: int
    magnifying_conjugate: bool = False

    _FLOAT_FIELDS = ("focal_length_mm", "focus_distance_mm", "x0_mm", "y0_mm", "k1", "k2", "d1", "d2", "dD",
                     "pixel_size_mm")

    def __post_init__(self) -> None:
        for name in self._FLOAT_FIELDS:
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        distances = _frozen_vector(self.mla_sensor_distance_mm, "mla_sensor_distance_mm", N_LENS_TYPES)
        object.__setattr__(self, "mla_sensor_distance_mm", distances)
        for name in ("sensor_width_px", "sensor_height_px"):
            value = getattr(self, name)
            if int(value) != value or int(value) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, "magnifying_conjugate", bool(self.magnifying_conjugate))
        if self.focal_length_mm <= 0.0:
            raise ValueError(f"focal_length_mm must be positive, got {self.focal_length_mm}")
        if self.pixel_size_mm <= 0.0:
            raise ValueError(f"pixel_size_mm must be positive, got {self.pixel_size_mm}")
        if np.any(distances <= 0.0):
            raise ValueError(f"mla_sensor_distance_mm must be positive, got {distances.tolist()}")
        b_l = main_lens_image_distance_mm(self.focal_length_mm, self.focus_distance_mm, self.magnifying_conjugate)
        if np.any(b_l - 2.0 * distances <= 0.0):
            raise ValueError(
                f"micro-lens array would lie behind the main lens: B_L = {b_l:.6g} mm <= 2 B_i "
                f"= {(2.0 * distances).tolist()} mm"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MetricModel):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, name), getattr(other, name))
            for name in self.__dataclass_fields__
        )

    __hash__ = None  # type: ignore[assignment]

    # ---- derived optics -------------------------------------------------------------------
    @property
    def main_lens_image_distance_mm(self) -> float:
        """B_L: main lens to the total covering plane (v = 2), eq. 19."""
        return main_lens_image_distance_mm(self.focal_length_mm, self.focus_distance_mm, self.magnifying_conjugate)

    @property
    def tcp_object_distance_mm(self) -> float:
        """Object distance of the TCP's conjugate, T_L - B_L: the far end (v = 2) of the volume."""
        return self.focus_distance_mm - self.main_lens_image_distance_mm

    @property
    def principal_point_px(self) -> np.ndarray:
        """[x_px, y_px] where the optical axis meets the sensor (its geometric centre)."""
        return np.array([(self.sensor_width_px - 1) / 2.0, (self.sensor_height_px - 1) / 2.0])

    def mla_sensor_distance_for(self, lens_type) -> np.ndarray:
        """B_i (mm) for lens types (int array in {0, 1, 2})."""
        types = np.asarray(lens_type)
        if not np.issubdtype(types.dtype, np.integer) or np.any((types < 0) | (types >= N_LENS_TYPES)):
            raise ValueError(f"lens_type must be integers in 0..{N_LENS_TYPES - 1}, got {lens_type!r}")
        return self.mla_sensor_distance_mm[types]

    def image_distance_mm(self, v, lens_type) -> np.ndarray:
        """z' = B_L + (v - 2) B_i: main lens to the virtual point (mm), eq. 20c."""
        return self.main_lens_image_distance_mm + (np.asarray(v, dtype=np.float64) - 2.0) * (
            self.mla_sensor_distance_for(lens_type)
        )

    def virtual_depth(self, image_distance_mm, lens_type) -> np.ndarray:
        """Inverse of :meth:`image_distance_mm`: v = 2 + (z' - B_L) / B_i."""
        return 2.0 + (np.asarray(image_distance_mm, dtype=np.float64) - self.main_lens_image_distance_mm) / (
            self.mla_sensor_distance_for(lens_type)
        )

    def _radial_terms(self, x_mm, y_mm):
        r2 = (x_mm - self.x0_mm) ** 2 + (y_mm - self.y0_mm) ** 2
        scale = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        curvature = self.d1 * r2 + self.d2 * r2 * r2
        return r2, scale, curvature

    # ---- mappings -------------------------------------------------------------------------
    def image_to_object(self, x_px, y_px, v, lens_type):
        """Map image points to object space (thesis eq. 20-23).

        Parameters
        ----------
        x_px, y_px : array_like
            Virtual point position on the sensor grid (px, conventions in the module doc).
        v : array_like
            Virtual depth as measured with lenses of ``lens_type``.
        lens_type : array_like of int
            Lens type 0, 1 or 2 (selects B_i).  All four broadcast.

        Returns
        -------
        x_mm, y_mm, z_mm : ndarray
            Object point in the camera optical frame (origin at the main lens,
            z forward, x right, y down), mm.
        """
        x_px, y_px, v, types = np.broadcast_arrays(
            np.asarray(x_px, dtype=np.float64), np.asarray(y_px, dtype=np.float64),
            np.asarray(v, dtype=np.float64), np.asarray(lens_type),
        )
        cx, cy = self.principal_point_px
        x1 = (x_px - cx) * self.pixel_size_mm
        y1 = (y_px - cy) * self.pixel_size_mm
        z1 = self.image_distance_mm(v, types)
        _, scale, curvature = self._radial_terms(x1, y1)
        x2 = x1 * scale
        y2 = y1 * scale
        z2 = z1 + (1.0 + self.dD * z1) * curvature
        z_mm = thin_lens_conjugate_mm(z2, self.focal_length_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            magnification = z_mm / z2
        return x2 * magnification, y2 * magnification, z_mm

    def object_to_image(self, x_mm, y_mm, z_mm, lens_type, *, tol_mm: float = 1e-13, max_iter: int = 50):
        """Exact inverse of :meth:`image_to_object`.

        The lateral distortion x'' = x' (1 + k1 r^2 + k2 r^4), with r measured from
        (x0, y0), is inverted by vectorised Newton iteration until every point moves
        less than ``tol_mm`` (sensor-side mm; 1e-13 mm is ~2e-11 px); depth then
        follows in closed form, z' = (z'' - D) / (1 + dD D) with D = d1 r^2 + d2 r^4.

        Parameters
        ----------
        x_mm, y_mm, z_mm : array_like
            Object point, camera optical frame (mm).  z_mm must differ from f.
        lens_type : array_like of int
            Lens type whose virtual depth is wanted.  All four broadcast.

        Returns
        -------
        x_px, y_px, v : ndarray

        Raises
        ------
        ArithmeticError
            If the distortion inversion does not converge (distortion so strong
            that the model folds over; never for the thesis's calibrations).
        """
        x_mm, y_mm, z_mm, types = np.broadcast_arrays(
            np.asarray(x_mm, dtype=np.float64), np.asarray(y_mm, dtype=np.float64),
            np.asarray(z_mm, dtype=np.float64), np.asarray(lens_type),
        )
        z2 = thin_lens_conjugate_mm(z_mm, self.focal_length_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = z2 / z_mm
        x2 = x_mm * ratio
        y2 = y_mm * ratio
        x1, y1 = self._undistort_lateral(x2, y2, tol_mm, max_iter)
        _, _, curvature = self._radial_terms(x1, y1)
        z1 = (z2 - curvature) / (1.0 + self.dD * curvature)
        cx, cy = self.principal_point_px
        return x1 / self.pixel_size_mm + cx, y1 / self.pixel_size_mm + cy, self.virtual_depth(z1, types)

    def _undistort_lateral(self, x2, y2, tol_mm: float, max_iter: int):
        shape = np.shape(x2)
        x2 = np.asarray(x2, dtype=np.float64).reshape(-1)
        y2 = np.asarray(y2, dtype=np.float64).reshape(-1)
        x1, y1 = x2.copy(), y2.copy()
        if self.k1 == 0.0 and self.k2 == 0.0:
            return x1.reshape(shape), y1.reshape(shape)
        active = np.isfinite(x1) & np.isfinite(y1)
        for _ in range(max_iter):
            if not np.any(active):
                return x1.reshape(shape), y1.reshape(shape)
            xa, ya = x1[active], y1[active]
            dx, dy = xa - self.x0_mm, ya - self.y0_mm
            r2, scale, _ = self._radial_terms(xa, ya)
            slope = 2.0 * self.k1 + 4.0 * self.k2 * r2  # d(scale)/dr * 1/r
            fx = xa * scale - x2[active]
            fy = ya * scale - y2[active]
            jxx = scale + xa * slope * dx
            jxy = xa * slope * dy
            jyx = ya * slope * dx
            jyy = scale + ya * slope * dy
            det = jxx * jyy - jxy * jyx
            step_x = (jyy * fx - jxy * fy) / det
            step_y = (jxx * fy - jyx * fx) / det
            x1[active] = xa - step_x
            y1[active] = ya - step_y
            still = np.abs(step_x) + np.abs(step_y) > tol_mm * (1.0 + np.abs(xa) + np.abs(ya))
            if not np.all(np.isfinite(step_x) & np.isfinite(step_y)):
                break
            active[np.flatnonzero(active)[~still]] = False
        if np.any(active):
            raise ArithmeticError(
                f"lateral distortion inversion did not converge for {int(np.count_nonzero(active))} point(s) "
                f"(k1={self.k1}, k2={self.k2}); the distortion folds over in this region"
            )
        return x1.reshape(shape), y1.reshape(shape)
