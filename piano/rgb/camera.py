"""Pinhole camera for photos: intrinsics from EXIF (or a documented default), projection, translation solving.

Frame ``camera_mm``: origin at the camera centre, x right, y down, z forward (OpenCV convention), mm.
Pixel coordinates put pixel centres at integers (pixel (0, 0) covers -0.5..0.5).

Focal length, in order of preference:

1. an explicit ``focal_px``;
2. EXIF ``FocalLengthIn35mmFilm`` (tag 0xA405): ``f_px = f35 / 43.27 mm * image diagonal in px`` (the
   35 mm-equivalent focal length is defined on the 43.27 mm diagonal of a 36x24 mm frame);
3. EXIF ``FocalLength`` (0x920A) with ``FocalPlaneXResolution``/``FocalPlaneResolutionUnit`` (0xA20E/0xA210,
   sensor pixels per unit) and ``PixelXDimension`` (0xA002, the sensor image width those refer to):
   ``f_px = f_mm * pixels_per_mm * width / PixelXDimension``;
4. the default: a 35 mm-equivalent focal length of ``DEFAULT_FOCAL_35MM`` = 28 mm (the main camera of most
   phones, which take most photos), i.e. a 75 degree diagonal field of view.

The principal point is the image centre. The result says which rule gave the focal length.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from piano.errors import InvalidInputError

DEFAULT_FOCAL_35MM = 28.0
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
# Plausible diagonal fields of view (degrees); EXIF values implying others are ignored as inconsistent.
_FOV_RANGE_DEG = (3.0, 150.0)

_TAG_FOCAL_35MM = 0xA405
_TAG_FOCAL_MM = 0x920A
_TAG_PLANE_XRES = 0xA20E
_TAG_PLANE_UNIT = 0xA210
_TAG_PIXEL_X = 0xA002
_TAG_PIXEL_Y = 0xA003
_TAG_EXIF_IFD = 0x8769
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # FocalPlaneResolutionUnit: inch, cm, mm, um


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of one photo (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    focal_source: str = "default"

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """``[..., 3]`` camera-frame points (mm) -> ``[..., 2]`` pixels."""
        p = np.asarray(points, dtype=np.float64)
        z = np.maximum(p[..., 2], 1e-6)
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)

    def ray(self, pixel: np.ndarray) -> np.ndarray:
        """Unit viewing direction ``[..., 3]`` through pixel(s) ``[..., 2]``."""
        px = np.asarray(pixel, dtype=np.float64)
        d = np.stack([(px[..., 0] - self.cx) / self.fx, (px[..., 1] - self.cy) / self.fy, np.ones(px.shape[:-1])], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def mirrored_pixels(self, pixel: np.ndarray) -> np.ndarray:
        """Pixels of the camera-frame mirror image (x -> -x): ``u -> 2 cx - u``."""
        px = np.array(pixel, dtype=np.float64)
        px[..., 0] = 2.0 * self.cx - px[..., 0]
        return px


def camera_for_image(
    width: int, height: int, *, focal_px: float | None = None, exif: Mapping[int, Any] | None = None
) -> Camera:
    """Intrinsics for a ``width`` x ``height`` photo (see the module docstring for the rules)."""
    if width < 1 or height < 1:
        raise InvalidInputError(f"image size must be positive, got {width}x{height}")
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if focal_px is not None:
        if not (math.isfinite(focal_px) and focal_px > 0):
            raise InvalidInputError(f"focal_px must be a positive number, got {focal_px}")
        return Camera(width, height, float(focal_px), float(focal_px), cx, cy, "given")
    f, source = focal_from_exif(exif or {}, width, height)
    if f is None:
        f = _f35_to_px(DEFAULT_FOCAL_35MM, width, height)
        source = f"default {DEFAULT_FOCAL_35MM:g} mm 35 mm-equivalent ({source})"
    return Camera(width, height, f, f, cx, cy, source)


def exif_tags(image: Any) -> dict[int, Any]:
    """A PIL image's EXIF tags as one flat ``tag -> value`` dict for :func:`focal_from_exif`.

    The focal-length tags live in the Exif sub-IFD (0x8769), not in IFD0; both are merged. Rationals become
    floats, binary blobs are dropped.
    """
    tags = image.getexif()
    out = {int(k): _exif_value(v) for k, v in tags.get_ifd(0x8769).items()}
    out.update({int(k): _exif_value(v) for k, v in tags.items() if k != 0x8769})
    return out


def _exif_value(value: object) -> object:
    try:
        if hasattr(value, "numerator") and hasattr(value, "denominator"):
            return float(value)  # type: ignore[arg-type]
    except (ZeroDivisionError, ValueError, TypeError):
        return None
    if isinstance(value, bytes):
        return None
    return value


def _f35_to_px(f35: float, width: int, height: int) -> float:
    return f35 / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)


def _number(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _plausible(f_px: float, width: int, height: int) -> bool:
    fov = math.degrees(2 * math.atan(math.hypot(width, height) / 2 / f_px))
    return _FOV_RANGE_DEG[0] <= fov <= _FOV_RANGE_DEG[1]


def focal_from_exif(exif: Mapping[int, Any], width: int, height: int) -> tuple[float | None, str]:
    """Focal length in pixels from EXIF tags (a flat mapping or PIL's ``Image.Exif``), or ``(None, reason)``.

    Tags are looked up in the mapping itself and in its Exif sub-IFD (0x8769) when it is a PIL ``Exif``.
    """
    tags: dict[int, Any] = dict(exif.items()) if exif else {}
    get_ifd = getattr(exif, "get_ifd", None)
    if callable(get_ifd):
        with contextlib.suppress(Exception):  # a broken sub-IFD just means no focal information
            tags.update(get_ifd(_TAG_EXIF_IFD))
    f35 = _number(tags.get(_TAG_FOCAL_35MM))
    if f35 is not None:
        f = _f35_to_px(f35, width, height)
        if _plausible(f, width, height):
            return f, f"exif FocalLengthIn35mmFilm {f35:g} mm"
    f_mm = _number(tags.get(_TAG_FOCAL_MM))
    xres = _number(tags.get(_TAG_PLANE_XRES))
    unit = _UNIT_MM.get(int(tags.get(_TAG_PLANE_UNIT, 2) or 2))
    pixel_x, pixel_y = _number(tags.get(_TAG_PIXEL_X)), _number(tags.get(_TAG_PIXEL_Y))
    if f_mm is not None and xres is not None and unit is not None and pixel_x is not None:
        # PixelX/YDimension describe the stored image before any rotation; compare the long sides
        long_exif = max(pixel_x, pixel_y or 0.0)
        f = f_mm * xres / unit * max(width, height) / long_exif
        if _plausible(f, width, height):
            return f, f"exif FocalLength {f_mm:g} mm with focal-plane resolution"
    if f_mm is not None:
        return None, f"exif FocalLength {f_mm:g} mm without sensor size; default used"
    return None, "no focal length in exif"


def solve_translation(
    points: np.ndarray, pixels: np.ndarray, camera: Camera, weights: np.ndarray | None = None
) -> np.ndarray:
    """Translation ``t`` (mm) so that ``points + t`` project onto ``pixels`` in the least-squares sense.

    Linear in ``t`` (the projection equations multiplied by depth): ``fx (X + tx) = (u - cx)(Z + tz)`` and the
    same for y. ``points [..., N, 3]`` (mm, camera axes), ``pixels [..., N, 2]``, optional ``weights [..., N]``;
    leading axes are independent problems, solved together (3x3 normal equations each). Returns ``[..., 3]``.
    """
    p = np.asarray(points, dtype=np.float64)
    uv = np.asarray(pixels, dtype=np.float64)
    w = np.broadcast_to(np.asarray(1.0 if weights is None else weights, dtype=np.float64), p.shape[:-1])
    du, dv = uv[..., 0] - camera.cx, uv[..., 1] - camera.cy
    zeros, ones = np.zeros_like(du), np.ones_like(du)
    a = np.concatenate([np.stack([camera.fx * ones, zeros, -du], -1), np.stack([zeros, camera.fy * ones, -dv], -1)], -2)
    b = np.concatenate([du * p[..., 2] - camera.fx * p[..., 0], dv * p[..., 2] - camera.fy * p[..., 1]], -1)
    ww = np.concatenate([w, w], -1)
    ata = np.einsum("...ki,...k,...kj->...ij", a, ww, a)
    atb = np.einsum("...ki,...k,...k->...i", a, ww, b)
    t = np.linalg.solve(ata, atb[..., None])[..., 0]
    if np.any(t[..., 2] + p[..., 2].min(axis=-1) <= 0):
        raise InvalidInputError("the keypoints cannot be explained by a hand in front of the camera")
    return t
