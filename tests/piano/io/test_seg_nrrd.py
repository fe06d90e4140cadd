"""piano.io.seg_nrrd: a label volume as a 3D Slicer segmentation, read back with slicerio (as Slicer's own
Python tools read it)."""

from __future__ import annotations

import numpy as np
import pytest
import slicerio

from piano.io.label_table import LABEL_TABLE
from piano.io.labels import rasterize_bones
from piano.io.seg_nrrd import seg_nrrd_bytes, seg_nrrd_from_nifti
from piano.io.volume import Volume
from piano.lbs import NumpyPiano


@pytest.fixture(scope="module")
def labelled(model, demo_poses):
    vertices = NumpyPiano(model)(demo_poses[1:2], np.zeros((1, 10))).vertices[0]
    affine = np.array([[0.0, -1.2, 0.0, 40.0], [1.1, 0.0, 0.0, -70.0], [0.0, 0.0, 1.5, -30.0], [0, 0, 0, 1.0]])
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    shape = (160, 150, 100)
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.array(shape) - 1) / 2)
    return rasterize_bones(model, vertices, shape, affine), affine


def _read(tmp_path, data: bytes) -> dict:
    path = tmp_path / "bones.seg.nrrd"
    path.write_bytes(data)
    return slicerio.read_segmentation(str(path))


def test_segments_named_coloured_and_coded(labelled, tmp_path):
    labels, affine = labelled
    seg = _read(tmp_path, seg_nrrd_bytes(labels, affine, side="left"))
    assert len(seg["segments"]) == 20
    for bone, segment in enumerate(seg["segments"]):
        entry = LABEL_TABLE[bone + 1]
        assert segment["labelValue"] == bone + 1 and segment["id"] == entry.name
        assert np.allclose(np.asarray(segment["color"]) * 255, entry.rgb, atol=0.5)
        terminology = segment["terminology"]
        assert terminology["category"][1] == "85756007" and terminology["type"][1] == "272673000"  # Tissue, Bone
        assert terminology["anatomicRegionModifier"][1] == "7771000"  # Left
    names = slicerio.segment_names(seg)
    assert "carpal bones" in names and "distal phalanx of little finger" in names


def test_voxels_and_geometry_are_the_label_volume(labelled, tmp_path):
    labels, affine = labelled
    seg = _read(tmp_path, seg_nrrd_from_nifti(Volume(labels, affine).to_nifti_bytes(dtype=np.uint8)))
    np.testing.assert_array_equal(seg["voxels"], labels)
    # NRRD's LPS space: the same voxel lands on the same point once x and y are negated back.
    np.testing.assert_allclose(np.diag([-1.0, -1.0, 1.0, 1.0]) @ seg["ijkToLPS"], affine, atol=1e-4)
    for bone in (0, 7, 19):  # a bone's mask is its label's voxels
        mask = slicerio.segment_mask(seg, slicerio.segment_from_name(seg, seg["segments"][bone]["name"]))
        np.testing.assert_array_equal(mask, labels == bone + 1)
