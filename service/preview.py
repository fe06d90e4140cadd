"""Preview PNGs a person can glance at: the posed bones rendered, and for MRI a slice with the labels over it.

The renderer is a painter's algorithm over the mesh triangles (far to near, each filled with its bone's
colour under two-sided Lambert shading), orthographic, fingers up, looking onto the back or the palm (axes
from the joints) so that all five rays are visible. Pure numpy + Pillow.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, ImageDraw

from piano.model import PianoModel

_LIGHT = np.array([0.3, -0.4, 0.87])
_BACKGROUND = (24, 26, 30)


def _view_axes(vertices: np.ndarray, joints: np.ndarray | None, names: tuple[str, ...]) -> np.ndarray:
    """Rows: image right, image down, view direction (into the screen).

    With joints: the hand's own axes (wrist to middle-finger base up, little- to index-finger base across), so a
    curled or tilted hand is still shown fingers up, looking onto the back or the palm. Without: principal axes
    of the vertices, looking along the thinnest.
    """
    if joints is not None and all(n in names for n in ("carpal", "pro2", "pro3", "pro5")):
        j = {n: joints[names.index(n)] for n in ("carpal", "pro2", "pro3", "pro5")}
        up = _unit(j["pro3"] - j["carpal"])
        across = j["pro2"] - j["pro5"]
        across = _unit(across - np.dot(across, up) * up)
        if np.all(np.isfinite(up)) and np.all(np.isfinite(across)):
            down = -up
            return np.stack([across, down, np.cross(across, down)])
    centred = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    length, normal = vt[0], vt[2]
    down = -length
    return np.stack([np.cross(down, normal), down, normal])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def render_bones(
    model: PianoModel,
    vertices: np.ndarray,
    joints: np.ndarray | None = None,
    size: int = 512,
    margin: float = 0.06,
) -> Image.Image:
    """The posed bones ``vertices [3345, 3]`` (mm, any frame; ``joints [25, 3]`` orient the view) as RGB."""
    vertices = np.asarray(vertices, dtype=np.float64)
    axes = _view_axes(vertices, None if joints is None else np.asarray(joints, np.float64), model.joint_names)
    view = (vertices - vertices.mean(axis=0)) @ axes.T
    extent = max(np.ptp(view[:, 0]), np.ptp(view[:, 1]), 1e-6)
    scale = size * (1 - 2 * margin) / extent
    centre = (view[:, :2].max(axis=0) + view[:, :2].min(axis=0)) / 2
    xy = (view[:, :2] - centre) * scale + size / 2
    faces = model.faces
    tri = view[faces]  # [F, 3, 3]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    shade = 0.25 + 0.75 * np.abs(normals @ (_LIGHT / np.linalg.norm(_LIGHT)))
    colours = model.bone_colours[model.vertex_bone[faces[:, 0]]] * shade[:, None]
    colours = np.clip(colours * 255, 0, 255).astype(np.uint8)
    order = np.argsort(-tri[:, :, 2].mean(axis=1))  # far (large depth) first
    image = Image.new("RGB", (size, size), _BACKGROUND)
    draw = ImageDraw.Draw(image)
    pts = xy[faces]
    for f in order:
        p = pts[f]
        draw.polygon([(p[0, 0], p[0, 1]), (p[1, 0], p[1, 1]), (p[2, 0], p[2, 1])], fill=tuple(colours[f]))
    return image


def best_slice(labels: np.ndarray) -> tuple[int, int]:
    """``(axis, index)`` of the slice that shows the most labelled voxels (the middle slice if none)."""
    best = (2, labels.shape[2] // 2, -1)
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        counts = np.count_nonzero(labels, axis=other)
        index = int(np.argmax(counts))
        if counts[index] > best[2]:
            best = (axis, index, int(counts[index]))
    return best[0], best[1]


def extract_slice(data: np.ndarray, labels: np.ndarray, spacing: np.ndarray) -> dict[str, np.ndarray]:
    """The slice :func:`best_slice` picks, as small arrays to store for a later :func:`render_slice`."""
    axis, index = best_slice(labels)
    where = tuple(index if a == axis else slice(None) for a in range(3))  # a view (np.take copies slowly)
    image = np.array(data[where])  # the scan's own dtype (int16 scans: half the bytes of float32)
    label = np.asarray(labels[where], dtype=np.uint8)
    in_plane = np.array([s for a, s in enumerate(spacing) if a != axis], dtype=np.float64)
    return {"image": image, "labels": label, "spacing": in_plane, "axis": np.array(axis), "index": np.array(index)}


def render_slice(
    model: PianoModel, image: np.ndarray, labels: np.ndarray, spacing: np.ndarray, size: int = 512
) -> Image.Image:
    """A grey slice (robust windowing) with bone labels blended over it, physical aspect ratio kept."""
    finite = image[np.isfinite(image)]
    lo, hi = np.percentile(finite, [1, 99.5]) if finite.size else (0.0, 1.0)
    grey = np.clip((image - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    palette = np.vstack([[0, 0, 0], model.bone_colours])
    mask = labels > 0
    rgb[mask] = 0.4 * rgb[mask] + 0.6 * palette[np.clip(labels[mask], 0, len(palette) - 1)]
    # Array axes (a, b) -> image rows b? Show the first in-plane axis horizontally, the second vertically.
    picture = np.transpose(rgb, (1, 0, 2))[::-1]
    height_mm, width_mm = image.shape[1] * spacing[1], image.shape[0] * spacing[0]
    ratio = width_mm / max(height_mm, 1e-6)
    w, h = (size, max(1, round(size / ratio))) if ratio >= 1 else (max(1, round(size * ratio)), size)
    out = Image.fromarray((picture * 255).astype(np.uint8)).resize((w, h), Image.Resampling.NEAREST)
    canvas = Image.new("RGB", (size, size), _BACKGROUND)
    canvas.paste(out, ((size - w) // 2, (size - h) // 2))
    return canvas


def side_by_side(*images: Image.Image) -> Image.Image:
    width = sum(i.width for i in images)
    height = max(i.height for i in images)
    canvas = Image.new("RGB", (width, height), _BACKGROUND)
    x = 0
    for image in images:
        canvas.paste(image, (x, 0))
        x += image.width
    return canvas


def png_bytes(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=False, compress_level=6)
    return buffer.getvalue()


def label_png(labels: np.ndarray) -> bytes:
    """A 2D label image (values 0..20) as an 8-bit greyscale PNG holding the label values themselves."""
    return png_bytes(Image.fromarray(np.asarray(labels, dtype=np.uint8), mode="L"))


def fit_square(rgb: np.ndarray, size: int) -> Image.Image:
    """An RGB image ``[H, W, 3]`` scaled to fit a ``size`` x ``size`` square (aspect kept, centred)."""
    image = Image.fromarray(np.asarray(rgb, dtype=np.uint8)).convert("RGB")
    image.thumbnail((size, size), Image.Resampling.LANCZOS)
    canvas = Image.new("RGB", (size, size), _BACKGROUND)
    canvas.paste(image, ((size - image.width) // 2, (size - image.height) // 2))
    return canvas
