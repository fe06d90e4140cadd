"""The MRI pipeline: hand finding, the encoder grid, frames and mirroring (with an exact "oracle" encoder),
no-hand inputs (nibabel's own test images), and the committed ONNX encoder on a synthetic scan."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from nibabel.testing import data_path
from scipy import ndimage

from piano.errors import InvalidInputError, NoHandFoundError
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.mri import pipeline as mri
from piano.result import joints_by_name
from piano.rotations import axis_angle_to_matrix, matrix_to_rot6d

MX = np.array([-1.0, 1.0, 1.0])


def _oblique_affine(spacing: tuple[float, float, float], angle: float, origin: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag(spacing)
    affine[:3, 3] = origin
    return affine


def _phantom(model, theta, beta, side: str) -> tuple[Volume, np.ndarray, np.ndarray, np.ndarray]:
    """A crude hand scan: bones bright, a soft-tissue envelope, noise; on an oblique anisotropic grid."""
    layer = NumpyPiano(model, 10)
    trans = np.array([20.0, -40.0, 10.0])
    out = layer(theta[None], beta[None], trans[None])
    sign = MX if side == "left" else np.ones(3)
    verts, joints = out.vertices[0] * sign, out.joints[0] * sign
    spacing = (1.2, 1.2, 2.0)
    shape = (200, 200, 110)
    centre = (verts.min(0) + verts.max(0)) / 2
    affine = _oblique_affine(spacing, 0.3, np.zeros(3))
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.array(shape) - 1) / 2)
    labels = rasterize_bones(model, verts, shape, affine)
    bone = labels > 0
    tissue = ndimage.binary_dilation(bone, iterations=4)
    rng = np.random.default_rng(0)
    data = np.where(bone, 900.0, np.where(tissue, 400.0, 20.0)) + rng.normal(0, 15, shape)
    return Volume(data.astype(np.int16), affine), joints, verts, trans


class OracleEncoder:
    """Returns the true parameters in the principal-axes frame of whatever crop the pipeline chose.

    It recomputes the crop centres the pipeline uses (``find_hand``, then the true bones' box centre,
    since its first answer is exact) and each crop's principal axes (the views it is shown carry no trace of
    them), and answers "right hand" only for the correctly mirrored crop.
    """

    def __init__(self, volume: Volume, theta, beta, trans, verts, side: str, joints: np.ndarray | None = None) -> None:
        self.volume = volume
        self.centres = [mri.find_hand(volume).center, (verts.min(0) + verts.max(0)) / 2]
        self.theta, self.beta, self.trans, self.side = theta, beta, trans, side
        self.joints = joints  # world; when given, also answer a "joints" output (and a wrong global rotation)
        self.calls = 0

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        x = inputs["volume"]
        assert x.shape[1:] == (1, mri.GRID, mri.GRID, mri.GRID) and x.dtype == np.float32
        c = self.centres[min(self.calls, len(self.centres) - 1)]
        self.calls += 1
        # Layer frame: world (right) or world with x negated (left); crop frame: that minus the centre.
        c_layer = c * MX if self.side == "left" else c
        theta = self.theta.copy()
        if self.joints is not None:
            theta[0] = 0.0  # the fit to the joints must recover the global rotation (Kabsch start)
        n = x.shape[0]
        crop = mri.normalise(mri.resample(self.volume, mri.crop_affine(c), (mri.GRID,) * 3))
        # A single crop is the correctly mirrored one; a pair is (as it is, mirrored).
        views = [mri.mirror_crop(crop) if self.side == "left" else crop] if n == 1 else [crop, mri.mirror_crop(crop)]
        qs = [mri.principal_axes(v) for v in views]
        right_logit = 10.0 if (n == 1 or self.side == "right") else -10.0
        logits = np.array([[10.0, right_logit], [10.0, -right_logit]])[:n]
        rot = axis_angle_to_matrix(theta)
        rot6d, trans = [], []
        for q in qs:
            r = rot.copy()
            r[0] = q @ r[0]
            rot6d.append(matrix_to_rot6d(r))
            trans.append(q @ (self.trans - c_layer) / mri.TRANS_SCALE_MM)
        extra = {}
        if self.joints is not None:
            j = (self.joints - c) * (MX if self.side == "left" else 1.0) / mri.TRANS_SCALE_MM
            extra["joints"] = np.stack([j @ q.T for q in qs]).astype(np.float32)
        return extra | {
            "rot6d": np.array(rot6d, np.float32),
            "beta": np.repeat((self.beta / mri.BETA_SCALE)[None], n, 0).astype(np.float32),
            "trans": np.array(trans, np.float32),
            "logits": logits.astype(np.float32),
        }


@pytest.mark.parametrize("side", ["right", "left"])
def test_oracle_encoder_round_trips_to_world(model, demo_poses, side: str) -> None:
    theta = demo_poses[3].copy()
    theta[0] = [0.4, -1.1, 0.7]
    beta = np.linspace(-200, 200, 10)
    volume, joints, verts, trans = _phantom(model, theta, beta, side)
    oracle = OracleEncoder(volume, theta, beta, trans, verts, side)
    (result,) = mri.predict(volume, oracle, model)
    assert result.side == side
    assert result.frame == "world_ras_mm"
    np.testing.assert_allclose(result.joints, joints, atol=1e-3)
    np.testing.assert_allclose(result.vertices, verts, atol=1e-3)
    # The documented contract: mirror @ layer(theta, beta, translation) gives the world joints.
    again = NumpyPiano(model, 10)(result.theta[None], result.beta[None], result.translation_mm[None]).joints[0]
    np.testing.assert_allclose(again @ result.mirror[:3, :3].T, joints, atol=1e-3)
    # An explicit side skips the mirrored pass and gives the same hand.
    oracle.calls = 0
    (forced,) = mri.predict(volume, oracle, model, side=side)
    np.testing.assert_allclose(forced.joints, joints, atol=1e-3)


@pytest.mark.parametrize("side", ["right", "left"])
def test_fit_to_regressed_joints_recovers_the_hand(model, demo_poses, side: str, monkeypatch) -> None:
    """With exact joints but a wrong global rotation from the heads, the Kabsch start + fit find the hand."""
    theta = demo_poses[7].copy()
    theta[0] = [-0.9, 0.5, 2.0]
    beta = np.linspace(150, -150, 10)
    volume, joints, verts, trans = _phantom(model, theta, beta, side)
    oracle = OracleEncoder(volume, theta, beta, trans, verts, side, joints=joints)
    # The second crop is centred on the fitted first estimate: record the centres the pipeline uses.
    centres: list[np.ndarray] = []
    original = mri.encoder_input

    def spy(vol: Volume, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        crop, affine = original(vol, center)
        centres.append((affine @ np.r_[[(mri.GRID - 1) / 2] * 3, 1])[:3])
        return crop, affine

    monkeypatch.setattr(mri, "encoder_input", spy)
    oracle.centres = centres
    (result,) = mri.predict(volume, oracle, model)
    assert result.side == side
    assert np.linalg.norm(result.joints - joints, axis=1).mean() < 1.5


def test_principal_frame_predictions_rotate_back() -> None:
    """What the encoder says in a crop's principal-axes frame is mapped back exactly (rotation, root, joints)."""
    rng = np.random.default_rng(5)
    theta = rng.normal(0, 0.4, (20, 3))
    q = axis_angle_to_matrix(rng.normal(0, 1.0, 3))
    seen = mri.CropPrediction(
        theta.copy(), np.zeros(10), np.array([10.0, -35.0, 22.0]), 1.0, 1.0, rng.normal(size=(25, 3))
    )
    seen.theta[0] = mri.matrix_to_axis_angle(q @ axis_angle_to_matrix(theta[0]))
    back = mri.from_principal_frame(seen, q)
    np.testing.assert_allclose(axis_angle_to_matrix(back.theta), axis_angle_to_matrix(theta), atol=1e-9)
    np.testing.assert_allclose(back.trans, q.T @ seen.trans, atol=1e-9)
    np.testing.assert_allclose(back.joints, seen.joints @ q, atol=1e-9)


def test_principal_axes_frame_of_a_hand_crop(model, demo_poses) -> None:
    """The principal-axes view: a proper rotation, the same view whatever the crop's orientation (up to
    resampling), and mirroring the crop flips the view's second axis (what training relies on)."""
    volume, *_ = _phantom(model, demo_poses[2], np.zeros(10), "right")
    crop, _ = mri.encoder_input(volume)
    view, q = mri.canonical_crop(crop)
    np.testing.assert_allclose(q @ q.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(q) == pytest.approx(1.0)
    for k, axes in ((1, (0, 1)), (2, (1, 2)), (3, (0, 2))):
        again, _ = mri.canonical_crop(np.ascontiguousarray(np.rot90(crop, k, axes)))
        assert np.abs(again - view).mean() < 0.02 * np.abs(view).mean()
    mirrored, _ = mri.canonical_crop(mri.mirror_crop(crop))
    np.testing.assert_allclose(mirrored, view[:, ::-1], atol=1e-5)
    # A marker moves where Q sends it.
    g = mri.GRID
    marker = np.zeros((g, g, g), np.float32)
    marker[40, 20, 33] = 1.0
    moved = mri.rotate_crop_by(marker, q)
    got = np.unravel_index(np.argmax(moved), moved.shape) - np.full(3, (g - 1) / 2.0)
    assert np.linalg.norm(got - q @ (np.array([40, 20, 33]) - (g - 1) / 2.0)) < 1.0


def test_label_volume_in_the_input_grid(model, demo_poses) -> None:
    volume, _, verts, _ = _phantom(model, demo_poses[0], np.zeros(10), "right")
    from piano.result import HandResult

    hand = HandResult("right", 1.0, np.zeros(10), demo_poses[0], np.zeros(3), np.zeros((25, 3)), verts)
    labels = mri.label_volume(model, hand, volume.shape, volume.affine)
    assert labels.shape == volume.shape and labels.dtype == np.uint8
    assert set(np.unique(labels)) == set(range(21))


def test_find_hand_and_encoder_grid(model, demo_poses) -> None:
    volume, _, verts, _ = _phantom(model, demo_poses[1], np.zeros(10), "right")
    location = mri.find_hand(volume)
    box_centre = (verts.min(0) + verts.max(0)) / 2
    assert np.linalg.norm(location.center - box_centre) < 12.0
    assert 50 < location.volume_ml < 1500
    crop, affine = mri.encoder_input(volume, location.center)
    assert crop.shape == (mri.GRID,) * 3 and crop.dtype == np.float32
    np.testing.assert_allclose(affine[:3, :3], np.eye(3) * mri.SPACING_MM)
    np.testing.assert_allclose(affine @ np.r_[[(mri.GRID - 1) / 2] * 3, 1], np.r_[location.center, 1])
    # Bright bone lands where the bones are: the crop's brightest voxels lie inside the bones' box.
    bright = np.argwhere(crop > 0.9) @ affine[:3, :3].T + affine[:3, 3]
    assert np.all(bright >= verts.min(0) - 8) and np.all(bright <= verts.max(0) + 8)


def test_resample_matches_a_direct_lookup_on_axis_aligned_grids() -> None:
    rng = np.random.default_rng(3)
    data = ndimage.gaussian_filter(rng.normal(size=(40, 40, 40)), 4).astype(np.float32)
    vol = Volume(data, np.diag([3.0, 3.0, 3.0, 1.0]))
    affine = np.diag([3.0, 3.0, 3.0, 1.0])
    affine[:3, 3] = [15.0, 6.0, 9.0]  # integer voxel shift (5, 2, 3)
    out = mri.resample(vol, affine, (20, 20, 20))
    np.testing.assert_allclose(out, data[5:25, 2:22, 3:23], atol=1e-5)


@pytest.mark.parametrize("name", ["example4d.nii.gz", "anatomical.nii", "standard.nii.gz", "functional.nii"])
def test_nibabel_test_images_have_no_hand(model, name: str) -> None:
    path = Path(data_path) / name
    img = nib.load(path)
    data = np.asanyarray(img.dataobj)
    if data.ndim == 4:
        data = data[..., 0]
    volume = Volume(np.asarray(data), img.affine)
    encoder = _committed_encoder_or_skip()
    with pytest.raises(NoHandFoundError) as info:
        mri.predict(volume, encoder, model)
    assert info.value.confidence is not None and 0.0 <= info.value.confidence < 0.5


def test_constant_and_tiny_volumes_have_no_hand(model) -> None:
    with pytest.raises(NoHandFoundError):
        mri.find_hand(Volume(np.zeros((50, 50, 50), np.int16), np.eye(4)))
    with pytest.raises(NoHandFoundError):
        mri.find_hand(Volume(np.ones((4, 4, 4), np.int16), np.eye(4)))


def test_side_argument_is_checked(model) -> None:
    with pytest.raises(InvalidInputError):
        mri.predict(Volume(np.zeros((8, 8, 8)), np.eye(4)), lambda x: x, model, side="both")


def _committed_encoder_or_skip():
    path = mri.default_encoder_path()
    if not path.is_file():
        pytest.skip(f"no committed encoder at {path}")
    return mri.load_encoder(path)


def test_process_file_writes_json_glb_and_labels(model, demo_poses, tmp_path) -> None:
    theta = demo_poses[5].copy()
    beta = np.zeros(10)
    volume, joints, verts, trans = _phantom(model, theta, beta, "left")
    path = tmp_path / "scan.nii.gz"
    volume.to_nifti(path)
    reread = Volume.from_nifti(path)
    oracle = OracleEncoder(reread, theta, beta, trans, verts, "left")
    record = mri.process_file(path, tmp_path / "out", oracle, model, layer=NumpyPiano(model, 10))
    assert record["files"] == ["scan.json", "scan.glb", "scan_labels.nii.gz"]
    written = json.loads((tmp_path / "out" / "scan.json").read_text())
    (hand,) = written["hands"]
    assert hand["side"] == "left" and hand["frame"] == "world_ras_mm"
    assert hand["extras"]["refinement"] == "joints" and hand["extras"]["side_source"] == "encoder"  # no bone net here
    np.testing.assert_allclose(joints_by_name(hand)["dis2_end"], joints[9], atol=1e-2)
    assert (tmp_path / "out" / "scan.glb").read_bytes()[:4] == b"glTF"
    labels = Volume.from_nifti(tmp_path / "out" / "scan_labels.nii.gz")
    np.testing.assert_allclose(labels.affine, volume.affine, atol=1e-4)
    truth = rasterize_bones(model, verts, volume.shape, volume.affine)
    assert np.mean(labels.data[truth > 0] == truth[truth > 0]) > 0.99


def _spy_on_grids(monkeypatch) -> tuple[list[tuple[tuple[int, int, int], np.ndarray]], list[np.ndarray]]:
    """Records the bone-map grids (for :class:`OracleBoneNet`) and the crop centres (for an oracle encoder's
    ``centres``) that the pipeline chooses, in order."""
    grids: list[tuple[tuple[int, int, int], np.ndarray]] = []
    centres: list[np.ndarray] = []
    original_grid, original_input = mri.map_grid, mri.encoder_input

    def grid_spy(vertices: np.ndarray, *args: object) -> tuple[tuple[int, int, int], np.ndarray]:
        grids.append(original_grid(vertices, *args))
        return grids[-1]

    def input_spy(vol: Volume, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        crop, affine = original_input(vol, center)
        centres.append(mri.crop_centre(affine))
        return crop, affine

    monkeypatch.setattr(mri, "map_grid", grid_spy)
    monkeypatch.setattr(mri, "encoder_input", input_spy)
    return grids, centres


class SideConfusedEncoder(OracleEncoder):
    """An oracle that, shown both views, says the wrong one is the right hand."""

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = super().__call__(inputs)
        if len(out["logits"]) == 2:
            out["logits"][:, 1] *= -1.0
        return out


@pytest.mark.parametrize("side", ["right", "left"])
def test_an_untrusted_bone_fit_is_retried_as_the_other_side(model, demo_poses, side: str, monkeypatch) -> None:
    """The encoder picks the wrong side; its hand fits the bones badly, the other side's fits well and wins.
    A side given by the caller is kept."""
    theta = demo_poses[0].copy()
    theta[0] = [0.3, 1.0, -0.5]
    beta = np.linspace(100, -100, 10)
    volume, joints, verts, trans = _phantom(model, theta, beta, side)
    grids, centres = _spy_on_grids(monkeypatch)
    encoder = SideConfusedEncoder(volume, theta, beta, trans, verts, side)
    encoder.centres = centres
    bonenet = OracleBoneNet(model, verts, grids)
    (result,) = mri.predict(volume, encoder, model, bonenet=bonenet)
    assert len(grids) == 1  # the other side's estimate covers the same tissue: its bone map is reused
    assert result.side == side
    assert result.extras["side_source"] == "bone_fit" and result.extras["refinement"] == "bones"
    assert np.linalg.norm(result.joints - joints, axis=1).mean() < 1.5
    other = "left" if side == "right" else "right"
    centres.clear()
    encoder.calls = 0
    (forced,) = mri.predict(volume, encoder, model, side=other, bonenet=bonenet)
    assert forced.side == other and forced.extras["side_source"] == "request"
    assert mri.side_was_checked(result) and not mri.side_was_checked(forced)
    # Where no bone fit is trusted (a contrast the bone net misreads), the better fit still names the side;
    # the result is then that side's estimate.
    centres.clear()
    encoder.calls = 0
    distrust = mri.MriTrust(bone_surface_max_mm=0.0)
    (untrusted,) = mri.predict(volume, encoder, model, bonenet=bonenet, trust=distrust)
    assert untrusted.side == side and untrusted.extras["side_source"] == "bone_fit"
    assert untrusted.extras["refinement"] == "joints"


def test_an_implausible_pose_has_its_side_checked(model, demo_poses, monkeypatch) -> None:
    """A wrong-side fit is checked against the other side's when its pose is unlikely, however close its bones
    sit to the mask (:data:`piano.mri.pipeline.SIDE_CHECK_POSE_NLL`), and the better side wins."""
    theta = demo_poses[0].copy()
    theta[0] = [0.3, 1.0, -0.5]
    volume, _, verts, trans = _phantom(model, theta, np.linspace(100, -100, 10), "right")
    grids, centres = _spy_on_grids(monkeypatch)
    encoder = SideConfusedEncoder(volume, theta, np.linspace(100, -100, 10), trans, verts, "right")
    encoder.centres = centres
    bonenet = OracleBoneNet(model, verts, grids)
    by_pose = mri.MriTrust(side_check_surface_mm=float("inf"), side_check_pose_nll=0.0)
    never = mri.MriTrust(side_check_surface_mm=float("inf"), side_check_pose_nll=float("inf"))
    (checked,) = mri.predict(volume, encoder, model, bonenet=bonenet, trust=by_pose)
    assert checked.side == "right" and checked.extras["side_source"] == "bone_fit"
    assert checked.extras["bone_pose_nll"] > 0.0
    centres.clear()
    encoder.calls = 0
    (kept,) = mri.predict(volume, encoder, model, bonenet=bonenet, trust=never)
    assert kept.side == "left" and kept.extras["side_source"] == "encoder"


def test_the_trusted_fit_is_fitted_again_with_the_pose_prior(model, demo_poses, monkeypatch) -> None:
    """The side decided, the trusted bone fit is fitted once more with the pose prior
    (:attr:`piano.mri.pipeline.MriTrust.polish_pose_weight`): a more likely pose, the bones still on the mask."""
    theta = demo_poses[2].copy()
    theta[0] = [0.4, -0.8, 0.3]
    beta = np.linspace(-80, 120, 10)
    volume, joints, verts, trans = _phantom(model, theta, beta, "right")
    grids, centres = _spy_on_grids(monkeypatch)
    encoder = OracleEncoder(volume, theta, beta, trans, verts, "right")
    encoder.centres = centres
    bonenet = OracleBoneNet(model, verts, grids)
    (plain,) = mri.predict(volume, encoder, model, bonenet=bonenet, trust=mri.MriTrust(polish_pose_weight=0.0))
    centres.clear()
    encoder.calls = 0
    (polished,) = mri.predict(volume, encoder, model, bonenet=bonenet)
    assert plain.extras["refinement"] == polished.extras["refinement"] == "bones"
    assert polished.extras["bone_pose_nll"] < plain.extras["bone_pose_nll"]
    assert polished.extras["bone_surface_mm"] < 1.5
    assert np.linalg.norm(polished.joints - joints, axis=1).mean() < 1.5
    assert not polished.extras["side_checked"] and not mri.side_was_checked(polished)


class OracleBoneNet:
    """Answers the true bone mask on whatever grid the pipeline resampled the scan to (recorded by a spy on
    :func:`piano.mri.bones.map_grid`), as logits."""

    def __init__(self, model, verts: np.ndarray, grids: list[tuple[tuple[int, int, int], np.ndarray]]) -> None:
        self.model, self.verts, self.grids = model, verts, grids

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        x = inputs["volume"]
        shape, affine = self.grids[-1]
        assert x.shape == (1, 1, *shape) and x.dtype == np.float32 and all(n % 4 == 0 for n in shape)
        bone = rasterize_bones(self.model, self.verts, shape, affine) > 0
        return {"logits": np.where(bone, 8.0, -8.0).astype(np.float32)[None, None]}


@pytest.mark.parametrize("side", ["right", "left"])
def test_bone_refinement_recovers_a_misplaced_hand_and_finger(model, demo_poses, side: str, monkeypatch) -> None:
    """The encoder is 4 mm off and bends the index finger the wrong way; the fit onto the bone mask finds both."""
    theta = demo_poses[4].copy()
    theta[0] = [1.2, -0.4, 0.9]
    beta = np.linspace(-150, 150, 10)
    volume, joints, verts, trans = _phantom(model, theta, beta, side)
    from piano.anatomy import angles_to_theta, bone_frames, theta_to_angles

    frames = bone_frames(model)
    angles = theta_to_angles(frames, theta)
    angles[5 - 1, 0] += np.radians(50.0)  # pro2 (index proximal phalanx) flexed 50 degrees more
    angles[6 - 1, 0] -= np.radians(40.0)
    wrong = angles_to_theta(frames, angles, theta[0])
    shift = np.array([3.0, -2.0, 2.0])
    encoder = OracleEncoder(volume, wrong, beta, trans + shift, verts, side)
    grids, centres = _spy_on_grids(monkeypatch)
    encoder.centres = centres
    (before,) = mri.predict(volume, encoder, model)
    centres.clear()
    encoder.calls = 0
    (result,) = mri.predict(volume, encoder, model, bonenet=OracleBoneNet(model, verts, grids))
    assert result.side == side
    assert result.extras["refinement"] == "bones"
    err_before = np.linalg.norm(before.joints - joints, axis=1)
    err = np.linalg.norm(result.joints - joints, axis=1)
    assert err_before.max() > 20.0  # the index fingertip
    # the worst joint is the thumb's tip: the polish with the pose prior pulls it a few millimetres towards the way
    # thumbs bend, even on an exact mask
    assert err.mean() < 1.5 and err.max() < 5.0
    assert result.extras["bone_surface_mm"] < 1.5
    assert result.extras["bone_fit_restarted"] is False  # a good fit is not fitted again
    # Every finger sits on its bones: none is reported uncertain; the JSON says so per finger.
    assert result.extras["fingers_uncertain"] == []
    record = mri.result_to_json(result, model)["extras"]
    assert list(record["finger_surface_mm"]) == ["thumb", "index", "middle", "ring", "little"]
    assert max(record["finger_surface_mm"].values()) < mri.FINGER_SURFACE_TRUST_MM
    assert record["fingers_uncertain"] == []
    # Fingers on their bones get the tightest calibrated spread; the encoder's estimate the encoder's.
    sigma = np.asarray(record["joint_sigma_mm"])
    assert sigma.shape == (25, 3) and sigma.max() <= mri.JOINT_SIGMA_MM[1] and sigma.min() > 0
    np.testing.assert_allclose(before.extras["joint_sigma_mm"], mri.ENCODER_JOINT_SIGMA_MM)
    # A person drags the index fingertip 8 mm: the refit on the same bone map holds it there, the rest stays.
    tip = model.joint_names.index("dis2_end")
    target = result.joints[tip] + np.array([0.0, 6.0, -5.0])
    again = mri.refit(result.artifacts["bone_map"], result, model, joints={tip: target})
    assert np.linalg.norm(again.joints[tip] - target) < 2.0
    thumb = [j for j in range(25) if model.finger_of_joint(j) == 1]
    assert np.abs(again.joints[thumb] - result.joints[thumb]).max() < 2.0
    assert again.side == result.side and again.extras["refinement"] == "bones"
    with pytest.raises(InvalidInputError, match="unknown finger"):
        mri.refit(result.artifacts["bone_map"], result, model, reject_fingers=("toe",))
    # Limits are passed, never patched: a stricter trust limit keeps the encoder's estimate.
    centres.clear()
    encoder.calls = 0
    strict = mri.MriTrust(bone_surface_max_mm=0.0, side_check_surface_mm=float("inf"), side_check_pose_nll=float("inf"))
    (kept,) = mri.predict(volume, encoder, model, bonenet=OracleBoneNet(model, verts, grids), trust=strict)
    assert kept.extras["refinement"] == "joints" and len(kept.extras["fingers_uncertain"]) == 5
    # A fit above the restart limit is fitted again from other starts; here it was right already and stays.
    centres.clear()
    encoder.calls = 0
    eager = mri.MriTrust(restart_surface_mm=0.0)
    (restarted,) = mri.predict(volume, encoder, model, bonenet=OracleBoneNet(model, verts, grids), trust=eager)
    assert restarted.extras["bone_fit_restarted"] is True
    assert np.linalg.norm(restarted.joints - joints, axis=1).mean() < 1.5
    again = NumpyPiano(model, 10)(result.theta[None], result.beta[None], result.translation_mm[None]).joints[0]
    np.testing.assert_allclose(again @ result.mirror[:3, :3].T, result.joints, atol=1e-6)


def test_trust_limits_come_from_the_models_manifests(tmp_path) -> None:
    """The committed manifests hold the module's defaults; other models' manifests give their own limits."""
    assert mri.MriTrust.from_manifests() == mri.MriTrust()
    (tmp_path / "manifest.json").write_text(json.dumps({"no_hand_calibration": {"fit_rms_plausible_mm": [5.0, 8.0]}}))
    (tmp_path / "bonenet.json").write_text(json.dumps({"surface_calibration": {
        "bone_surface_max_mm": 1.9, "joint_sigma_mm": [1.0, 2.0, 3.0, 4.0]}}))  # fmt: skip
    trust = mri.MriTrust.from_manifests(tmp_path / "encoder.onnx", tmp_path / "bonenet.onnx")
    assert trust.fit_rms_plausible_mm == (5.0, 8.0) and trust.bone_surface_max_mm == 1.9
    assert trust.joint_sigma_mm == (1.0, 2.0, 3.0, 4.0)
    assert trust.finger_surface_trust_mm == mri.FINGER_SURFACE_TRUST_MM  # not in that manifest: the default
