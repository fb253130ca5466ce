"""``sim:`` frame sources (SPEC §2): one simulated camera's frames, for a capture node.

``SimFrameSource(spec, cam_id)`` iterates ``(frame_index, t_ns, image)`` with
``image`` an (H, W) uint8 frame.  ``spec`` is either

* a motion with optional query parameters:
  ``builtin:walk?seconds=40&seed=7&cameras=4`` — keys ``seconds`` (10),
  ``seed`` (0), ``cameras`` (4, default rig), ``calibration`` (a file replacing
  the rig), ``rate`` (60), ``noise`` (px, 0), ``drop`` (drop rate, 0),
  ``offset_ms`` (this camera's time offset, 0), ``stray`` (0),
  ``exposure_ms`` (0), ``loop`` (``1`` to start the take again at its end);
  the motion, camera rendering and noise are exactly those of
  ``lumocap simulate`` with the same seed, motion, length and rig, so
  a live ``sim:`` capture and a simulated session share their ground truth;
* or a session directory written with ``simulate --frames``: its stored
  ``frame/<cam>`` frames are played back.

``epoch_ns`` (CLOCK_REALTIME ns) puts scene time 0 of every camera of a live
studio at the same instant, as real cameras watch the same world: it replaces
``t0_ns``, and a source opened later starts at the current scene time (the
frames it missed are skipped without rendering, like a camera switched on
late), so frame counters and times agree across capture nodes.

Setting the attribute ``skip_to`` makes the next frame yielded the frame of
that index (the ones between are skipped without rendering): a paced reader
that fell behind loses the oldest frames, as a camera does.

``offset_s`` (constructor) overrides ``offset_ms``: a capture node passes its
``[[camera]] time_offset_s`` there.

``frame_index`` counts from 0 (dropped frames are skipped, so the index jumps);
``t_ns = t0_ns + round((frame_index / rate + offset) * 1e9)`` with ``t0_ns``
given to the constructor (default 0: the capture node adds its clock).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator
from urllib.parse import parse_qsl

import numpy as np

from ..errors import InputError

_KEYS = {"seconds": float, "seed": int, "cameras": int, "calibration": str, "rate": float,
         "noise": float, "drop": float, "offset_ms": float, "stray": int, "exposure_ms": float,
         "loop": int, "epoch_ns": int}


def parse_spec(spec: str) -> tuple[str, dict]:
    """Motion and parameters of a ``sim:`` spec (without the ``sim:`` prefix)."""
    if spec.startswith("sim:"):
        spec = spec[4:]
    motion, _, query = spec.partition("?")
    params = {}
    for k, v in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if k not in _KEYS:
            raise InputError(f"sim:{spec}: unknown parameter {k!r} (known: {sorted(_KEYS)})")
        try:
            params[k] = _KEYS[k](v)
        except ValueError:
            raise InputError(f"sim:{spec}: parameter {k}={v!r} is not a "
                             f"{_KEYS[k].__name__}") from None
    return motion, params


class SimFrameSource:
    """Frames of one simulated camera (module docstring).

    Attributes
    ----------
    width, height : int
    rate_hz : float
    camera : common.camera.Camera or None (None when playing back a session)
    n_frames : int
    """

    def __init__(self, spec: str, cam_id: str, t0_ns: int = 0, offset_s: float | None = None):
        self.spec = spec
        self.cam_id = cam_id
        self.t0_ns = int(t0_ns)
        motion, p = parse_spec(spec)
        self.params = p
        path = Path(motion)
        self._session = None
        if ":" not in motion or (path.is_dir() and (path / "session.toml").exists()):
            self._open_session(path)
            return
        from .actors import make_actor
        from .render import Renderer
        from .session import _rig

        self.rate_hz = p.get("rate", 60.0)
        cal = _rig(p.get("cameras", 4), p.get("calibration"))
        if cam_id not in cal.ids:
            raise InputError(f"sim:{spec}: no camera {cam_id!r} in the rig (has {cal.ids})")
        ci = cal.ids.index(cam_id)
        self.camera = cal.cameras[ci]
        self.width, self.height = self.camera.width, self.camera.height
        # the same random streams as common.sim.session.simulate
        rng = np.random.default_rng(p.get("seed", 0))
        actor_rng, cams_rng = rng.spawn(2)
        self.actor = make_actor(motion, p.get("seconds", 10.0), self.rate_hz, actor_rng)
        render_rng, self._drop_rng, _ = cams_rng.spawn(len(cal.cameras))[ci].spawn(3)
        # a studio config's [[camera]] time_offset_s may be passed as offset_s (it wins)
        self.offset_s = p.get("offset_ms", 0.0) * 1e-3 if offset_s is None else float(offset_s)
        self.exposure_s = p.get("exposure_ms", 0.0) * 1e-3
        self.drop = p.get("drop", 0.0)
        if not 0 <= self.drop < 1:
            raise InputError(f"sim:{spec}: drop must be in [0, 1)")
        self.renderer = Renderer(self.camera, render_rng, noise_px=p.get("noise", 0.0),
                                 exposure_s=self.exposure_s, stray=p.get("stray", 0))
        self.n_frames = self.actor.n_frames
        self.loop = bool(p.get("loop", 0))
        self.skip_to: int | None = None  # a paced reader that fell behind jumps ahead
        self.epoch_ns = p.get("epoch_ns")
        if self.epoch_ns is not None:
            self.t0_ns = int(self.epoch_ns)

    def _open_session(self, path: Path) -> None:
        from ..sessions import SessionReader

        if not path.is_dir():
            raise InputError(f"sim:{self.spec}: {path} is neither a motion (builtin:NAME, "
                             "c3d:PATH) nor a session directory")
        self._session = SessionReader(path)
        t = f"frame/{self.cam_id}"
        if t not in self._session.topics:
            raise InputError(f"sim:{self.spec}: session {path} has no stream {t!r} (simulate it "
                             "with --frames)")
        first = next(iter(self._session.messages(t, "frame")), None)
        if first is None:
            raise InputError(f"sim:{self.spec}: stream {t!r} is empty")
        self.width, self.height = int(first["width"]), int(first["height"])
        self.rate_hz = float(self._session.rate_hz)
        self.camera = None
        self.n_frames = sum(1 for _ in self._session.records(t))
        self.loop = False

    def __iter__(self) -> Iterator[tuple[int, int, np.ndarray]]:
        if self._session is not None:
            t0 = None
            for m in self._session.messages(f"frame/{self.cam_id}", "frame"):
                if m["encoding"] != "gray8":
                    raise InputError(f"sim:{self.spec}: frame encoding {m['encoding']!r}, "
                                     "expected gray8")
                img = np.frombuffer(m["data"], np.uint8).reshape(m["height"], m["width"])
                t0 = m["t_ns"] if t0 is None else t0
                yield int(m["frame"]), self.t0_ns + int(m["t_ns"] - t0), img.copy()
            return
        k = 0
        T = self.n_frames
        a = self.actor
        if self.epoch_ns is not None:  # live studio: start at the current scene time
            import time

            k = max(0, int((time.time_ns() - self.t0_ns) * 1e-9 * self.rate_hz))
            if self.drop > 0:  # keep the drop pattern of the frames skipped
                self._drop_rng.random(max(0, k - 1))
        while True:
            if self.skip_to is not None:  # frames a late reader missed are never rendered
                if self.skip_to > k and self.drop > 0:
                    self._drop_rng.random(self.skip_to - k)
                k = max(k, self.skip_to)
                self.skip_to = None
            if k >= T and not self.loop:
                return
            kk = k % T
            t_scene = kk / self.rate_hz + self.offset_s
            t_ns = self.t0_ns + int(round((k / self.rate_hz + self.offset_s) * 1e9))
            if k > 0 and self.drop > 0 and self._drop_rng.random() < self.drop:
                k += 1
                continue
            xyz, A, B = a.at(t_scene)
            motion = None
            if self.exposure_s > 0:
                motion = a.at(t_scene + 0.5 * self.exposure_s)[0] - \
                    a.at(t_scene - 0.5 * self.exposure_s)[0]
            img, _ = self.renderer.render(xyz, A, B, a.cap_r_m, motion)
            yield k, t_ns, img
            k += 1
