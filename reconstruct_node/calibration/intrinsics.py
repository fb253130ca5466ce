"""Camera intrinsics from a chessboard or ChArUco board (thesis B.2.1, Bouguet's method).

Boards (SPEC §2):

- ``chessboard:COLSxROWS:SQUARE_M`` — COLS x ROWS *inner* corners, squares SQUARE_M metres;
- ``charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT`` — COLS x ROWS *squares* (OpenCV's
  convention), marker side MARKER_M, ``DICT`` an OpenCV predefined dictionary
  name such as ``DICT_4X4_50`` (``cv2.aruco`` of OpenCV 5).

Models: ``thesis`` = one focal length f, centre c, radial k1 (eq. B.2-B.5);
``full`` = OpenCV's fx, fy, cx, cy, k1 k2 p1 p2 k3.

The fit is our own: Zhang's closed-form start (``cv2.initCameraMatrix2D``),
per-view PnP, then a joint Levenberg-Marquardt over the intrinsics and every
view's pose (``scipy.optimize.least_squares``, sparse Jacobian), with
automatic rejection of bad views (per-view RMS far above the others) and a
refit.  ``cv2.calibrateCamera`` on the same detections is the reference the
tests compare against.

Letters: V views, N corners per view.
"""
from __future__ import annotations

import glob
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from common.camera import Camera, rodrigues
from common.errors import DeviceError, InputError

CAMERA_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
#: a view is rejected when its RMS exceeds this many times the median view RMS ...
REJECT_FACTOR = 3.0
#: ... and this absolute floor (px)
REJECT_FLOOR_PX = 0.5
MIN_VIEWS = 3


# ---------------------------------------------------------------------------
# boards
# ---------------------------------------------------------------------------
@dataclass
class Board:
    """A calibration board parsed from its SPEC §2 string."""

    kind: str            # "chessboard" | "charuco"
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = ""
    text: str = ""

    @property
    def inner(self) -> tuple[int, int]:
        """Inner-corner grid (cols, rows)."""
        return (self.cols, self.rows) if self.kind == "chessboard" else (self.cols - 1, self.rows - 1)

    def object_points(self) -> np.ndarray:
        """Inner corners (N, 3) on the board plane z = 0, row-major, metres."""
        c, r = self.inner
        g = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(float)
        return np.c_[g * self.square_m, np.zeros(len(g))]


def parse_board(text: str) -> Board:
    """Board of ``chessboard:COLSxROWS:SQUARE_M`` or ``charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT``."""
    parts = str(text).split(":")
    usage = ("expected chessboard:COLSxROWS:SQUARE_M (inner corners) or "
             "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares), e.g. chessboard:9x6:0.025")
    if parts[0] not in ("chessboard", "charuco"):
        raise InputError(f"--board {text!r}: {usage}")
    n = 3 if parts[0] == "chessboard" else 5
    if len(parts) != n:
        raise InputError(f"--board {text!r}: {usage}")
    m = re.fullmatch(r"(\d+)x(\d+)", parts[1].lower())
    if not m:
        raise InputError(f"--board {text!r}: COLSxROWS must be like 9x6")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        sq = float(parts[2])
        mk = float(parts[3]) if n == 5 else 0.0
    except ValueError:
        raise InputError(f"--board {text!r}: sizes must be numbers in metres") from None
    if not (sq > 0 and math.isfinite(sq)):
        raise InputError(f"--board {text!r}: SQUARE_M must be positive")
    if parts[0] == "chessboard":
        if cols < 2 or rows < 2:
            raise InputError(f"--board {text!r}: need at least 2x2 inner corners")
        return Board("chessboard", cols, rows, sq, text=text)
    if cols < 3 or rows < 3:
        raise InputError(f"--board {text!r}: a ChArUco board needs at least 3x3 squares")
    if not (0 < mk < sq):
        raise InputError(f"--board {text!r}: MARKER_M must be positive and smaller than SQUARE_M")
    import cv2

    if not parts[4].startswith("DICT_") or not hasattr(cv2.aruco, parts[4]):
        names = [d for d in dir(cv2.aruco) if d.startswith("DICT_")]
        raise InputError(f"--board {text!r}: unknown dictionary {parts[4]!r} (one of {names[:6]}...)")
    return Board("charuco", cols, rows, sq, mk, parts[4], text=text)


# ---------------------------------------------------------------------------
# sources
# ---------------------------------------------------------------------------
def iter_source(src: str, max_frames: int = 600):
    """(name, gray image) pairs of ``images:GLOB``, ``video:PATH`` or ``v4l2:/dev/videoN``."""
    import cv2

    if src.startswith("images:"):
        files = sorted(glob.glob(src[len("images:"):]))
        if not files:
            raise InputError(f"--source {src!r}: no files match")
        for f in files:
            img = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
            if img is None:
                continue
            yield Path(f).name, img
        return
    if src.startswith("video:") or src.startswith("v4l2:"):
        path = src.split(":", 1)[1]
        live = src.startswith("v4l2:")
        if not live and not Path(path).is_file():
            raise InputError(f"--source {src!r}: no such file")
        cap = cv2.VideoCapture(path, cv2.CAP_V4L2) if live else cv2.VideoCapture(path)
        if not cap.isOpened():
            if live:
                raise DeviceError(f"--source {src!r}: cannot open the camera")
            raise InputError(f"--source {src!r}: OpenCV cannot read this video")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if not live else 0
        step = max(1, n // max_frames) if n > 0 else 1
        k = 0
        read = 0
        try:
            while read < max_frames:
                ok, frame = cap.read()
                if not ok:
                    break
                if k % step == 0:
                    read += 1
                    g = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                    yield f"frame {k}", g
                k += 1
        finally:
            cap.release()
        return
    raise InputError(f"--source {src!r}: expected images:GLOB, video:PATH or v4l2:/dev/videoN")


# ---------------------------------------------------------------------------
# detection
# ---------------------------------------------------------------------------
def detect_chessboard(gray: np.ndarray, board: Board):
    """Inner corners (N, 2) and object points (N, 3), or None."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, board.inner, flags=flags)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(float), board.object_points()


def _charuco_detector(board: Board):
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    b = cv2.aruco.CharucoBoard((board.cols, board.rows), board.square_m, board.marker_m, d)
    return cv2.aruco.CharucoDetector(b), b


def detect_charuco(gray: np.ndarray, board: Board, detector=None, min_corners: int = 6):
    """ChArUco inner corners (N, 2) and their object points (N, 3), or None."""
    det = detector or _charuco_detector(board)[0]
    cc, ids, _, _ = det.detectBoard(gray)
    if ids is None or cc is None or len(ids) < min_corners:
        return None
    ids = ids.ravel().astype(int)
    obj = board.object_points()
    return cc.reshape(-1, 2).astype(float), obj[ids]


def diagnose_board(images: list[np.ndarray], board: Board) -> str:
    """What board the images do show, for the error when the given one is not found."""
    import cv2

    if board.kind == "chessboard":
        c, r = board.inner
        cands = [(c + 1, r + 1), (c - 1, r - 1), (r, c), (c + 1, r), (c, r + 1), (c - 1, r),
                 (c, r - 1), (9, 6), (7, 6), (8, 6), (6, 9), (10, 7), (7, 5), (11, 8)]
        for img in images[:3]:
            for cc, rr in dict.fromkeys(cands):
                if cc < 2 or rr < 2 or (cc, rr) == (c, r):
                    continue
                ok, _ = cv2.findChessboardCorners(img, (cc, rr), flags=cv2.CALIB_CB_FAST_CHECK
                                                  | cv2.CALIB_CB_ADAPTIVE_THRESH)
                if ok:
                    hint = (" — give INNER corners (squares minus one)" if (cc, rr) == (c - 1, r - 1)
                            else " — rows and columns swapped?" if (cc, rr) == (r, c) else "")
                    return f"found a chessboard with {cc}x{rr} inner corners instead{hint}"
        corners, ids, _ = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250)).detectMarkers(images[0])
        if ids is not None and len(ids):
            return f"found {len(ids)} ArUco markers: is it a ChArUco board (charuco:...)?"
        return "found no chessboard of any common size"
    # charuco: which dictionary do the markers belong to?
    found = []
    for name in [d for d in dir(cv2.aruco) if d.startswith("DICT_") and "APRILTAG" not in d]:
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        _, ids, _ = det.detectMarkers(images[0])
        if ids is not None and len(ids) >= 4:
            found.append((len(ids), name, int(ids.max())))
    if not found:
        ok, _ = cv2.findChessboardCorners(images[0], board.inner)
        if ok:
            return (f"found no ArUco markers but a plain chessboard with {board.inner[0]}x"
                    f"{board.inner[1]} inner corners: use chessboard:...")
        return "found no ArUco markers of any predefined dictionary"
    n, name, top = max(found)
    n_markers = (board.cols * board.rows) // 2
    if name != board.dictionary:
        return f"found {n} markers of {name}, not {board.dictionary}"
    return (f"found {n} markers of {name} with ids up to {top}, but a {board.cols}x{board.rows}-"
            f"square board has only {n_markers} markers (ids 0-{n_markers - 1}): check COLSxROWS")


# ---------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------
@dataclass
class IntrinsicsResult:
    camera: Camera
    rms_px: float
    view_rms_px: list
    views: list            # names of the views used
    rejected: list         # (name, rms) of views rejected
    uv_px: list            # per view used: corners (N, 2)
    uv_rejected: list
    opencv_rms_px: float = math.nan
    quality: dict = field(default_factory=dict)


def _project(intr, model, rv, tv, obj):
    if model == "thesis":
        f, cx, cy, k1 = intr
        fx = fy = f
        d = np.array([k1, 0, 0, 0, 0.0])
    else:
        fx, fy, cx, cy = intr[:4]
        d = intr[4:9]
    Xc = obj @ rodrigues(rv).T + tv
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.c_[fx * xd + cx, fy * yd + cy]


def fit_intrinsics(uv: list[np.ndarray], obj: list[np.ndarray], size: tuple[int, int],
                   model: str = "full"):
    """Joint LM over intrinsics and view poses; returns (intr, poses, per-view residuals)."""
    import cv2

    if model not in ("full", "thesis"):
        raise ValueError(f"model must be 'full' or 'thesis', got {model!r}")
    K0 = cv2.initCameraMatrix2D([o.astype(np.float32) for o in obj],
                                [u.astype(np.float32).reshape(-1, 1, 2) for u in uv], size, 1.0)
    poses = []
    for u, o in zip(uv, obj):
        ok, rv, tv = cv2.solvePnP(o, u, K0, None, flags=cv2.SOLVEPNP_ITERATIVE)
        poses.append(np.r_[rv.ravel(), tv.ravel()])
    f0 = 0.5 * (K0[0, 0] + K0[1, 1])
    intr0 = (np.array([f0, K0[0, 2], K0[1, 2], 0.0]) if model == "thesis"
             else np.array([K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2], 0, 0, 0, 0, 0.0]))
    ni = len(intr0)
    V = len(uv)
    sizes = [len(u) for u in uv]
    offs = np.r_[0, np.cumsum(sizes)] * 2

    def fun(p):
        intr = p[:ni]
        out = np.empty(offs[-1])
        for v in range(V):
            pv = p[ni + 6 * v: ni + 6 * v + 6]
            out[offs[v]:offs[v + 1]] = (_project(intr, model, pv[:3], pv[3:], obj[v]) - uv[v]).ravel()
        return out

    S = lil_matrix((offs[-1], ni + 6 * V), dtype=np.int8)
    for v in range(V):
        S[offs[v]:offs[v + 1], :ni] = 1
        S[offs[v]:offs[v + 1], ni + 6 * v: ni + 6 * v + 6] = 1
    p0 = np.r_[intr0, np.concatenate(poses)]
    sol = least_squares(fun, p0, jac_sparsity=S.tocsr(), method="trf", x_scale="jac",
                        xtol=1e-10, ftol=1e-10, max_nfev=100)
    r = sol.fun
    per_view = [r[offs[v]:offs[v + 1]].reshape(-1, 2) for v in range(V)]
    return sol.x[:ni], sol.x[ni:].reshape(V, 6), per_view


def _rms(res: list[np.ndarray]) -> float:
    a = np.concatenate([r.reshape(-1, 2) for r in res])
    return float(np.sqrt(np.mean(np.sum(a ** 2, axis=1))))


def opencv_rms(uv, obj, size, model: str) -> float:
    """``cv2.calibrateCamera``'s RMS (px, per corner) on the same detections and model."""
    import cv2

    flags = 0
    if model == "thesis":
        flags = (cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2
                 | cv2.CALIB_FIX_K3)
    K = np.eye(3)
    rms, *_ = cv2.calibrateCamera([o.astype(np.float32) for o in obj],
                                  [u.astype(np.float32).reshape(-1, 1, 2) for u in uv], size,
                                  K, None, flags=flags)
    return float(rms)


def calibrate_intrinsics(views: list[tuple[str, np.ndarray, np.ndarray]], size: tuple[int, int],
                         camera_id: str, model: str = "full") -> IntrinsicsResult:
    """Intrinsics from detected views, rejecting bad views.

    Parameters
    ----------
    views : list of (name, uv (N, 2), obj (N, 3))
    size : (width, height)
    camera_id : str
    model : "full" or "thesis"
    """
    if len(views) < MIN_VIEWS:
        raise InputError(f"only {len(views)} views with the board found; need at least "
                         f"{MIN_VIEWS}: show the board at several angles and distances")
    keep = list(range(len(views)))
    rejected = []
    while True:
        intr, poses, res = fit_intrinsics([views[i][1] for i in keep], [views[i][2] for i in keep],
                                          size, model)
        vr = np.array([_rms([r]) for r in res])
        med = float(np.median(vr))
        bad = [k for k, e in enumerate(vr) if e > max(REJECT_FACTOR * med, REJECT_FLOOR_PX)]
        if not bad or len(keep) - len(bad) < MIN_VIEWS:
            break
        worst = int(np.argmax(vr))  # one at a time: a bad view distorts the others' errors
        rejected.append((views[keep[worst]][0], float(vr[worst])))
        keep.pop(worst)
    if model == "thesis":
        f, cx, cy, k1 = intr
        cam = Camera.from_thesis(camera_id, size[0], size[1], f, cx, cy, k1)
    else:
        cam = Camera(camera_id, size[0], size[1], *intr[:4], intr[4:9])
    rms = _rms(res)
    used = [views[i] for i in keep]
    from .wand import coverage_fraction

    allc = np.concatenate([v[1] for v in used])
    result = IntrinsicsResult(cam, rms, vr.tolist(), [v[0] for v in used], rejected,
                              [v[1] for v in used],
                              [v[1] for v in views if v[0] in {r[0] for r in rejected}])
    result.opencv_rms_px = opencv_rms([v[1] for v in used], [v[2] for v in used], size, model)
    result.quality = {"method": f"intrinsics:{model}", "rms_px": rms,
                      "opencv_rms_px": result.opencv_rms_px, "views": len(used),
                      "views_rejected": len(rejected), "coverage": coverage_fraction(allc, *size),
                      "view_rms_px": [float(x) for x in vr]}
    return result


def run_cli(args, say) -> dict:
    """``lumocap calibrate intrinsics`` (see :mod:`reconstruct_node.calibration.cli`)."""
    from common.calibration import Calibration, load_calibration, save_calibration

    from . import report as R

    if not CAMERA_ID_RE.match(args.camera):
        raise InputError(f"--camera {args.camera!r}: ids match [A-Za-z0-9_-]+")
    board = parse_board(args.board)
    if board.kind == "charuco":
        det, _ = _charuco_detector(board)
    views, size, samples, n_frames = [], None, [], 0
    for name, img in iter_source(args.source, args.max_frames):
        n_frames += 1
        h, w = img.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise InputError(f"--source {args.source!r}: {name} is {w}x{h}, the first image was "
                             f"{size[0]}x{size[1]}; one camera, one resolution")
        if len(samples) < 3:
            samples.append(img)
        d = detect_chessboard(img, board) if board.kind == "chessboard" else detect_charuco(img, board, det)
        if d is not None:
            views.append((name, d[0], d[1]))
        if n_frames % 20 == 0:
            say(f"calibrate intrinsics: {n_frames} frames read, board in {len(views)}")
    if n_frames == 0:
        raise InputError(f"--source {args.source!r}: no readable image")
    if not views:
        raise InputError(f"--board {args.board}: not found in any of the {n_frames} images; "
                         f"{diagnose_board(samples, board)}")
    if len(views) > args.max_views:
        idx = np.linspace(0, len(views) - 1, args.max_views).round().astype(int)
        views = [views[i] for i in idx]
    say(f"calibrate intrinsics: fitting the {args.model} model to {len(views)} views")
    res = calibrate_intrinsics(views, size, args.camera, args.model)
    res.camera.quality = {**res.quality, "board": board.text}
    out = Path(args.out)
    cal = load_calibration(out) if out.exists() else Calibration([], "floor")
    note = ""
    if args.camera in cal.ids and cal.camera(args.camera).has_extrinsics:
        note = (f"camera {args.camera}'s extrinsics in {out} were dropped (new intrinsics "
                f"invalidate them): run calibrate wand again")
    merged = cal.merged(Calibration([res.camera], cal.world))
    merged.world = cal.world
    save_calibration(merged, out)
    plot = R.plot_path(out, f"intrinsics_{args.camera}")
    _plot_intrinsics(plot, res)
    c = res.camera
    print(f"calibrate intrinsics {args.camera}: {len(res.views)} views ({len(res.rejected)} "
          f"rejected), RMS {res.rms_px:.3f} px (cv2.calibrateCamera {res.opencv_rms_px:.3f} px); "
          f"fx {c.fx:.2f} fy {c.fy:.2f} cx {c.cx:.2f} cy {c.cy:.2f} dist "
          f"{np.array2string(c.dist, precision=4)} -> {out}")
    for name, e in res.rejected:
        print(f"  rejected view {name}: {e:.3f} px")
    if note:
        print(f"warning: {note}")
    return {"command": "calibrate intrinsics", "camera": args.camera, "out": str(out),
            "board": board.text, "model": args.model, "frames": n_frames,
            "views_found": len(views), "views_used": res.views,
            "rejected": [{"view": n, "rms_px": e} for n, e in res.rejected],
            "rms_px": res.rms_px, "opencv_rms_px": res.opencv_rms_px,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "dist": c.dist,
            "coverage": res.quality["coverage"], "plots": [str(plot)],
            "warnings": [note] if note else []}


def _plot_intrinsics(path, res: IntrinsicsResult):
    from .report import _plt

    plt = _plt()
    c = res.camera
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for u in res.uv_px:
        ax[0].plot(u[:, 0], u[:, 1], ".", ms=2, color="tab:blue")
    for u in res.uv_rejected:
        ax[0].plot(u[:, 0], u[:, 1], "x", ms=3, color="tab:red")
    ax[0].set_xlim(-0.5, c.width - 0.5)
    ax[0].set_ylim(c.height - 0.5, -0.5)
    ax[0].set_aspect("equal")
    ax[0].set_title(f"{c.id}: corner coverage {res.quality['coverage']:.0%} "
                    f"(red: rejected views)")
    ax[1].bar(range(len(res.view_rms_px)), res.view_rms_px, color="0.4")
    ax[1].axhline(res.rms_px, color="tab:blue", label=f"RMS {res.rms_px:.3f} px")
    ax[1].set_xlabel("view")
    ax[1].set_ylabel("reprojection RMS (px)")
    ax[1].legend()
    ax[1].set_title("per-view error")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
