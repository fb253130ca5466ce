"""The capture pipeline as a pure step: ``step(state, frame) -> (state, messages)``.

Shared by the node (:mod:`capture_node.__main__`) and ``lumocap detect``; testable without
sockets.  Every frame of the source yields exactly one ``dots/<cam>`` message (SPEC §3); a frame
of the wrong size or format is counted (``bad_frames``, status ``rejected``) and reported in the
next message's ``dropped``, like a frame the source could not read.  Once a frame's messages are
sent the caller runs :func:`after_publish` (upkeep kept off the frame's capture->publish).  Optional ``frame/<cam>``
messages (gray8, ycrcb8 or jpeg) every ``frame_decimate``-th frame.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import msgpack
import numpy as np

from common.errors import InputError
from common.messages import SCHEMA_VERSION, encode, topic

from .detect import Detector
from .sources import Frame

log = logging.getLogger(__name__)

FRAME_MODES = ("off", "gray8", "ycrcb8", "jpeg")
JPEG_QUALITY = 90
_U8, _U16 = np.dtype(np.uint8), np.dtype(np.uint16)
_F4 = np.dtype("<f4")


@dataclass
class CaptureState:
    """Counters and settings of one camera's pipeline.

    Attributes
    ----------
    seq, frame_seq : int
        Next ``seq`` of the ``dots/<cam>`` and ``frame/<cam>`` streams.
    trigger : int
        Frame counter at the last trigger, or -1.
    pending_dropped : int
        Frames lost since the last message (added to the next message's ``dropped``).
    """

    cam: str
    src: str
    width: int
    height: int
    detector: Detector
    frames: str = "off"
    frame_decimate: int = 1
    seq: int = 0
    frame_seq: int = 0
    trigger: int = -1
    pending_dropped: int = 0
    n_frames: int = 0
    n_dots: int = 0
    dropped_total: int = 0
    bad_frames: int = 0
    overflow_total: int = 0
    blobs_rejected_total: int = 0
    overflow_frames: int = 0
    last_error: str = ""
    dots_topic: str = field(init=False)
    frame_topic: str = field(init=False)
    _dots_msg: dict = field(init=False, repr=False, compare=False)
    _shape: tuple = field(init=False, repr=False)
    _packer: msgpack.Packer = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.frames not in FRAME_MODES:
            raise InputError(f"frames = {self.frames!r}, expected one of {list(FRAME_MODES)}")
        if self.frame_decimate < 1:
            raise InputError("frame_decimate must be >= 1")
        self.dots_topic = topic("dots", self.cam)
        self.frame_topic = topic("frame", self.cam)
        self._shape = (self.height, self.width)
        # the dots message as common.messages.build makes it (same keys, same order), its
        # per-frame values filled in by encode_dots: one msgpack call per frame
        self._dots_msg = {"v": SCHEMA_VERSION, "kind": "dots", "src": self.src, "seq": 0,
                          "t_ns": 0, "cam": self.cam, "frame": 0, "width": int(self.width),
                          "height": int(self.height),
                          "dots": {"dtype": _F4.str, "shape": [0, 3], "data": b""},
                          "dropped": 0, "trigger": -1}
        self._packer = msgpack.Packer(use_bin_type=True)


def make_state(cam: str, width: int, height: int, *, threshold=None, estimator="gauss",
               mask=None, max_dots=256, background=None, frames="off", frame_decimate=1,
               seq=0, src=None) -> CaptureState:
    try:
        det = Detector(width, height, threshold=threshold or None, estimator=estimator,
                       mask=mask, max_dots=max_dots, background=background)
    except ValueError as e:  # bad settings are bad user input (exit status 2)
        raise InputError(f"camera {cam}: {e}") from None
    return CaptureState(cam=cam, src=src or f"capture-{cam}", width=width, height=height,
                        detector=det, frames=frames, frame_decimate=frame_decimate, seq=seq)


def _check_image(state: CaptureState, img) -> str | None:
    """None for a frame the detector takes, else what is wrong with it."""
    if type(img) is np.ndarray and img.shape == state._shape and (
            img.dtype is _U8 or img.dtype is _U16):
        return None  # the common case, without the slower comparisons below
    if not isinstance(img, np.ndarray) or img.ndim != 2:
        return f"frame is not a grayscale (H, W) image (shape {getattr(img, 'shape', None)})"
    if img.dtype not in (np.uint8, np.uint16):
        return f"frame dtype {img.dtype}, expected uint8 or uint16"
    if img.shape != (state.height, state.width):
        return (f"frame is {img.shape[1]}x{img.shape[0]}, configured "
                f"{state.width}x{state.height}")
    return None


def encode_dots(state: CaptureState, frame: Frame, dots: np.ndarray) -> bytes:
    """The ``dots/<cam>`` payload of a frame: the bytes ``common.messages.encode("dots", ...)``
    gives for the same fields, from the state's pre-built map (no per-frame schema walk)."""
    d = np.ascontiguousarray(dots, dtype=_F4)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"detector returned dots of shape {d.shape}, expected (N, 3)")
    m = state._dots_msg
    m["seq"] = int(state.seq)
    m["t_ns"] = int(frame.t_ns)
    m["frame"] = int(frame.index)
    arr = m["dots"]
    arr["shape"][0] = int(d.shape[0])
    arr["data"] = d.tobytes()
    m["dropped"] = int(state.pending_dropped)
    m["trigger"] = int(state.trigger)
    return state._packer.pack(m)


def encode_frame(state: CaptureState, frame: Frame) -> bytes:
    """The ``frame/<cam>`` payload of a frame in the state's encoding."""
    import cv2

    img = frame.image
    if state.frames == "gray8":
        data = (img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8)).tobytes()
    elif state.frames == "ycrcb8":
        src = frame.color if frame.color is not None else cv2.cvtColor(
            img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8), cv2.COLOR_GRAY2BGR)
        data = cv2.cvtColor(src, cv2.COLOR_BGR2YCrCb).tobytes()
    else:
        src = frame.color if frame.color is not None else (
            img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8))
        ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise ValueError("JPEG encoding failed")
        data = buf.tobytes()
    msg = encode("frame", state.src, state.frame_seq, frame.t_ns, cam=state.cam,
                 frame=int(frame.index), width=state.width, height=state.height,
                 encoding=state.frames, data=data)
    state.frame_seq += 1
    return msg


def after_publish(state: CaptureState, frame: Frame) -> None:
    """Upkeep of a frame that :func:`step` took, once its messages are sent (off the next
    frame's capture->publish): the detector's periodic automatic background and threshold
    estimate, from this frame, for the next (:meth:`Detector.refresh_background`).

    A caller that skips it gets the same dots within the estimate's frame-to-frame noise (the
    estimate is then made inside the due frame's ``step``, from that frame)."""
    state.detector.refresh_background(frame.image)


def upkeep_due(state: CaptureState) -> bool:
    """Whether :func:`after_publish` has work to do after the frame just stepped (the
    detector's periodic background estimate, ~0.4-0.6 ms on a cold cache, every
    ``BACKGROUND_EVERY``-th frame with an automatic background or threshold): the node then
    runs it in the quiet part of the frame period instead of right after the send
    (:attr:`Detector.background_due`, the condition :meth:`Detector.refresh_background`
    itself tests)."""
    return state.detector.background_due


def step(state: CaptureState, frame: Frame, triggered: bool = False):
    """Process one frame.

    Parameters
    ----------
    state : CaptureState (updated in place and returned)
    frame : Frame
    triggered : bool
        The trigger fired since the previous frame: this frame's counter is stamped into
        ``trigger`` (thesis B.1.1).

    Returns
    -------
    state, messages : list of (topic, payload bytes)
    """
    state.pending_dropped += int(frame.dropped)
    state.dropped_total += int(frame.dropped)
    why = _check_image(state, frame.image)
    if why is not None:
        state.bad_frames += 1
        state.pending_dropped += 1
        state.last_error = why
        log.warning("%s: %s (frame %d skipped)", state.cam, why, frame.index)
        return state, []
    if triggered:
        state.trigger = int(frame.index)
    dots = state.detector.detect(frame.image)
    det = state.detector
    if det.overflow:
        state.overflow_total += det.overflow
        state.overflow_frames += 1
        state.last_error = (f"{det.last_found} dots in frame {frame.index}: capped at "
                            f"max_dots={det.max_dots} (threshold too low?)")
    state.blobs_rejected_total += det.last_rejected
    state.n_frames += 1
    state.n_dots += len(dots)
    msgs = [(state.dots_topic, encode_dots(state, frame, dots))]
    state.seq += 1
    state.pending_dropped = 0
    if state.frames != "off" and frame.index % state.frame_decimate == 0:
        msgs.append((state.frame_topic, encode_frame(state, frame)))
    return state, msgs
