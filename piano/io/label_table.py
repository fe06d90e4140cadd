"""The one label table for bone label volumes: value, name and colour of every label.

Value 0 is the background; value ``b + 1`` is PIANO bone ``b`` (official bone order: carpal, met1, pro1,
dis1, met2, pro2, int2, dis2, met3, ..., dis5). Names and colours come from :mod:`piano.model`:
:data:`LABEL_TABLE` is built from the official bone naming scheme and the model's bone colours, so it is
available without the model file; :func:`label_table` builds the same table from a loaded model (the tests
check that the two agree).

Files: :func:`write_label_table_json` (for programs), :func:`write_itksnap_labels` (an ITK-SNAP label
description file, which ITK-SNAP, 3D Slicer's ITK-SNAP importer and c3d read; load it in ITK-SNAP with
Segmentation > Import Label Descriptions) and :func:`write_slicer_colour_table` (3D Slicer's ``.ctbl``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from piano.model import N_BONES, default_bone_colours

if TYPE_CHECKING:
    from piano.model import PianoModel

BACKGROUND_NAME = "background"


@dataclass(frozen=True)
class LabelEntry:
    """One label: voxel ``value``, ``name``, ``rgb`` colour (0..255) and the PIANO ``bone`` id (None: background)."""

    value: int
    name: str
    rgb: tuple[int, int, int]
    bone: int | None

    def as_dict(self) -> dict:
        return {"value": self.value, "name": self.name, "rgb": list(self.rgb), "bone": self.bone}


def official_bone_names() -> tuple[str, ...]:
    """The 20 bone names in official order (carpal; thumb met, pro, dis; fingers 2-5 met, pro, int, dis)."""
    names = ["carpal"]
    for finger in range(1, 6):
        parts = ("met", "pro", "dis") if finger == 1 else ("met", "pro", "int", "dis")
        names.extend(f"{p}{finger}" for p in parts)
    return tuple(names)


def _build(names: tuple[str, ...], colours: np.ndarray) -> tuple[LabelEntry, ...]:
    rgb = np.clip(np.round(np.asarray(colours, dtype=np.float64) * 255.0), 0, 255).astype(int)
    entries = [LabelEntry(0, BACKGROUND_NAME, (0, 0, 0), None)]
    entries += [LabelEntry(b + 1, names[b], (int(c[0]), int(c[1]), int(c[2])), b) for b, c in enumerate(rgb)]
    return tuple(entries)


def label_table(model: PianoModel | None = None) -> tuple[LabelEntry, ...]:
    """The label table (background first, then the 20 bones); from ``model``'s names and colours if given."""
    if model is None:
        return LABEL_TABLE
    return _build(tuple(model.bone_names), model.bone_colours)


LABEL_TABLE: tuple[LabelEntry, ...] = _build(official_bone_names(), default_bone_colours())
assert len(LABEL_TABLE) == N_BONES + 1


def label_table_document(table: tuple[LabelEntry, ...] = LABEL_TABLE) -> dict:
    """The table as a JSON document: ``{"background": 0, "labels": [{"value", "name", "rgb", "bone"}, ...]}``."""
    return {
        "description": "PIANO bone labels: value = official bone id + 1, 0 = background; rgb 0..255",
        "background": 0,
        "labels": [e.as_dict() for e in table],
    }


def write_label_table_json(path: str | os.PathLike[str], table: tuple[LabelEntry, ...] = LABEL_TABLE) -> Path:
    """Write :func:`label_table_document` as JSON."""
    out = Path(path)
    out.write_text(json.dumps(label_table_document(table), indent=2) + "\n", encoding="utf-8")
    return out


def itksnap_label_text(table: tuple[LabelEntry, ...] = LABEL_TABLE) -> str:
    """The table in ITK-SNAP's label description format (``IDX -R- -G- -B- -A-- VIS MSH LABEL``)."""
    lines = [
        "################################################",
        "# ITK-SnAP Label Description File",
        "# File format: ",
        "# IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL",
        "# Fields: ",
        "#    IDX:   Zero-based index ",
        "#    -R-:   Red color component (0..255)",
        "#    -G-:   Green color component (0..255)",
        "#    -B-:   Blue color component (0..255)",
        "#    -A-:   Label transparency (0.00 .. 1.00)",
        "#    VIS:   Label visibility (0 or 1)",
        "#    MSH:   Label mesh visibility (0 or 1)",
        "#  LABEL:   Label description ",
        "################################################",
    ]
    for e in table:
        # Background: transparent and hidden, as ITK-SNAP's own "Clear Label".
        alpha, vis = (0, 0) if e.bone is None else (1, 1)
        name = e.name.replace('"', "'")
        lines.append(f'{e.value:5d} {e.rgb[0]:5d} {e.rgb[1]:4d} {e.rgb[2]:4d} {alpha:8d} {vis:2d} {vis:2d}    "{name}"')
    return "\n".join(lines) + "\n"


def slicer_colour_table_text(table: tuple[LabelEntry, ...] = LABEL_TABLE) -> str:
    """The table as a 3D Slicer colour table (``.ctbl``: ``value name R G B A`` per line, 0..255; names without
    spaces). Load it in Slicer with Add Data, then choose it as a label map's lookup table."""
    lines = ["# Color table file piano_bones.ctbl", f"# {len(table)} values"]
    for e in table:
        alpha = 0 if e.bone is None else 255
        lines.append(f"{e.value} {e.name.replace(' ', '_')} {e.rgb[0]} {e.rgb[1]} {e.rgb[2]} {alpha}")
    return "\n".join(lines) + "\n"


def write_slicer_colour_table(path: str | os.PathLike[str], table: tuple[LabelEntry, ...] = LABEL_TABLE) -> Path:
    """Write the table as a 3D Slicer colour table file (plain text, ``.ctbl``)."""
    out = Path(path)
    out.write_text(slicer_colour_table_text(table), encoding="utf-8")
    return out


def write_itksnap_labels(path: str | os.PathLike[str], table: tuple[LabelEntry, ...] = LABEL_TABLE) -> Path:
    """Write the table as an ITK-SNAP label description file (plain text)."""
    out = Path(path)
    out.write_text(itksnap_label_text(table), encoding="utf-8")
    return out
