"""The per-finger diagnosis of an MRI fit tells a finger that is off from one the scan does not show."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.mri.diagnose import FINGER_NAMES, finger_bones, finger_reports, main, oracle_starts, start_errors
from piano.fitting import Fitter
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.mri import pipeline as mri
from piano.mri.bones import BoneMap, map_grid
from piano.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def truth(model, demo_poses):
    out = NumpyPiano(model, 10)(demo_poses[1][None], np.zeros((1, 10)), np.zeros((1, 3)))
    return out.joints[0], out.vertices[0]


def _scan(vertices: np.ndarray, top_z: float) -> Volume:
    """A 1.5 mm scan of the bones up to ``top_z`` (world mm)."""
    lo = vertices.min(axis=0) - 5.0
    shape = tuple(int(n) for n in np.ceil((np.append(vertices.max(axis=0)[:2], top_z) + 5.0 - lo) / 1.5))
    affine = np.diag([1.5, 1.5, 1.5, 1.0])
    affine[:3, 3] = lo
    return Volume(np.zeros(shape, np.int16), affine)


def _exact_map(model, vertices: np.ndarray, volume: Volume) -> BoneMap:
    shape, affine = map_grid(vertices)
    fov = BoneMap.fov_of(volume, shape, affine)
    return BoneMap((rasterize_bones(model, vertices, shape, affine) > 0).astype(np.float32), affine, fov)


def test_a_displaced_finger_is_off_while_the_mask_shows_the_truth(model, truth) -> None:
    joints, vertices = truth
    volume = _scan(vertices, vertices[:, 2].max())
    moved_joints, moved_vertices = joints.copy(), vertices.copy()
    index = finger_bones(model)["index"]
    moved_joints[np.isin(model.joint_bone, index)] += [12.0, 0.0, 0.0]
    moved_vertices[np.isin(model.vertex_bone, index)] += [12.0, 0.0, 0.0]
    reports = {
        r.finger: r
        for r in finger_reports(
            model, volume, joints, vertices, moved_joints, moved_vertices, _exact_map(model, vertices, volume)
        )
    }
    assert reports["index"].err_mm == pytest.approx(12.0) and reports["index"].max_mm == pytest.approx(12.0)
    assert reports["index"].fitted_mm > reports["index"].true_mm + 3.0
    assert reports["index"].kind == "search"  # the mask shows the true finger; the fit is elsewhere
    for name in ("thumb", "middle", "ring", "little"):
        assert reports[name].err_mm == 0.0 and reports[name].kind == "ok"
        assert reports[name].fitted_mm == pytest.approx(reports[name].true_mm)
    for r in reports.values():
        assert r.fov == 1.0 and r.recall == 1.0 and r.true_mm < 1.5


def test_field_of_view_share_per_finger(model, truth) -> None:
    joints, vertices = truth
    cut = float(np.percentile(vertices[:, 2], 70))
    volume = _scan(vertices, cut)
    bones = _exact_map(model, vertices, volume)
    reports = finger_reports(model, volume, joints, vertices, joints, vertices, bones)
    top = volume.affine[2, 3] + 1.5 * (volume.shape[2] - 0.5)  # the last slice's outer face
    for r in reports:
        on = np.isin(model.vertex_bone, finger_bones(model)[r.finger])
        assert r.fov == pytest.approx(np.mean(vertices[on, 2] <= top))
        assert r.recall == 1.0  # of what the scan shows
    assert min(r.fov for r in reports) < 1.0


def test_command_reports_every_finger_and_scans_without_a_hand(capsys) -> None:
    if not mri.default_encoder_path().is_file() or not mri.default_bonenet_path().is_file():
        pytest.skip("no committed MRI models")
    main(["--shifted", "--starts", "6000014", "6000016"])  # 6000014: the shifted scan the pipeline finds no hand in
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("seed 6000014: no hand found")
    assert lines[1].startswith("seed 6000016: joint error")
    assert [line.split()[0] for line in lines[2:7]] == list(FINGER_NAMES)
    assert lines[7].startswith("  estimate (true side): ")
    starts = ["estimate", "truth", "true palm", "true, estimated shape"]
    assert [line.split(":")[0] for line in lines[8:12]] == [f"  from {name}" for name in starts]
    assert lines[12].startswith("fingers: ") and len(lines) == 17
    from_truth = float(lines[9].split("joint error")[1].split("mm")[0])
    assert from_truth < 5.0  # the fit from the true pose stays near it


def test_start_errors_part_the_palm_motion_from_the_articulation(model, truth) -> None:
    joints, _ = truth
    turn = axis_angle_to_matrix(np.radians([0.0, 0.0, 20.0]))
    moved = (joints - joints[0]) @ turn.T + joints[0] + [3.0, 4.0, 0.0]  # the whole hand: 20 deg and 5 mm
    rigid = start_errors(moved, joints)
    assert rigid.palm_rotation_deg == pytest.approx(20.0, abs=1e-6)
    assert rigid.palm_offset_mm > 4.0 and rigid.joint_mm > 5.0
    assert rigid.articulation_mm == pytest.approx(0.0, abs=1e-6)  # nothing left once the palm is aligned
    bent = joints.copy()
    bent[24] += [0.0, 0.0, 25.0]  # a finger joint (not a palm joint) moved: the palm is right, the rest is not
    part = start_errors(bent, joints)
    assert part.palm_rotation_deg == pytest.approx(0.0, abs=1e-6) and part.palm_offset_mm == pytest.approx(0.0)
    assert part.articulation_mm == pytest.approx(25.0 / len(joints))


def test_oracle_starts_mix_the_estimate_and_the_truth(model, demo_poses) -> None:
    frames = Fitter(model, 10).frames
    est = (demo_poses[1].copy(), np.full(10, 0.5), np.array([1.0, 2.0, 3.0]))
    est[0][0] = [0.1, 0.2, 0.3]
    true = (demo_poses[2].copy(), np.zeros(10), np.zeros(3))
    starts = oracle_starts(est, true, frames)
    assert list(starts) == ["estimate", "truth", "true palm", "true, estimated shape"]
    palm_theta, palm_beta, palm_trans = starts["true palm"]
    np.testing.assert_allclose(palm_theta[0], true[0][0])  # the truth's global rotation
    np.testing.assert_allclose(palm_theta[1:], est[0][1:], atol=1e-9)  # the estimate's finger angles
    assert np.array_equal(palm_beta, true[1]) and np.array_equal(palm_trans, true[2])
    shape_theta, shape_beta, shape_trans = starts["true, estimated shape"]
    assert np.array_equal(shape_theta, true[0]) and np.array_equal(shape_beta, est[1])
    assert np.array_equal(shape_trans, true[2])
