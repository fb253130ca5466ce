"""The implicit EKF: the textbook Kalman filter when h is linear; class and procedures agree."""
import numpy as np

from tracker_node.ekf import ImplicitEKF, constant_velocity, predict, update_implicit


def test_linear_case_is_the_kalman_filter():
    rng = np.random.default_rng(0)
    n, m = 4, 7
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    x = rng.normal(size=n)
    C = rng.normal(size=(m, n))
    z = rng.normal(size=m)
    R = rng.uniform(0.5, 2, m)
    # implicit form: h(x, z) = C x - z = 0
    x1, P1, K1 = update_implicit(x, P, C @ x - z, C, R)
    S = C @ P @ C.T + np.diag(R)
    K = P @ C.T @ np.linalg.inv(S)
    np.testing.assert_allclose(K1, K, atol=1e-10)
    np.testing.assert_allclose(x1, x + K @ (z - C @ x), atol=1e-10)
    np.testing.assert_allclose(P1, P - K @ C @ P, atol=1e-10)  # eq. A.25


def test_constant_velocity_and_class():
    F, Q = constant_velocity(4, 0.1, 2.0)
    x = np.r_[np.zeros(4), np.ones(4)]
    np.testing.assert_allclose((F @ x)[:4], 0.1)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    f = ImplicitEKF(8)
    f.F, f.Q, f.x, f.P = F, Q, x.copy(), np.eye(8)
    f.predict()
    xp, Pp = predict(x, np.eye(8), F, Q)
    np.testing.assert_allclose(f.x, xp)
    np.testing.assert_allclose(f.P, Pp)
    C = np.zeros((4, 8))
    C[:, :4] = np.eye(4)
    target = np.full(4, 0.5)
    f.update(lambda s: (C @ s - target, C), np.full(4, 1e-6), iterations=2)
    np.testing.assert_allclose(f.x[:4], target, atol=1e-4)
    np.testing.assert_allclose(f.x_post, f.x)
