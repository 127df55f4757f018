"""Reading and writing RxLive-style export sets: a total-focus image and three depth maps.

One set per frame, four files sharing a name (thesis 3.2 and Appendix B)::

    <name>_Focus_Depth.<ext>   total-focus image: one channel, 8 or 16 bit (3- or 4-channel
                               colour exports are converted to grey, ITU-R 601 luma)
    <name>_Depth_Far.<ext>     virtual depth of the far-field lenses   (lens type 0 by default)
    <name>_Depth_Mid.<ext>     virtual depth of the mid-field lenses   (lens type 1)
    <name>_Depth_Near.<ext>    virtual depth of the near-field lenses  (lens type 2)

with ``<ext>`` one of png, tif, tiff.

What is assumed about the depth files (the thesis's code reinterprets the stored bits as
``single``; RxLive's documentation is not public, so each point is a parameter or checked):

* Value: the **virtual depth** v of that lens type (dimensionless, v = 1 at the sensor; the
  thesis converts it with its B_i by eq. 20c), float32; 0 means "no depth" (RxLive blacks out
  pixels it could not correlate). Non-finite and negative values are not depths either; the
  locator counts them.
* Storage: 4 x 8-bit channels per pixel carrying the 4 bytes of the float32, channel order
  R, G, B, A as written in the file. ``byte_order='little'`` (default) means R holds the least
  significant byte, i.e. the RGBA bytes are the float's in-memory bytes on a little-endian
  machine; ``'big'`` means R holds the most significant byte. A one-channel float32 TIFF is
  read as it is.
* Lens types: ``lens_types`` gives the type of the Far, Mid and Near map (default (0, 1, 2)).
* Size: every depth map must have the total-focus image's size (Appendix B: "must be same
  size as full focus image"); a mismatch is an error naming both files.

OpenCV stores colour channels as B, G, R, A; the conversion to and from R, G, B, A happens
here, so files are byte-exact with what other tools write and read.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from plen_locate.camera import N_LENS_TYPES
from plen_locate.refocus.config import DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR, check_lens_type_mapping

__all__ = [
    "BYTE_ORDERS",
    "DEPTH_SUFFIXES",
    "FOCUS_SUFFIX",
    "RxLiveFormatError",
    "RxLiveSet",
    "decode_depth",
    "encode_depth",
    "find_rxlive_sets",
    "read_depth_file",
    "read_focus_file",
    "read_rxlive_set",
    "rxlive_paths",
    "write_rxlive_set",
]

FOCUS_SUFFIX = "_Focus_Depth"
#: suffixes of the depth maps in the order Far, Mid, Near
DEPTH_SUFFIXES = ("_Depth_Far", "_Depth_Mid", "_Depth_Near")
EXTENSIONS = (".png", ".tif", ".tiff")
BYTE_ORDERS = ("little", "big")


class RxLiveFormatError(ValueError):
    """An export file or set that cannot be used; the message names the file.

    ``kind`` is a short stable key for counters: 'missing', 'unreadable', 'format', 'size'.
    """

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class RxLiveSet:
    """One frame's exports.

    Attributes
    ----------
    name : str
        The common file-name prefix.
    focus : (H, W) uint8 or uint16
        Total-focus image [row, col].
    depth_maps : (3, H, W) float32
        Virtual depth per lens type (index = lens type, not Far/Mid/Near order); 0 = none.
    paths : dict
        'focus' and lens type (int) -> the file read.
    """

    name: str
    focus: np.ndarray
    depth_maps: np.ndarray
    paths: dict


def _float_dtype(byte_order: str) -> np.dtype:
    if byte_order not in BYTE_ORDERS:
        raise ValueError(f"byte_order must be one of {BYTE_ORDERS}, got {byte_order!r}")
    return np.dtype("<f4" if byte_order == "little" else ">f4")


def decode_depth(rgba: np.ndarray, byte_order: str = "little") -> np.ndarray:
    """Float32 depth from (H, W, 4) uint8 pixels in R, G, B, A order carrying its bytes.

    Returns (H, W) float32 in native byte order.
    """
    rgba = np.asarray(rgba)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 4) uint8 pixels, got shape {rgba.shape} {rgba.dtype}")
    stored = np.ascontiguousarray(rgba).view(_float_dtype(byte_order))[..., 0]
    return stored.astype(np.float32)


def encode_depth(depth: np.ndarray, byte_order: str = "little") -> np.ndarray:
    """(H, W, 4) uint8 R, G, B, A pixels carrying the bytes of a (H, W) float32 depth map."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"expected a (H, W) depth map, got shape {depth.shape}")
    stored = np.ascontiguousarray(depth.astype(_float_dtype(byte_order)))
    return stored.view(np.uint8).reshape(depth.shape[0], depth.shape[1], 4)


def _imread(path: Path) -> np.ndarray:
    if not path.is_file():
        raise RxLiveFormatError("missing", f"{path}: no such file")
    if path.stat().st_size == 0:
        raise RxLiveFormatError("unreadable", f"{path}: empty file")
    pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise RxLiveFormatError("unreadable", f"{path}: not a readable PNG/TIFF image (truncated or corrupt)")
    return pixels


def read_focus_file(path: str | os.PathLike) -> np.ndarray:
    """A total-focus image as (H, W) uint8/uint16 (colour exports converted to grey)."""
    path = Path(path)
    pixels = _imread(path)
    if pixels.dtype not in (np.uint8, np.uint16):
        raise RxLiveFormatError("format", f"{path}: expected 8 or 16 bit pixels, got {pixels.dtype}")
    if pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if pixels.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        pixels = cv2.cvtColor(pixels, code)
    if pixels.ndim != 2:
        raise RxLiveFormatError("format", f"{path}: expected 1, 3 or 4 channels, got shape {pixels.shape}")
    return pixels


def read_depth_file(path: str | os.PathLike, byte_order: str = "little") -> np.ndarray:
    """A depth map as (H, W) float32: 4 x 8-bit RGBA carrying float32 bytes, or float32 TIFF."""
    path = Path(path)
    pixels = _imread(path)
    if pixels.ndim == 3 and pixels.shape[2] == 4 and pixels.dtype == np.uint8:
        return decode_depth(cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGBA), byte_order)
    if pixels.ndim == 2 and pixels.dtype == np.float32:
        return pixels
    raise RxLiveFormatError(
        "format", f"{path}: a depth map must be 4 x 8-bit channels carrying float32 bytes or one float32 "
                  f"channel, got shape {pixels.shape} {pixels.dtype}")


def rxlive_paths(directory: str | os.PathLike, name: str, extension: str | None = None,
                 lens_types=DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR) -> dict:
    """The four file paths of set ``name``: 'focus' and lens type -> path.

    Without ``extension`` the focus file's existing extension is used (png, tif, tiff), and
    each depth map is looked up with that extension first, then the others.
    """
    directory = Path(directory)
    lens_types = check_lens_type_mapping(lens_types)

    def find(suffix: str, preferred: str | None) -> Path:
        options = [preferred] if preferred else []
        options += [e for e in EXTENSIONS if e != preferred]
        for ext in options:
            candidate = directory / f"{name}{suffix}{ext}"
            if candidate.is_file():
                return candidate
        return directory / f"{name}{suffix}{preferred or EXTENSIONS[0]}"

    ext = extension if extension is None or extension.startswith(".") else f".{extension}"
    focus = find(FOCUS_SUFFIX, ext)
    ext = ext or (focus.suffix if focus.is_file() else None)
    paths = {"focus": focus}
    for suffix, lens_type in zip(DEPTH_SUFFIXES, lens_types):
        paths[lens_type] = find(suffix, ext)
    return paths


def read_rxlive_set(directory: str | os.PathLike, name: str, byte_order: str = "little",
                    lens_types=DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR, extension: str | None = None) -> RxLiveSet:
    """Read one export set.

    Raises
    ------
    RxLiveFormatError
        A file missing, empty, unreadable or of the wrong format ('missing', 'unreadable',
        'format'), or a depth map whose size differs from the focus image ('size'); the
        message names the file(s).
    """
    paths = rxlive_paths(directory, name, extension, lens_types)
    focus = read_focus_file(paths["focus"])
    maps = np.zeros((N_LENS_TYPES,) + focus.shape, dtype=np.float32)
    for lens_type in range(N_LENS_TYPES):
        depth = read_depth_file(paths[lens_type], byte_order)
        if depth.shape != focus.shape:
            raise RxLiveFormatError(
                "size", f"{paths[lens_type]}: depth map is {depth.shape[1]}x{depth.shape[0]} px, its focus image "
                        f"{paths['focus'].name} is {focus.shape[1]}x{focus.shape[0]} px")
        maps[lens_type] = depth
    return RxLiveSet(name, focus, maps, paths)


def _natural_key(text: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def find_rxlive_sets(directory: str | os.PathLike) -> list[str]:
    """Names of the sets in a directory (one per ``*_Focus_Depth`` file), in natural order.

    Raises FileNotFoundError when the directory does not exist or holds no focus image.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory of RxLive exports")
    names = set()
    for path in directory.iterdir():
        if path.suffix.lower() in EXTENSIONS and path.stem.endswith(FOCUS_SUFFIX):
            names.add(path.stem[: -len(FOCUS_SUFFIX)])
    if not names:
        raise FileNotFoundError(f"{directory}: no *{FOCUS_SUFFIX}.png/.tif/.tiff files")
    return sorted(names, key=_natural_key)


def write_rxlive_set(directory: str | os.PathLike, name: str, focus: np.ndarray, depth_maps: np.ndarray,
                     fmt: str = "png", byte_order: str = "little",
                     lens_types=DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR) -> dict:
    """Write one export set (the format `read_rxlive_set` reads); returns its paths.

    Parameters
    ----------
    focus : (H, W) uint8/uint16
    depth_maps : (3, H, W) float
        Indexed by lens type.
    fmt : {'png', 'tiff'}
    """
    if fmt not in ("png", "tiff", "tif"):
        raise ValueError(f"format must be png or tiff, got {fmt!r}")
    focus = np.asarray(focus)
    depth_maps = np.asarray(depth_maps, dtype=np.float32)
    if focus.ndim != 2 or focus.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"focus image must be (H, W) uint8/uint16, got {focus.shape} {focus.dtype}")
    if depth_maps.shape != (N_LENS_TYPES,) + focus.shape:
        raise ValueError(f"depth maps must be (3, {focus.shape[0]}, {focus.shape[1]}), got {depth_maps.shape}")
    lens_types = check_lens_type_mapping(lens_types)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = {"focus": directory / f"{name}{FOCUS_SUFFIX}.{fmt}"}
    if not cv2.imwrite(str(paths["focus"]), focus):
        raise OSError(f"{paths['focus']}: could not be written")
    for suffix, lens_type in zip(DEPTH_SUFFIXES, lens_types):
        path = directory / f"{name}{suffix}.{fmt}"
        bgra = cv2.cvtColor(encode_depth(depth_maps[lens_type], byte_order), cv2.COLOR_RGBA2BGRA)
        if not cv2.imwrite(str(path), bgra):
            raise OSError(f"{path}: could not be written")
        paths[lens_type] = path
    return paths
