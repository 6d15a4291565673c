"""Session files: everything a live session read and decided, in a zip of ``.npy`` arrays and one JSON.

The format (``karl-session-v1``, documented in ``docs/session-format.md``) is a plain zip archive
(stored, not compressed, so frames are written at camera rate), which ``numpy.load`` opens as an
``.npz`` and ``unzip`` lists:

* ``session.json``: format, karl version, creation time, backends, the request and object, the
  controller and policy (path, SHA-256, metadata), the env / method settings, the camera intrinsics and
  mount ``T_flange_cam``, the safety config, the segmentation targets of a simulated camera, and at the
  end the session's summary.
* ``steps/<name>.npy``: one row per control step (:data:`STEP_FIELDS`).
* ``frames/<stream>_<chunk>.npy``: the camera frames in chunks of :data:`CHUNK` steps, (C, H, W) depth
  float32 m, (C, H, W, 3) RGB uint8, (C, H, W) int32 geom ids (simulation only).

:class:`SessionRecorder` writes chunks from a thread of its own, so the control loop only hands arrays
over; :func:`read_session` reads a file back (:class:`Session`).
"""

from __future__ import annotations

import io
import json
import queue
import threading
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError
from karl.perception.camera import RgbdFrame

FORMAT = "karl-session-v1"
#: Steps per frame chunk.
CHUNK = 32
#: Frame streams (``frames/<stream>_NNNNNN.npy``) and the ``RgbdFrame`` attribute each holds.
FRAME_STREAMS = {"depth": "depth", "rgb": "rgb", "geom_ids": "geom_ids"}
#: Per-step arrays (``steps/<name>.npy``): name → (dtype, shape of one row, meaning).
STEP_FIELDS: dict[str, tuple[str, tuple[int, ...], str]] = {
    "t": ("float64", (), "robot time of the joint state, s"),
    "q": ("float64", (6,), "joint angles, rad"),
    "qd": ("float64", (6,), "joint speeds, rad/s"),
    "gripper_width": ("float64", (), "gripper opening, m"),
    "frame_t": ("float64", (), "camera frame time stamp, s (robot clock)"),
    "action": ("float64", (7,), "controller action in [-1, 1]"),
    "cmd_qd": ("float64", (6,), "agent's joint-speed command before the safety layer, rad/s"),
    "cmd_gripper": ("int8", (), "agent's gripper command: 1 close, -1 open, 0 keep"),
    "phase": ("int8", (), "grasp phase after the step (index into session.json agent.phases)"),
    "status": ("int8", (), "perception status (index into session.json agent.statuses)"),
    "has_pose": ("bool", (), "perception gave a fresh pose"),
    "pose_age_s": ("float64", (), "s since the last fresh pose (inf before the first)"),
    "safe_t": ("float64", (), "robot time of the safety decision, s"),
    "safe_q": ("float64", (6,), "joint angles the safety layer checked, rad (NaN when not needed)"),
    "safe_qd": ("float64", (6,), "joint speeds the safety layer passed on, rad/s"),
    "safe_rule": ("int8", (), "rule that stopped the arm (index into session.json safety.rules), -1 none"),
    "sent": ("bool", (), "the command reached the arm (false in a dry run)"),
}
#: Perception statuses (``steps/status.npy`` indexes this list).
STATUSES = (
    "not_detected",
    "not_started",
    "tracked",
    "registered_cold",
    "registered_seeded",
    "mask_lost",
    "pose_failed",
)


class SessionFileError(KarlError):
    """A session file is missing, not a karl session, or damaged."""


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


class SessionRecorder:
    """Writes one session file (module docstring).

    ``meta`` is the JSON header (configs); :meth:`add` takes one step, :meth:`close` writes the per-step
    arrays and the header with the summary.  Frames are buffered :data:`CHUNK` at a time and written by
    a background thread.
    """

    def __init__(self, path: str | Path, meta: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta)
        self._zip = zipfile.ZipFile(self.path, "w", zipfile.ZIP_STORED, allowZip64=True)
        self._rows: dict[str, list] = {k: [] for k in STEP_FIELDS}
        self._buf: dict[str, list[np.ndarray]] = {}
        self._chunks = 0
        self._streams: set[str] = set()
        self._q: queue.Queue = queue.Queue(maxsize=8)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._write_loop, name="karl-recorder", daemon=True)
        self._thread.start()
        self.n = 0

    def _write_loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            name, payload = item
            try:
                self._zip.writestr(name, payload if isinstance(payload, bytes) else _npy_bytes(payload))
            except BaseException as e:  # noqa: BLE001 - reported at close
                self._error = e

    def add(self, row: dict[str, Any], frame: RgbdFrame) -> None:
        """One control step: ``row`` holds every :data:`STEP_FIELDS` name, ``frame`` the camera frame."""
        for k in STEP_FIELDS:
            self._rows[k].append(row[k])
        for stream, attr in FRAME_STREAMS.items():
            a = getattr(frame, attr)
            if a is not None:
                self._buf.setdefault(stream, []).append(np.asarray(a))
                self._streams.add(stream)
        self.n += 1
        if self.n % CHUNK == 0:
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        for stream, frames in self._buf.items():
            self._q.put((f"frames/{stream}_{self._chunks:06d}.npy", np.stack(frames)))
        self._buf = {}
        self._chunks += 1

    def close(self, summary: dict[str, Any] | None = None) -> Path:
        """Write the remaining frames, the per-step arrays and ``session.json``; returns the path."""
        self._flush()
        for k, (dtype, shape, _) in STEP_FIELDS.items():
            a = np.asarray(self._rows[k], dtype=dtype).reshape((len(self._rows[k]), *shape))
            self._q.put((f"steps/{k}.npy", a))
        meta = {
            **self.meta,
            "format": FORMAT,
            "steps": self.n,
            "chunk": CHUNK,
            "chunks": self._chunks,
            "frame_streams": sorted(self._streams),
            "summary": summary or {},
        }
        self._q.put(("session.json", json.dumps(_jsonable(meta), indent=2).encode()))
        self._q.put(None)
        self._thread.join()
        self._zip.close()
        if self._error is not None:
            raise SessionFileError(f"writing {self.path} failed: {self._error}")
        return self.path


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None if np.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, Path):
        return str(x)
    return x


@dataclass
class Session:
    """A session file read back: ``meta`` (``session.json``), ``steps`` (name → array, one row per step)."""

    path: Path
    meta: dict[str, Any]
    steps: dict[str, np.ndarray]
    _npz: Any

    @property
    def n(self) -> int:
        return int(self.meta["steps"])

    def frames(self) -> Iterator[RgbdFrame]:
        """The camera frames in step order (one chunk in memory at a time)."""
        K = np.asarray(self.meta["camera"]["intrinsics"]["K"], float)
        streams = self.meta["frame_streams"]
        for c in range(int(self.meta["chunks"])):
            arrays = {s: self._npz[f"frames/{s}_{c:06d}"] for s in streams}
            for i in range(len(arrays["depth"])):
                k = c * int(self.meta["chunk"]) + i
                yield RgbdFrame(
                    depth=arrays["depth"][i],
                    K=K,
                    geom_ids=arrays["geom_ids"][i] if "geom_ids" in arrays else None,
                    rgb=arrays["rgb"][i] if "rgb" in arrays else None,
                    t=float(self.steps["frame_t"][k]),
                )


def read_session(path: str | Path) -> Session:
    """Open a session file (:class:`SessionFileError` when it is not one)."""
    path = Path(path)
    if not path.is_file():
        raise SessionFileError(f"session file not found: {path}")
    try:
        npz = np.load(path, allow_pickle=False)
        meta = json.loads(npz["session.json"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise SessionFileError(
            f"{path} is not a readable karl session file ({type(e).__name__}: {e})"
        ) from None
    if meta.get("format") != FORMAT:
        raise SessionFileError(
            f"{path} is not a karl session file (format {FORMAT!r} expected, got {meta.get('format')!r})"
        )
    try:
        steps = {k: npz[f"steps/{k}"] for k in STEP_FIELDS}
    except KeyError as e:
        raise SessionFileError(f"{path} lacks the per-step array {e}") from None
    return Session(path, meta, steps, npz)
