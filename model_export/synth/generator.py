"""One synthetic hand MRI sample from a seed: hand parameters -> posed bones -> tissue -> scanner image.

Pipeline (all numpy/scipy, single-threaded):

1. hand: side, beta, finger pose within joint limits, global orientation, position in the magnet;
   PIANO forward pass (root joint ``trans`` in the layer frame; left hands mirrored in x afterwards);
2. acquisition: FOV, matrix, voxel sizes and an oblique affine planned around the hand (sometimes short);
3. rendering grid: isotropic, aligned with the acquisition axes, covering the hand's envelope; bones
   rasterised there with :func:`piano.io.labels.rasterize_bones`, tissue classes from distance transforms;
4. image formation onto the output grid (the acquisition grid, or a world-aligned training grid):
   PSF blur / partial volume, optional support pad, bias field, Rician noise, gamma, gain, int16;
5. labels: the bones rasterised directly on the output grid (exact voxel-centre test).

Random streams are split per stage from ``SeedSequence([seed, shifted])``: the same seed gives the same
hand and acquisition on the scanner grid and on the training grid.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export.synth import forearm, poses, scanner, tissue
from model_export.synth.config import SynthConfig
from piano import anatomy
from piano.errors import NoHandFoundError
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import N_BONES, PianoModel, load_demo_poses
from piano.mri import pipeline as mri
from piano.rotations import axis_angle_to_matrix

MIRROR = np.diag([-1.0, 1.0, 1.0])
# Hand centre placement around the magnet isocentre (mm, uniform per axis).
_PLACEMENT_MM = 60.0
_SUPPORT_PROB = 0.3
_FOREARM_PROB = 0.9


@dataclass(frozen=True, eq=False)
class Sample:
    """A synthetic MRI volume with its ground truth.

    Attributes:
        volume: int16 image and its affine (voxel -> world RAS mm).
        labels: uint8 ``[I, J, K]`` on the same grid: 0 background, bone id + 1 (1..20). For training
            grids, zero outside the simulated FOV (where the image holds its 1st percentile, as the
            preprocessing pads).
        theta: ``[20, 3]`` axis-angle (row 0 the global rotation in the layer frame).
        beta: ``[n_shape]``.
        trans: ``[3]`` root (carpal) joint position in the layer frame (mm), before ``world_from_layer``.
        world_from_layer: ``4x4`` layer output (right-hand PIANO frame, mm) -> world; for left hands the
            x-mirror ``diag(-1, 1, 1)`` (determinant < 0). So ``joints_world = layer joints @ M[:3,:3].T + M[:3,3]``.
        side: ``"right"`` or ``"left"``.
        joints_world: ``[25, 3]`` mm.  vertices_world: ``[3345, 3]`` mm.
        seed, shifted: what generated it.
        fov_cut: some bone vertices lie outside the acquired FOV.
        fov_mask: training grids only, bool ``[I, J, K]``: inside the simulated acquisition FOV.
        acquisition_shape, acquisition_affine, psf_fwhm_mm: the simulated scanner acquisition.
        forearm_bones: the distal radius and ulna drawn into the image (world mm), which ``labels`` leaves out.
        meta: JSON-friendly record of every drawn imaging parameter.
    """

    volume: Volume
    labels: np.ndarray
    theta: np.ndarray
    beta: np.ndarray
    trans: np.ndarray
    world_from_layer: np.ndarray
    side: str
    joints_world: np.ndarray
    vertices_world: np.ndarray
    seed: int
    shifted: bool
    fov_cut: bool
    fov_mask: np.ndarray | None
    acquisition_shape: tuple[int, int, int]
    acquisition_affine: np.ndarray
    psf_fwhm_mm: np.ndarray
    meta: dict = field(default_factory=dict)
    forearm_bones: tuple[forearm.Capsule, ...] = ()


@dataclass(frozen=True, eq=False)
class _Context:
    model: PianoModel
    layer: NumpyPiano
    frames: np.ndarray
    demo_angles: np.ndarray
    radii: np.ndarray
    palm_rest: np.ndarray  # [20, 3] palmar direction of each bone in the rest pose
    parent_bone: np.ndarray  # [20] parent bone (-1 for the carpal bone)
    carpal_vertices: np.ndarray  # vertex indices of the carpal bone
    wrist_to_met3_mm: float  # mean-shape distance root joint -> met3 base (hand size reference)


@functools.cache
def _context(model_path: str | None) -> _Context:
    model = PianoModel.load(model_path)
    frames = anatomy.bone_frames(model)
    rest_joints = model.joint_regressor @ model.template
    demo = load_demo_poses(None if model_path is None else Path(model_path).with_name("demo_pose.pkl"))
    demo_angles = anatomy.theta_to_angles(frames, demo)
    palm_rest = -frames[:, :, 1]  # the abduction column is the dorsal direction
    palm_rest[0] = palm_rest[model.bone_names.index("met3")]
    parent_bone = np.array(
        [-1] + [int(model.joint_bone[model.parents[model.bone_joint[b]]]) for b in range(1, N_BONES)]
    )
    return _Context(
        model=model,
        layer=NumpyPiano(model, n_shape=10),
        frames=frames,
        demo_angles=demo_angles,
        radii=np.concatenate([tissue.bone_radii(model.bone_names), [tissue.FOREARM_RADIUS_MM] * 2]),
        palm_rest=palm_rest,
        parent_bone=parent_bone,
        carpal_vertices=np.flatnonzero(model.vertex_bone == 0),
        wrist_to_met3_mm=float(np.linalg.norm(rest_joints[10] - rest_joints[0])),
    )


def load_context(model_path: str | None = None) -> _Context:
    """The model and derived tables (cached); ``model_path`` defaults to ``$PIANO_MODEL`` / the cache."""
    return _context(model_path)


def bone_rotations(theta: np.ndarray, parent_bone: np.ndarray) -> np.ndarray:
    """``[20, 3, 3]`` world (layer-frame) rotation of each bone: composed along the kinematic chain."""
    local = axis_angle_to_matrix(np.asarray(theta, dtype=np.float64))
    out = np.empty_like(local)
    for b in range(N_BONES):  # parents precede children in bone order
        out[b] = local[b] if parent_bone[b] < 0 else out[parent_bone[b]] @ local[b]
    return out


def _rng_streams(seed: int, shifted: bool) -> list[np.random.Generator]:
    seq = np.random.SeedSequence([int(seed), int(shifted)])
    return [np.random.default_rng(s) for s in seq.spawn(6)]


def _render_grid(
    acq: scanner.Acquisition, bounds: list[scanner.Grid], points: np.ndarray, spacing: float, margin: float
) -> scanner.Grid:
    """Isotropic grid along the acquisition axes covering the points plus ``margin`` (mm) within every grid
    of ``bounds`` (plus the same margin)."""
    axes = acq.grid.axes
    proj = points @ axes
    lo = proj.min(axis=0) - margin
    hi = proj.max(axis=0) + margin

    def box(grid: scanner.Grid) -> tuple[np.ndarray, np.ndarray]:
        corners = np.array(np.meshgrid(*[[-0.5, s - 0.5] for s in grid.shape], indexing="ij")).reshape(3, -1).T
        p = (corners @ grid.affine[:3, :3].T + grid.affine[:3, 3]) @ axes
        return p.min(axis=0), p.max(axis=0)

    for grid in bounds:
        g_lo, g_hi = box(grid)
        lo = np.maximum(lo, g_lo - margin)
        hi = np.minimum(hi, g_hi + margin)
    hi = np.maximum(hi, lo + spacing)
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing).astype(int) + 1)
    return scanner.make_grid(axes, np.full(3, spacing), shape, axes @ ((lo + hi) / 2))


def _fov_mask(grid: scanner.Grid, fov: scanner.Grid) -> np.ndarray:
    """Voxels of ``grid`` whose centres lie inside the voxel box of ``fov``."""
    to_fov = np.linalg.inv(fov.affine)
    mask = np.ones(grid.shape, dtype=bool)
    for a in range(3):
        idx = _linear_on_grid(grid, to_fov[a, :3], float(to_fov[a, 3]))  # fov index a of every voxel
        mask &= (idx >= -0.5) & (idx <= fov.shape[a] - 0.5)
    return mask


def _find_hand_centre(
    image: np.ndarray, render: scanner.Grid, fov: scanner.Grid, background: float, fallback: np.ndarray
) -> np.ndarray:
    """:func:`piano.mri.find_hand` on the rendered tissue image restricted to the FOV (``fallback`` if none)."""
    shown = np.where(_fov_mask(render, fov), image, np.float32(background))
    try:
        return mri.find_hand(Volume(shown, render.affine)).center
    except NoHandFoundError:
        return fallback


def _linear_on_grid(grid: scanner.Grid, coef: np.ndarray, const: float) -> np.ndarray:
    """``coef . (affine @ ijk)`` + const on every voxel, built from three broadcast 1D ramps."""
    lin = coef @ grid.affine[:3, :3]
    total = np.float32(coef @ grid.affine[:3, 3] + const)
    ramps = [np.arange(n, dtype=np.float32) * np.float32(lin[a]) for a, n in enumerate(grid.shape)]
    return total + ramps[0][:, None, None] + ramps[1][None, :, None] + ramps[2][None, None, :]


def generate_sample(seed: int, cfg: SynthConfig | None = None, model_path: str | None = None) -> Sample:
    """Generate one sample, deterministic in ``(seed, cfg)``.

    Args:
        seed: any non-negative integer.
        cfg: what to generate (:class:`SynthConfig`); default training ranges on a scanner grid.
        model_path: PIANO model file (default ``$PIANO_MODEL`` / the user cache).
    """
    cfg = cfg or SynthConfig()
    ctx = _context(model_path)
    ranges = cfg.ranges
    r_hand, r_acq, r_tissue, r_image, r_noise, r_fore = _rng_streams(seed, cfg.shifted)

    # 1. Hand.
    side = "left" if r_hand.random() < cfg.left_prob else "right"
    beta = poses.sample_beta(r_hand, ranges, cfg.n_shape)
    rotation = poses.sample_rotation(r_hand, cfg.uniform_rotation_prob, cfg.max_tilt_deg)
    theta = poses.sample_theta(r_hand, ctx.model, ctx.frames, ctx.demo_angles, ranges, rotation)
    centre_world = r_hand.uniform(-_PLACEMENT_MM, _PLACEMENT_MM, size=3)
    beta10 = np.zeros(10)
    beta10[: cfg.n_shape] = beta
    posed = ctx.layer(theta[None], beta10[None])
    mirror = MIRROR if side == "left" else np.eye(3)
    shift = mirror @ centre_world - posed.vertices[0].mean(axis=0)
    verts_layer = posed.vertices[0] + shift
    joints_layer = posed.joints[0] + shift
    trans = joints_layer[0].copy()
    world_from_layer = np.eye(4)
    world_from_layer[:3, :3] = mirror
    verts_world = verts_layer @ mirror.T
    joints_world = joints_layer @ mirror.T
    palm_world = np.einsum("bij,bj->bi", bone_rotations(theta, ctx.parent_bone), ctx.palm_rest) @ mirror.T

    # 2. Acquisition (planned for the hand) and the distal forearm.
    acq = scanner.plan_acquisition(r_acq, verts_world, cfg)
    jitter = r_acq.normal(scale=cfg.train_center_jitter_mm, size=3)
    capsules: list[forearm.Capsule] = []
    if r_fore.random() < _FOREARM_PROB:
        size = float(np.linalg.norm(joints_world[10] - joints_world[0])) / ctx.wrist_to_met3_mm
        capsules = forearm.forearm_capsules(r_fore, joints_world, verts_world[ctx.carpal_vertices], size)
    extent = np.concatenate([verts_world, forearm.capsule_points(capsules)]) if capsules else verts_world
    if cfg.grid == "training":
        fine = cfg.work_spacing_mm or 1.5
        coarse = cfg.soft_spacing_mm or 2.0
        visible = acq.grid.contains(verts_world)
        seen = verts_world[visible] if visible.any() else verts_world
        box_centre = (seen.min(axis=0) + seen.max(axis=0)) / 2
        reach = cfg.train_spacing_mm * np.array(cfg.train_shape) + 60.0  # where the training grid can land
        bounds = [acq.grid, scanner.make_grid(np.eye(3), reach / 8, (8, 8, 8), box_centre)]
    else:
        fine = cfg.work_spacing_mm or float(np.clip(acq.grid.spacing[0], 0.5, 1.0))
        coarse = cfg.soft_spacing_mm or float(np.clip(2.0 * fine, 1.0, 1.5))
        bounds = [acq.grid]

    # 3. Tissue: soft tissue on a coarse grid over the hand, bone interiors on a fine grid over the bones.
    # The image is (soft image) + (bone image - inner soft level) on bone voxels; both are linear in what
    # the scanner does next, so each grid is resampled to the output on its own.
    psf_margin = 3.0 * float(acq.psf_fwhm_mm.max()) / 2.3548
    params = tissue.sample_tissue(r_tissue, ranges)
    # Thick envelopes need room (up to 1.25x the margin covers itself, as generator 1.2.0 had it).
    envelope_mm = scanner.ENVELOPE_MARGIN_MM * max(1.0, params.radius_scale / 1.25)
    soft = _render_grid(acq, bounds, extent, coarse, envelope_mm + psf_margin + 2 * coarse)
    hard = _render_grid(acq, bounds, extent, fine, psf_margin + 3 * fine)
    palm_ext = np.concatenate([palm_world, palm_world[[0, 0]]])
    labels_soft = rasterize_bones(ctx.model, verts_world, soft.shape, soft.affine)
    forearm.rasterize_capsules(labels_soft, soft, capsules)
    classes = tissue.tissue_classes(labels_soft, coarse, soft.axes, palm_ext, ctx.radii, params, r_tissue)
    classes[labels_soft > 0] = tissue.MUSCLE  # bone interiors come from the fine grid
    del labels_soft
    image_soft = tissue.intensities(classes, params, r_tissue, coarse)
    del classes
    labels_hard = rasterize_bones(ctx.model, verts_world, hard.shape, hard.affine)
    forearm.rasterize_capsules(labels_hard, hard, capsules)
    classes = tissue.bone_classes(labels_hard, fine, params.cortex_mm)
    del labels_hard
    image_bone = tissue.intensities(classes, params, r_tissue, fine)
    image_bone -= np.float32(params.means[tissue.MUSCLE])
    image_bone[classes == tissue.BACKGROUND] = 0.0
    del classes
    background = np.float32(params.means[tissue.BACKGROUND])
    if cfg.grid == "training":
        # Centred where the preprocessing would find the hand (piano.mri.find_hand on what the FOV shows).
        centre = _find_hand_centre(image_soft, soft, acq.grid, background, box_centre)
        if cfg.train_center_on_bone:
            centre = seen[int(r_acq.integers(len(seen)))]
        out_grid = scanner.make_grid(np.eye(3), np.full(3, cfg.train_spacing_mm), cfg.train_shape, centre + jitter)
    else:
        out_grid = acq.grid

    # 4. Image formation on the output grid.
    psf_sigma = acq.psf_fwhm_mm / 2.3548
    image = scanner.resample(image_soft - background, soft, out_grid, psf_sigma, acq.grid.axes)
    image += scanner.resample(image_bone, hard, out_grid, psf_sigma, acq.grid.axes)
    del image_soft, image_bone
    image += background
    support = None
    if r_image.random() < _SUPPORT_PROB:
        normal = r_image.normal(size=3)
        normal /= np.linalg.norm(normal)
        offset = float((extent @ normal).max()) + r_image.uniform(24.0, 40.0)
        level = params.means[tissue.SUPPORT]
        image[_linear_on_grid(out_grid, normal, -offset) > 0] = np.float32(level)
        support = {"normal": normal.tolist(), "offset_mm": offset, "level": level}
    bias_amp = float(r_image.uniform(*ranges.bias))
    image *= np.exp(np.float32(bias_amp) * scanner.smooth_field(r_image, out_grid.shape, 4))
    ref = float(max(params.means))
    noise_1mm = float(r_image.uniform(*ranges.noise))
    # Thermal noise per voxel grows as the voxel shrinks (SNR ~ voxel volume at equal scan time).
    acq_voxel_ml = float(np.prod(acq.grid.spacing))
    noise_frac = min(noise_1mm / np.sqrt(acq_voxel_ml), 0.3)
    sigma = noise_frac
    if cfg.grid == "training":
        # The preprocessing box-averages acquisition voxels into the training spacing (piano.mri.pipeline.resample):
        # the noise of that many voxels averages down.
        sigma /= np.sqrt(scanner.box_factors(acq.grid.spacing, cfg.train_spacing_mm).prod())
    image = scanner.rician(r_noise, image, sigma * ref)
    gamma = float(np.exp(r_image.normal(scale=0.2)))
    image = np.power(np.maximum(image / np.float32(ref), 0.0), np.float32(gamma)) * np.float32(ref)
    gain = float(np.exp(r_image.uniform(np.log(300.0), np.log(3000.0))))
    data = scanner.to_int16(image / np.float32(ref), gain)
    del image

    # 5. Labels on the output grid.
    labels = rasterize_bones(ctx.model, verts_world, out_grid.shape, out_grid.affine)
    fov_mask = None
    if cfg.grid == "training":
        fov_mask = _fov_mask(out_grid, acq.grid)
        # As piano.mri.pipeline.resample pads outside the input: with the input's 1st percentile (its background).
        data[~fov_mask] = np.percentile(data[fov_mask], 1) if fov_mask.any() else 0
        labels[~fov_mask] = 0
    fov_cut = bool(not acq.grid.contains(verts_world).all())

    meta = {
        "side": side,
        "contrast": params.contrast,
        "tissue": params.to_dict(),
        "bias_amplitude": bias_amp,
        "noise_1mm3": noise_1mm,
        "noise_fraction": noise_frac,
        "noise_fraction_output": sigma,
        "gamma": gamma,
        "gain": gain,
        "support": support,
        "acquisition_spacing_mm": acq.grid.spacing.tolist(),
        "acquisition_shape": list(acq.grid.shape),
        "psf_fwhm_mm": acq.psf_fwhm_mm.tolist(),
        "planned_cut": acq.planned_cut,
        "render_spacing_mm": {"soft": coarse, "bone": fine},
        "render_shape": {"soft": list(soft.shape), "bone": list(hard.shape)},
        "limit_excess_deg": poses.limit_violation(ctx.model, ctx.frames, theta),
    }
    return Sample(
        volume=Volume(data, out_grid.affine),
        labels=labels,
        theta=theta,
        beta=beta,
        trans=trans,
        world_from_layer=world_from_layer,
        side=side,
        joints_world=joints_world,
        vertices_world=verts_world,
        seed=int(seed),
        shifted=cfg.shifted,
        fov_cut=fov_cut,
        fov_mask=fov_mask,
        acquisition_shape=acq.grid.shape,
        acquisition_affine=acq.grid.affine,
        psf_fwhm_mm=acq.psf_fwhm_mm,
        meta=meta,
        forearm_bones=tuple(capsules),
    )
