"""The implicit extended Kalman filter of thesis appendix A.3, in textbook notation.

State ``x`` (dim_x,), covariance ``P`` (dim_x, dim_x), transition ``F``,
process noise ``Q``.  The measurement is an implicit constraint
``h(x, y) = 0`` between the state and the (noisy) image data: linearised at
the prior, ``h(x̂⁻, z) ≈ −C (x − x̂⁻) − D v`` (eq. A.37), so ``−h`` plays the
part of the innovation and ``C = ∂h/∂x`` that of the measurement matrix; the
measurement noise enters as ``R = D R_v Dᵀ`` (for the image comparisons of
the tracker D = I and R is the variance of one sample).

The update is computed in information form, ``P⁺ = (P⁻¹ + Cᵀ R⁻¹ C)⁻¹``,
``K = P⁺ Cᵀ R⁻¹``: with 100 measurements and 8 states this inverts 8×8
matrices instead of the 100×100 innovation covariance, and is algebraically
the thesis's eq. A.25 (matrix inversion lemma).  R must be diagonal.

Constant-velocity model of eqs. 2.14-2.15 with a time step ``dt_s``: angles
θ and angular velocities θ̇ (rad/s); ``Q`` is the white-noise-acceleration
covariance of spectral density ``q`` ((rad/s²)²/Hz) per joint.
"""
from __future__ import annotations

import numpy as np


def constant_velocity(n: int, dt_s: float, q: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F`` and ``Q`` (2n, 2n) of n independent constant-velocity joints (eqs. 2.14-2.15)."""
    if n < 1 or not dt_s > 0:
        raise ValueError(f"n must be >= 1 and dt_s > 0, got n={n}, dt_s={dt_s}")
    q = np.broadcast_to(np.asarray(q, float), (n,))
    I = np.eye(n)
    F = np.block([[I, dt_s * I], [np.zeros((n, n)), I]])
    Q = np.block([[np.diag(q) * dt_s ** 3 / 3, np.diag(q) * dt_s ** 2 / 2],
                  [np.diag(q) * dt_s ** 2 / 2, np.diag(q) * dt_s]])
    return F, Q


def predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray):
    """Time update (A.26-A.27): ``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q``."""
    return F @ x, F @ P @ F.T + Q


def update_implicit(x: np.ndarray, P: np.ndarray, h: np.ndarray, C: np.ndarray,
                    R_diag: np.ndarray, x_lin: np.ndarray | None = None):
    """Measurement update of the implicit EKF.

    Parameters
    ----------
    x, P : prior state (dim_x,) and covariance (dim_x, dim_x)
    h : (dim_z,) ndarray
        Implicit measurement residual ``h(x_lin, z)`` (0 for a perfect fit).
    C : (dim_z, dim_x) ndarray
        ``∂h/∂x`` at ``x_lin``.
    R_diag : (dim_z,) ndarray
        Diagonal of R.
    x_lin : (dim_x,) ndarray, optional
        Linearisation point when it is not the prior (iterated EKF):
        the innovation becomes ``−h − C (x − x_lin)``.

    Returns
    -------
    x_post, P_post, K
    """
    Rinv = 1.0 / np.asarray(R_diag, float)
    CtRi = C.T * Rinv  # (dim_x, dim_z)
    info = np.linalg.inv(P) + CtRi @ C
    P_post = np.linalg.inv(info)
    P_post = 0.5 * (P_post + P_post.T)
    K = P_post @ CtRi
    innov = -h if x_lin is None else -h - C @ (x - x_lin)
    return x + K @ innov, P_post, K


class ImplicitEKF:
    """A thin stateful wrapper: ``x``, ``P``, ``F``, ``Q`` and prior/posterior snapshots.

    Attributes
    ----------
    x : (dim_x,) ndarray
    P : (dim_x, dim_x) ndarray
    F, Q : (dim_x, dim_x) ndarray
    x_prior, P_prior, x_post, P_post : snapshots of the last predict/update
    """

    def __init__(self, dim_x: int):
        if dim_x < 1:
            raise ValueError("dim_x must be 1 or greater")
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.zeros((dim_x, dim_x))
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()
        self.x_post, self.P_post = self.x.copy(), self.P.copy()

    def predict(self) -> None:
        self.x, self.P = predict(self.x, self.P, self.F, self.Q)
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()

    def update(self, hx, R_diag, iterations: int = 1) -> None:
        """Update with ``hx(x) -> (h, C)``, the implicit residual and its Jacobian at x.

        ``iterations > 1`` re-linearises at the new estimate (iterated EKF).
        """
        x0, P0 = self.x, self.P
        xi = x0
        for it in range(max(1, iterations)):
            h, C = hx(xi)
            xi, Pi, _ = update_implicit(x0, P0, h, C, R_diag, None if it == 0 else xi)
        self.x, self.P = xi, Pi
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
