import numpy as np
import pytest

from piano.anatomy import theta_to_angles
from piano.errors import InvalidInputError
from piano.fitting import Fitter, Priors
from piano.lbs import NumpyPiano


@pytest.fixture(scope="module")
def fitter(model):
    return Fitter(model)


def _hand(model, demo_poses, k, seed):
    rng = np.random.default_rng(seed)
    theta = demo_poses[k].copy()
    theta[0] = rng.normal(scale=0.8, size=3)
    beta = rng.normal(scale=150, size=10)
    trans = rng.uniform(-50, 50, size=3)
    out = NumpyPiano(model)(theta[None], beta[None], trans[None])
    return theta, beta, trans, out.joints[0], out.vertices[0]


def test_recovers_joints_from_noisy_targets(model, demo_poses, fitter):
    errors = []
    for k in range(3):
        _, _, _, joints, vertices = _hand(model, demo_poses, k, seed=k)
        noisy = joints + np.random.default_rng(100 + k).normal(scale=1.0, size=joints.shape)
        result = fitter.fit_joints(noisy)
        errors.append(np.linalg.norm(result.joints - joints, axis=1).mean())
        assert np.linalg.norm(result.vertices - vertices, axis=1).mean() < 3.0
    assert np.mean(errors) < 1.5  # mm, with 1 mm noise per coordinate


def test_result_is_self_consistent(model, demo_poses, fitter):
    _, _, _, joints, _ = _hand(model, demo_poses, 5, seed=5)
    result = fitter.fit_joints(joints)
    again = NumpyPiano(model)(result.theta[None], result.beta[None], result.trans[None])
    assert np.allclose(again.joints[0], result.joints) and np.allclose(again.vertices[0], result.vertices)


def test_ignored_joints_do_not_pull(model, demo_poses, fitter):
    _, _, _, joints, _ = _hand(model, demo_poses, 2, seed=9)
    corrupted = joints.copy()
    tips = [i for i, n in enumerate(model.joint_names) if n.endswith("_end")]
    corrupted[tips] += 80.0
    weights = np.ones(25)
    weights[tips] = 0.0
    result = fitter.fit_joints(corrupted, weights)
    others = np.setdiff1d(np.arange(25), tips)
    assert np.linalg.norm(result.joints[others] - joints[others], axis=1).mean() < 1.0


def test_priors_keep_pose_anatomical(model, fitter):
    # A fingertip target bent backwards by 90 degrees cannot be reached inside the joint limits.
    rest = NumpyPiano(model)(np.zeros((1, 20, 3))).joints[0]
    target = rest.copy()
    tip = model.joint_names.index("dis3_end")
    target[tip] = rest[tip - 1] + np.array([0.0, 15.0, 0.0])
    result = fitter.fit_joints(target)
    from piano.anatomy import joint_limits_deg, limit_excess, theta_to_angles

    excess = limit_excess(theta_to_angles(fitter.frames, result.theta), joint_limits_deg(model))
    assert np.degrees(excess).max() < 10.0


def test_bad_targets(fitter):
    with pytest.raises(InvalidInputError):
        fitter.fit_joints(np.zeros((24, 3)))
    with pytest.raises(InvalidInputError):
        fitter.fit_joints(np.full((25, 3), np.nan))


def test_beta_pulled_toward_its_initial_estimate_when_asked(model):
    """With no data term, beta settles between the prior mean (0) and the initial beta, by the weights."""
    beta0 = np.linspace(-300.0, 300.0, 10)

    def no_data(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.zeros((len(th), 1))

    plain = Fitter(model).fit_parameters(no_data, beta=beta0)
    pulled = Fitter(model, priors=Priors(init_beta_weight=2.0)).fit_parameters(no_data, beta=beta0)
    assert np.allclose(plain.beta, 0.0, atol=1e-3)
    assert np.allclose(pulled.beta, beta0 * 4.0 / 5.0, atol=1e-3)  # minimises (b/s)^2 + 2^2 (b/s - b0/s)^2


def test_a_data_term_with_its_own_linearisation_fits_as_by_differences(model, demo_poses, fitter):
    """``derivative`` replaces the data term's share of the finite-difference pass and nothing else: a
    linearisation that equals the differences gives the same fit (priors included)."""
    _, _, _, joints, _ = _hand(model, demo_poses, 1, seed=7)
    target = joints + np.random.default_rng(8).normal(scale=1.0, size=joints.shape)
    calls = []

    def data(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (fitter.layer(th, b, t, with_vertices=False).joints - target).reshape(len(th), -1)

    def derivative(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
        calls.append(len(th))
        return data(th[1:], b[1:], t[1:]) - data(th[:1], b[:1], t[:1])

    kwargs = {"trans": target[0], "max_iter": 20}
    by_differences = fitter.fit_parameters(data, **kwargs)
    linearised = fitter.fit_parameters(data, derivative=derivative, **kwargs)
    assert calls and all(n == 1 + 73 for n in calls)  # 3 + 57 angles + 10 beta + 3 translation
    np.testing.assert_allclose(linearised.joints, by_differences.joints, atol=1e-6)
    assert np.linalg.norm(linearised.joints - joints, axis=1).mean() < 2.0  # 1 mm noise per coordinate


def test_beta_prior_spread_per_component(model):
    """A per-component ``beta_sigma`` scales each component's prior: with data pulling every component to the
    same value, the tighter components give way more."""
    sigma = (400.0, 200.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0)
    fitter = Fitter(model, priors=Priors(beta_sigma=sigma))
    np.testing.assert_allclose(fitter.beta_sigma, sigma)

    def pull_to_300(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (b - 300.0) / 100.0  # each component: data sigma 100 around 300

    fit = fitter.fit_parameters(pull_to_300, max_iter=20)
    expected = 300.0 * np.array(sigma) ** 2 / (np.array(sigma) ** 2 + 100.0**2)  # Gaussian posterior mean
    np.testing.assert_allclose(fit.beta, expected, rtol=1e-3)
    with pytest.raises(InvalidInputError):
        Fitter(model, priors=Priors(beta_sigma=(300.0, 200.0)))
    with pytest.raises(InvalidInputError):
        Fitter(model, priors=Priors(beta_sigma=0.0))


def test_pose_prior_pulls_unobserved_angles_to_the_hands_distribution(model):
    """With no data the pose prior takes any start to a pose of the curl family (zero residual), and the
    objective's residual is the fit's: data first, then the priors."""
    fitter = Fitter(model, priors=Priors(pose_weight=1.0, init_weight=0.0))
    start = np.random.default_rng(3).normal(scale=0.3, size=(20, 3))

    def no_data(th: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.zeros((len(th), 2))

    fit = fitter.fit_parameters(no_data, theta=start, max_iter=30)
    angles = theta_to_angles(fitter.frames, fit.theta)
    assert np.abs(fitter.pose_prior.residual(angles)).max() < 1e-3
    problem = fitter.objective(no_data, theta=fit.theta, beta=fit.beta, trans=fit.trans)
    r = problem.residuals(problem.x0[None])[0]
    assert problem.n_data == 2 and r.shape == (2 + 10 + 57 + 57 + 57,)
    theta, beta, trans, _ = problem.unpack(problem.x0[None])
    np.testing.assert_allclose(trans[0], fit.trans, atol=1e-9)
    np.testing.assert_allclose(theta[0], fit.theta, atol=1e-9)
    np.testing.assert_allclose(beta[0], fit.beta, atol=1e-9)
