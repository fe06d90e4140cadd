"""Least-squares refinement of beta, theta and translation with anatomical priors (numpy + scipy, no torch).

The unknowns are the global rotation (axis-angle), the anatomical angles of bones 1..19 (see
:mod:`piano.anatomy`), beta and the root-joint translation. The data term is any residual function of the
posed joints (and, when asked for, vertices); the priors are

* ``beta / beta_sigma``: PIANO's file has no shape variances, so the spread is a setting (hundreds: one unit
  of beta moves a vertex by at most 0.02 mm for beta0 and 0.03 mm for the next nine, measured on the official
  file in ``tests/piano/test_model.py``),
* joint limits: a penalty on how far each anatomical angle leaves its range (per radian),
* a weak pull of the anatomical angles toward the initial estimate (keeps poorly observed bones stable), and
  optionally of beta toward the initial beta (when that comes from a learned estimate),
* optionally the pose prior of :class:`piano.anatomy.PosePrior` (the synthetic hands' pose distribution,
  whitened): with a data term whitened by its noise (as in the RGB path) the fit is then the maximum a
  posteriori hand.

The solver is a plain Levenberg-Marquardt loop. Its Jacobian is taken by forward differences in one
batched forward pass of the layer per iteration (the joints-only forward makes this cheap): a hand takes
about ten iterations of one batched pass plus a 73x73 solve. A data term that can say how it changes along
each parameter more cheaply than by evaluating itself there (see :data:`ParamDerivative`) replaces its part
of that pass. (SciPy's TRF with Jacobian scaling was ~10x
slower here and sometimes stopped far from the minimum.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from piano.anatomy import PosePrior, angles_to_theta, bone_frames, joint_limits_deg, limit_excess, theta_to_angles
from piano.errors import InvalidInputError
from piano.lbs import NumpyPiano
from piano.model import N_BONES, N_JOINTS, PianoModel

JACOBIAN_STEP = 1e-6  # forward-difference step of the packed parameters (radians, beta sigmas, mm)

Residual = Callable[[np.ndarray, np.ndarray | None], np.ndarray]
"""``residual(joints [B,25,3], vertices [B,3345,3] or None) -> [B, R]`` in mm (or any consistent unit)."""

ParamResidual = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``residual(theta [B,20,3], beta [B,n], trans [B,3]) -> [B, R]``: for data terms that pose the hand their own way."""

ParamDerivative = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``derivative(theta [1+P,20,3], beta [1+P,n], trans [1+P,3]) -> [P, R]``: the change of a
:data:`ParamResidual` from row 0 to each other row, to first order (rows 1.. are row 0 moved by a tiny step
along one parameter each). For data terms whose linearisation is cheaper than evaluating them at every row."""


@dataclass(frozen=True)
class Priors:
    """Weights of the prior terms, relative to a data residual in millimetres."""

    beta_sigma: float | tuple[float, ...] = 300.0  # one spread for all components, or one per component
    beta_weight: float = 1.0
    limit_weight: float = 100.0  # per radian outside the range: 10 degrees out costs like ~17 mm
    init_weight: float = 2.0  # per radian away from the initial anatomical angles
    init_beta_weight: float = 0.0  # per beta_sigma away from the initial beta
    pose_weight: float = 0.0  # on the whitened piano.anatomy.PosePrior residual (1: that distribution as is)


@dataclass(frozen=True)
class FitResult:
    """The refined hand. ``joints`` and ``vertices`` are the layer's output for these parameters."""

    theta: np.ndarray  # [20, 3]
    beta: np.ndarray  # [n_shape]
    trans: np.ndarray  # [3] root joint position
    joints: np.ndarray  # [25, 3]
    vertices: np.ndarray  # [3345, 3]
    data_rms: float  # root mean square of the data residual at the solution
    iterations: int


class Fitter:
    """Reusable fitter for one model and shape size (precomputes the layer and anatomical frames)."""

    def __init__(self, model: PianoModel, n_shape: int = 10, priors: Priors | None = None) -> None:
        self.model = model
        self.n_shape = n_shape
        self.layer = NumpyPiano(model, n_shape)
        self.frames = bone_frames(model)
        self.limits = joint_limits_deg(model)
        self.priors = priors or Priors()
        self.pose_prior = PosePrior(self.limits)
        sigma = np.asarray(self.priors.beta_sigma, dtype=np.float64)
        if sigma.ndim > 1 or sigma.size not in (1, n_shape) or not np.all(sigma > 0):
            raise InvalidInputError(f"beta_sigma must be positive, 1 or {n_shape} values: {self.priors.beta_sigma}")
        self.beta_sigma = np.broadcast_to(sigma, (n_shape,)).copy()  # [n_shape]

    def fit(
        self,
        residual: Residual,
        *,
        theta: np.ndarray | None = None,
        beta: np.ndarray | None = None,
        trans: np.ndarray | None = None,
        needs_vertices: bool = False,
        fit_shape: bool = True,
        max_iter: int = 30,
    ) -> FitResult:
        """Minimise ``residual`` plus the priors, starting from ``theta``/``beta``/``trans`` (default: rest pose)."""
        data = self.posed(residual, needs_vertices)
        return self.fit_parameters(data, theta=theta, beta=beta, trans=trans, fit_shape=fit_shape, max_iter=max_iter)

    def posed(self, residual: Residual, needs_vertices: bool = False, keep: list | None = None) -> ParamResidual:
        """``residual`` of the posed joints (and vertices) as a residual of the parameters; ``keep`` collects
        each pass's joints ``[B, 25, 3]``."""

        def data(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
            out = self.layer(th, b, t, with_vertices=needs_vertices)
            if keep is not None:
                keep.append(out.joints)
            return np.asarray(residual(out.joints, out.vertices), dtype=np.float64)

        return data

    def joint_covariance(self, residual: Residual, fit: FitResult, needs_vertices: bool = False) -> np.ndarray:
        """Posterior covariance ``[25, 3, 3]`` (mm^2) of each joint at the solution ``fit`` of ``residual``.

        The Laplace approximation: the inverse Gauss-Newton Hessian of the whole residual (data and priors)
        at ``fit``, carried to the joints through their Jacobian. It is the joints' uncertainty when the data
        residual is whitened (each entry a standard normal at the truth, as :mod:`piano.rgb.fit`'s is)
        and the priors are the hands' distribution; otherwise only its shape means something.
        """
        joints: list[np.ndarray] = []  # the Jacobian's pass poses the joints too: take their differences from it
        problem = self.objective(self.posed(residual, needs_vertices, keep=joints), theta=fit.theta, beta=fit.beta,
                                 trans=fit.trans)  # fmt: skip
        jac_r = problem.jacobian()  # [R, P]
        posed = joints[-1].reshape(len(joints[-1]), -1)
        jac_j = (posed[1:] - posed[0]).T / JACOBIAN_STEP  # [75, P]
        hessian = jac_r.T @ jac_r + 1e-9 * np.eye(problem.x0.size)
        cov = jac_j @ np.linalg.solve(hessian, jac_j.T)  # [75, 75]
        idx = np.arange(N_JOINTS * 3).reshape(N_JOINTS, 3)
        return cov[idx[:, :, None], idx[:, None, :]]

    def fit_parameters(
        self,
        residual: ParamResidual,
        *,
        theta: np.ndarray | None = None,
        beta: np.ndarray | None = None,
        trans: np.ndarray | None = None,
        fit_shape: bool = True,
        max_iter: int = 30,
        derivative: ParamDerivative | None = None,
    ) -> FitResult:
        """As :meth:`fit`, for a data term computed from the parameters themselves (see :data:`ParamResidual`);
        ``derivative``: its linearisation (:data:`ParamDerivative`) for the Jacobian, instead of evaluating
        ``residual`` at every parameter step."""
        problem = self.objective(residual, theta=theta, beta=beta, trans=trans, fit_shape=fit_shape,
                                 derivative=derivative)  # fmt: skip
        differences = problem.differences if derivative else None
        x, r, iterations = _levenberg_marquardt(problem.residuals, problem.x0, problem.free, max_iter, differences)
        th, b, t, _ = problem.unpack(x[None])
        out = self.layer(th, b, t)
        data = r[: problem.n_data]
        return FitResult(
            theta=th[0],
            beta=b[0],
            trans=t[0],
            joints=out.joints[0],
            vertices=out.vertices[0],
            data_rms=float(np.sqrt(np.mean(data**2))) if data.size else 0.0,
            iterations=iterations,
        )

    def objective(
        self,
        residual: ParamResidual,
        *,
        theta: np.ndarray | None = None,
        beta: np.ndarray | None = None,
        trans: np.ndarray | None = None,
        fit_shape: bool = True,
        derivative: ParamDerivative | None = None,
    ) -> Objective:
        """The whole least-squares problem of :meth:`fit_parameters` (data term and priors), to solve or sample."""
        theta0 = np.zeros((N_BONES, 3)) if theta is None else np.asarray(theta, dtype=np.float64).reshape(N_BONES, 3)
        beta0 = np.zeros(self.n_shape) if beta is None else np.asarray(beta, dtype=np.float64).reshape(self.n_shape)
        trans0 = np.zeros(3) if trans is None else np.asarray(trans, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(theta0)) and np.all(np.isfinite(beta0)) and np.all(np.isfinite(trans0))):
            raise InvalidInputError("initial theta, beta and trans must be finite")
        return Objective(self, residual, theta0, beta0, trans0, fit_shape, derivative)

    def fit_joints(self, target: np.ndarray, weights: np.ndarray | None = None, **kwargs: object) -> FitResult:
        """Fit to target joints ``[25, 3]`` mm; ``weights [25]`` (0 ignores a joint, e.g. one outside the FOV)."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (N_JOINTS, 3) or not np.all(np.isfinite(target)):
            raise InvalidInputError(f"target joints must be a finite [{N_JOINTS}, 3] array")
        w = np.ones(N_JOINTS) if weights is None else np.asarray(weights, dtype=np.float64).reshape(N_JOINTS)

        def residual(joints: np.ndarray, _vertices: np.ndarray | None) -> np.ndarray:
            return ((joints - target) * w[:, None]).reshape(joints.shape[0], -1)

        kwargs.setdefault("trans", target[0])
        return self.fit(residual, **kwargs)  # type: ignore[arg-type]


class Objective:
    """A fit's residual vector over packed parameters, data term first, then the priors.

    ``x = (global rotation [3], anatomical angles [57], beta / beta_sigma [n_shape], translation [3])``, one
    row per candidate. When the data term is whitened by its noise (each entry a standard normal at the
    truth) and the priors are the hands' distribution, ``|residuals(x)|^2 / 2`` is the negative log posterior
    up to a constant: what a sampler needs as well as the solver. Built by :meth:`Fitter.objective`.
    """

    def __init__(self, fitter: Fitter, residual: ParamResidual, theta0: np.ndarray, beta0: np.ndarray,
                 trans0: np.ndarray, fit_shape: bool, derivative: ParamDerivative | None) -> None:  # fmt: skip
        self.fitter, self.residual, self.derivative, self.fit_shape = fitter, residual, derivative, fit_shape
        self.angles0 = theta_to_angles(fitter.frames, theta0)
        self.beta0 = beta0
        n_shape = fitter.n_shape
        self.x0 = np.concatenate([theta0[0], self.angles0.ravel(), beta0 / fitter.beta_sigma, trans0])
        self.free = np.ones(self.x0.size, dtype=bool)
        if not fit_shape:
            self.free[60 : 60 + n_shape] = False
        self.n_data = 0  # length of the data part, known after the first evaluation

    def unpack(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows ``[B, P]`` -> (theta ``[B, 20, 3]``, beta ``[B, n_shape]``, trans ``[B, 3]``, angles ``[B, 19, 3]``)."""
        f, n_shape = self.fitter, self.fitter.n_shape
        glob, angles = xs[:, :3], xs[:, 3:60].reshape(len(xs), N_BONES - 1, 3)
        beta = xs[:, 60 : 60 + n_shape] * f.beta_sigma
        return angles_to_theta(f.frames, angles, glob), beta, xs[:, 60 + n_shape :], angles

    def priors(self, xs: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """The prior residuals ``[B, R_prior]`` of rows ``xs`` with anatomical angles ``angles``."""
        f, p, n_shape = self.fitter, self.fitter.priors, self.fitter.n_shape
        scaled_beta = xs[:, 60 : 60 + n_shape]
        prior = [
            p.beta_weight * scaled_beta * (1.0 if self.fit_shape else 0.0),
            p.limit_weight * limit_excess(angles, f.limits).reshape(len(xs), -1),
            p.init_weight * (angles - self.angles0).reshape(len(xs), -1),
        ]
        if p.init_beta_weight and self.fit_shape:
            prior.append(p.init_beta_weight * (scaled_beta - self.beta0 / f.beta_sigma))
        if p.pose_weight:
            prior.append(p.pose_weight * f.pose_prior.residual(angles))
        return np.concatenate(prior, axis=1)

    def jacobian(self) -> np.ndarray:
        """The forward-difference Jacobian ``[R, P]`` of :meth:`residuals` at :attr:`x0`, in one batched pass."""
        batch = np.repeat(self.x0[None], 1 + self.x0.size, axis=0)
        batch[1 + np.arange(self.x0.size), np.arange(self.x0.size)] += JACOBIAN_STEP
        r = self.residuals(batch)
        return (r[1:] - r[0]).T / JACOBIAN_STEP

    def residuals(self, xs: np.ndarray) -> np.ndarray:
        """The whole residual ``[B, R]`` of rows ``xs [B, P]``."""
        th, b, t, angles = self.unpack(xs)
        data = np.asarray(self.residual(th, b, t), dtype=np.float64).reshape(len(xs), -1)
        self.n_data = data.shape[1]
        return np.concatenate([data, self.priors(xs, angles)], axis=1)

    def differences(self, xs: np.ndarray) -> np.ndarray:
        """Change ``[B - 1, R]`` of the residual from row 0 to each other row, the data part from ``derivative``."""
        th, b, t, angles = self.unpack(xs)
        data = np.asarray(self.derivative(th, b, t), dtype=np.float64).reshape(len(xs) - 1, -1)  # type: ignore[misc]
        prior = self.priors(xs, angles)
        return np.concatenate([data, prior[1:] - prior[0]], axis=1)


def _levenberg_marquardt(
    residuals: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    free: np.ndarray,
    max_iter: int,
    differences: Callable[[np.ndarray], np.ndarray] | None = None,
    rel_tol: float = 1e-5,
    step: float = JACOBIAN_STEP,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise ``|residuals(x[None])[0]|^2`` over the ``free`` entries of ``x``; batched forward differences
    (``differences(batch) -> [P, R]``, if given, yields them instead of ``residuals(batch)``)."""
    idx = np.flatnonzero(free)
    r = residuals(x[None])[0]
    cost = float(r @ r)
    lam = 1e-3
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        batch = np.repeat(x[None], 1 + idx.size, axis=0)
        batch[1 + np.arange(idx.size), idx] += step
        jac = (differences(batch) if differences else residuals(batch)[1:] - r).T / step  # [R, P]
        h = jac.T @ jac
        g = jac.T @ r
        damping = np.diag(np.diag(h)) + 1e-9 * np.eye(idx.size)
        for _ in range(10):
            trial = x.copy()
            trial[idx] += np.linalg.solve(h + lam * damping, -g)
            r_new = residuals(trial[None])[0]
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                break
            lam *= 4.0
        else:
            break
        gain = cost - cost_new
        x, r, cost = trial, r_new, cost_new
        lam = max(lam / 3.0, 1e-7)
        if gain < rel_tol * cost:
            break
    return x, r, iterations
