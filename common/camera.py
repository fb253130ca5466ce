"""The pinhole camera with OpenCV's five-coefficient distortion.

Conventions (see :mod:`common.conventions`): world→camera is
``x_cam = R(rvec) @ x_world + tvec``; camera axes x right, y down, z forward;
pixel (0, 0) is the centre of the top-left pixel.  The thesis model (f, c, k1,
eq. 2.13) is the special case ``fx = fy = f``, ``dist = [k1, 0, 0, 0, 0]``.

Letters: N points.  All functions are vectorized over N.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (axis * angle, radians)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return np.eye(3) + k
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def rotation_to_rvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return rvec.reshape(3)


@dataclass
class Camera:
    """One camera: intrinsics, distortion and (optionally) extrinsics.

    Attributes
    ----------
    id : str
        The capture node's ``cam`` string.
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Focal lengths and principal point, pixels.
    dist : (5,) ndarray
        OpenCV order k1 k2 p1 p2 k3.
    rvec, tvec : (3,) ndarray or None
        World→camera rotation vector and translation (metres); None when the
        camera has intrinsics only.
    quality : dict
        Free-form figures measured by the calibration.
    """

    id: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rvec: np.ndarray | None = None
    tvec: np.ndarray | None = None
    quality: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, float).reshape(-1)
        if self.dist.size < 5:
            self.dist = np.concatenate([self.dist, np.zeros(5 - self.dist.size)])
        if self.dist.size != 5:
            raise ValueError(f"camera {self.id}: dist has {self.dist.size} coefficients, expected 5")
        if (self.rvec is None) != (self.tvec is None):
            raise ValueError(f"camera {self.id}: rvec and tvec must be given together")
        if self.rvec is not None:
            self.rvec = np.asarray(self.rvec, float).reshape(3)
            self.tvec = np.asarray(self.tvec, float).reshape(3)
        self._R = None

    # -- constructors -------------------------------------------------------
    @classmethod
    def from_thesis(cls, id: str, width: int, height: int, f: float, cx: float, cy: float,
                    k1: float, **kw) -> "Camera":
        """The thesis's model: one focal length f, centre c, radial k1 (eq. 2.13)."""
        return cls(id, width, height, f, f, cx, cy, np.array([k1, 0, 0, 0, 0.0]), **kw)

    @classmethod
    def look_at(cls, id: str, width: int, height: int, f_px: float, eye_m, target_m,
                up=(0.0, 0.0, 1.0), dist=None, cx=None, cy=None) -> "Camera":
        """A camera at ``eye_m`` looking at ``target_m`` with world ``up`` upwards in the image."""
        eye = np.asarray(eye_m, float)
        z = np.asarray(target_m, float) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, float))
        if np.linalg.norm(x) < 1e-9:
            raise ValueError(f"camera {id}: viewing direction parallel to up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return cls(id, width, height, f_px, f_px,
                   (width - 1) / 2 if cx is None else cx, (height - 1) / 2 if cy is None else cy,
                   dist, rotation_to_rvec(R), -R @ eye)

    # -- properties ---------------------------------------------------------
    @property
    def has_extrinsics(self) -> bool:
        return self.rvec is not None

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def R(self) -> np.ndarray:
        """World→camera rotation (3, 3)."""
        self._require_extrinsics()
        # cached per rvec value (rvec may be reassigned or changed in place); its bytes are a
        # cheaper key than np.array_equal, which cost ~5 us per access on the offline path
        key = self.rvec.tobytes()
        if self._R is None or self._R[1] != key:
            self._R = (rodrigues(self.rvec), key)
        return self._R[0]

    @property
    def center_m(self) -> np.ndarray:
        """Camera centre in world coordinates (3,)."""
        return -self.R.T @ self.tvec

    @property
    def P(self) -> np.ndarray:
        """Projection matrix (3, 4) of undistorted pixels, K [R | t]."""
        return self.K @ np.hstack([self.R, self.tvec[:, None]])

    def with_extrinsics(self, rvec, tvec) -> "Camera":
        return replace(self, rvec=np.asarray(rvec, float), tvec=np.asarray(tvec, float))

    def _require_extrinsics(self) -> None:
        if self.rvec is None:
            raise ValueError(f"camera {self.id} has intrinsics only (no rvec/tvec)")

    # -- geometry -----------------------------------------------------------
    def world_to_camera(self, xyz_m: np.ndarray) -> np.ndarray:
        """Camera-frame coordinates (N, 3) of world points (N, 3)."""
        xyz = np.asarray(xyz_m, float).reshape(-1, 3)
        return xyz @ self.R.T + self.tvec

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Distorted normalized coordinates (N, 2) of ideal ones (N, 2)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) of ideal normalized coordinates (N, 2)."""
        d = self.distort(np.asarray(xy, float))
        return np.stack([self.fx * d[..., 0] + self.cx, self.fy * d[..., 1] + self.cy], axis=-1)

    def project_camera(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) of camera-frame points (N, 3); NaN behind the camera."""
        p = np.asarray(xyz_cam, float).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        uv = self.normalized_to_pixels(xy)
        uv[~(z > 1e-9)] = np.nan
        return uv

    def project(self, xyz_m: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) of world points (N, 3); NaN behind the camera."""
        return self.project_camera(self.world_to_camera(xyz_m))

    def undistort(self, uv_px: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Ideal normalized coordinates (N, 2) of distorted pixels (N, 2).

        Gauss-Newton on the forward model (exact to ~1e-12 for the distortion
        of real lenses); NaN in, NaN out.
        """
        uv = np.asarray(uv_px, float).reshape(-1, 2)
        xd = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=-1)
        if not self.dist.any():
            return xd
        k1, k2, p1, p2, k3 = self.dist
        xy = xd.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx_ = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd[:, 0]
            fy_ = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xd[:, 1]
            a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            c = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = a * d - b * c
            with np.errstate(divide="ignore", invalid="ignore"):
                dx = (d * fx_ - b * fy_) / det
                dy = (-c * fx_ + a * fy_) / det
            xy[:, 0] -= dx
            xy[:, 1] -= dy
            if np.nanmax(np.abs(np.concatenate([dx, dy])), initial=0.0) < 1e-15:
                break
        return xy

    def undistort_pixels(self, uv_px: np.ndarray) -> np.ndarray:
        """Ideal (undistorted) pixels (N, 2) of distorted pixels (N, 2)."""
        xy = self.undistort(uv_px)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=-1)

    def rays(self, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays of distorted pixels: origins (N, 3) and unit directions (N, 3)."""
        xy = self.undistort(uv_px)
        d_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d = d_cam @ self.R  # R.T @ d for each row
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center_m, d.shape).copy(), d

    def in_image(self, uv_px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask (N,) of pixels inside the image (with ``margin`` px to spare)."""
        uv = np.asarray(uv_px, float).reshape(-1, 2)
        return ((uv[:, 0] >= -0.5 + margin) & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] <= self.height - 0.5 - margin))
