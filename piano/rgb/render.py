"""Z-buffered projection of the posed bones into a photo: per-pixel bone labels and overlays (numpy + PIL).

A small software rasteriser, vectorised over triangles: every triangle's bounding box of pixel centres is
expanded into candidate pixels, kept where the pixel centre lies inside the projected triangle, and the
nearest surface wins per pixel through a depth buffer of interpolated inverse depth (``1/z`` is affine in
screen space, so the interpolation is perspective-correct). Labels follow the project convention:
value = bone id + 1, 0 = background.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from piano.rgb.camera import Camera

_NEAR_MM = 1.0


def _edge(ax, ay, bx, by, px, py):
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def rasterize(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_values: np.ndarray,
    camera: Camera,
    *,
    cull: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Project a mesh into the camera's image.

    Args:
        vertices: ``[V, 3]`` camera-frame mm.
        faces: ``[F, 3]`` vertex indices.
        face_values: ``[F]`` uint8 value per face (e.g. bone id + 1); must be > 0.
        camera: the photo's intrinsics (its width and height give the image size).
        cull: ``1`` skips faces turned away from the camera for a closed mesh with outward (counter-clockwise)
            winding, ``-1`` the same for inward winding (a mirrored mesh), ``0`` draws all faces. Back faces of
            a closed surface are always hidden behind its front faces, so culling halves the work and gives
            the same image.

    Returns:
        ``(values [H, W] uint8, inverse depth [H, W] float32)`` (0 where nothing is drawn).
    """
    width, height = camera.width, camera.height
    values = np.zeros(height * width, dtype=np.uint8)
    inv_depth = np.zeros(height * width, dtype=np.float32)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    z = v[:, 2]
    ok = np.all(z[f] > _NEAR_MM, axis=1)
    if cull:
        p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        normal = np.cross(p1 - p0, p2 - p0)
        ok &= np.einsum("ij,ij->i", normal, p0) * cull < 0  # normal towards the camera centre
    f, fv = f[ok], np.asarray(face_values)[ok]
    if len(f) == 0:
        return values.reshape(height, width), inv_depth.reshape(height, width)
    uv = camera.project(v)
    tri = uv[f]  # [F, 3, 2]
    iz = 1.0 / z[f]  # [F, 3]
    lo = np.ceil(tri.min(axis=1)).astype(np.int64)
    hi = np.floor(tri.max(axis=1)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    bw = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    bh = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = bw * bh
    keep = counts > 0
    if not np.any(keep):
        return values.reshape(height, width), inv_depth.reshape(height, width)
    tri, iz, lo, bw, counts, fv = tri[keep], iz[keep], lo[keep], bw[keep], counts[keep], fv[keep]
    idx = np.repeat(np.arange(len(counts)), counts)
    offset = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    px = lo[idx, 0] + offset % bw[idx]
    py = lo[idx, 1] + offset // bw[idx]
    t = tri[idx]
    x0, y0, x1, y1, x2, y2 = t[:, 0, 0], t[:, 0, 1], t[:, 1, 0], t[:, 1, 1], t[:, 2, 0], t[:, 2, 1]
    area = _edge(x0, y0, x1, y1, x2, y2)
    w0 = _edge(x1, y1, x2, y2, px, py)
    w1 = _edge(x2, y2, x0, y0, px, py)
    w2 = _edge(x0, y0, x1, y1, px, py)
    sign = np.sign(area)
    inside = (w0 * sign >= 0) & (w1 * sign >= 0) & (w2 * sign >= 0) & (np.abs(area) > 1e-12)
    idx, px, py = idx[inside], px[inside], py[inside]
    a = area[inside]
    b0, b1, b2 = w0[inside] / a, w1[inside] / a, w2[inside] / a
    izi = iz[idx]
    depth = (b0 * izi[:, 0] + b1 * izi[:, 1] + b2 * izi[:, 2]).astype(np.float32)
    pix = py * width + px
    np.maximum.at(inv_depth, pix, depth)
    win = depth >= inv_depth[pix]
    values[pix[win]] = fv[idx[win]]
    return values.reshape(height, width), inv_depth.reshape(height, width)


def composite(layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Combine several ``(values, inverse depth)`` renderings of one photo: the nearest wins per pixel."""
    if not layers:
        raise ValueError("nothing to composite")
    values = np.stack([v for v, _ in layers])
    depth = np.stack([d for _, d in layers])
    best = np.argmax(depth, axis=0)
    return np.take_along_axis(values, best[None], axis=0)[0]


def colour_table(bone_colours: np.ndarray) -> np.ndarray:
    """``[256, 3]`` uint8 lookup from label value (bone id + 1) to RGB; 0 and unused values black."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[1 : 1 + len(bone_colours)] = np.clip(np.asarray(bone_colours) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return lut


def overlay(
    image: np.ndarray,
    labels: np.ndarray,
    bone_colours: np.ndarray,
    *,
    skeletons: Sequence[tuple[np.ndarray, list[tuple[int, int]]]] = (),
    points: Sequence[np.ndarray] = (),
    alpha: float = 0.6,
) -> np.ndarray:
    """The photo with the labelled bones blended in, skeleton lines and keypoint dots drawn on top.

    Args:
        image: ``[H, W, 3]`` uint8 photo.
        labels: ``[H, W]`` label image (bone id + 1).
        bone_colours: ``[20, 3]`` RGB 0..1 (``PianoModel.bone_colours``).
        skeletons: ``(points_px [N, 2], edges)`` pairs drawn as white lines with dark outlines.
        points: arrays ``[N, 2]`` of pixel positions drawn as small dots (e.g. the detector's keypoints).
        alpha: opacity of the bone colours.
    """
    out = np.array(image, dtype=np.uint8, copy=True)
    height, width = out.shape[:2]
    scale = max(1, round(max(height, width) / 600))
    # Work on the region that anything is drawn in: the rest of the photo is copied unchanged.
    extent: list[np.ndarray] = [np.argwhere(labels > 0)[:, ::-1]] if np.any(labels > 0) else []
    extent += [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p, _ in skeletons]
    extent += [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points]
    extent = [e for e in extent if len(e)]
    if not extent:
        return out
    pts_all = np.concatenate(extent)
    margin = 4 * scale + 2
    x0, y0 = np.clip(np.floor(pts_all.min(axis=0)).astype(int) - margin, 0, [width, height])
    x1, y1 = np.clip(np.ceil(pts_all.max(axis=0)).astype(int) + margin + 1, 0, [width, height])
    if x1 <= x0 or y1 <= y0:
        return out
    sub = out[y0:y1, x0:x1].astype(np.float32)
    lab = labels[y0:y1, x0:x1]
    colours = colour_table(bone_colours)[lab].astype(np.float32)
    blended = np.where((lab > 0)[..., None], sub * (1 - alpha) + colours * alpha, sub).astype(np.uint8)
    canvas = Image.fromarray(blended)
    draw = ImageDraw.Draw(canvas)
    shift = np.array([x0, y0], dtype=np.float64)
    for pts, edges in skeletons:
        local = np.asarray(pts, dtype=np.float64) - shift
        for a, b in edges:
            seg = [tuple(local[a]), tuple(local[b])]
            draw.line(seg, fill=(20, 20, 20), width=3 * scale)
            draw.line(seg, fill=(255, 255, 255), width=scale)
    for pts in points:
        r = 2 * scale
        for x, y in np.asarray(pts, dtype=np.float64) - shift:
            draw.ellipse([x - r, y - r, x + r, y + r], fill=(255, 40, 40), outline=(0, 0, 0))
    out[y0:y1, x0:x1] = np.asarray(canvas)
    return out
