"""Robot collision flags for a batch of kinematic states, in-process or in a worker process.

:func:`collide_batch` is the one definition of a collision: per env, ``mj_kinematics`` +
``mj_collision`` on its ``MjData``, and any robot contact other than a finger touching the
object counts.  :class:`CollisionWorker` runs the same function in a second process on a
shared-memory copy of the states, so the MuJoCo pass of one control step overlaps with the
simulator's numpy work (perception, EKF, grasp selection) on the other core.  Results are
identical to the in-process pass (tested).
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing import shared_memory

import mujoco
import numpy as np

from karl.objects.spec import ObjectSpec


def collide_batch(
    model: mujoco.MjModel,
    datas: list[mujoco.MjData],
    qpos: np.ndarray,
    is_finger: np.ndarray,
    is_obj: np.ndarray,
    out: np.ndarray,
    *,
    camlight: bool = False,
) -> np.ndarray:
    """Fill ``out`` (N,) with collision flags for states ``qpos`` (N, nq); optionally place cameras."""
    kin, col, cam = mujoco.mj_kinematics, mujoco.mj_collision, mujoco.mj_camlight
    for i, d in enumerate(datas):
        d.qpos[:] = qpos[i]
        kin(model, d)
        col(model, d)
        if camlight:
            cam(model, d)
        hit = False
        if d.ncon:
            g1 = d.contact.geom1[: d.ncon]
            g2 = d.contact.geom2[: d.ncon]
            allowed = (is_finger[g1] & is_obj[g2]) | (is_finger[g2] & is_obj[g1])
            hit = not allowed.all()
        out[i] = hit
    return out


def _worker_main(conn, obj: ObjectSpec, scene: str, n: int, nq: int, shm_in: str, shm_out: str) -> None:
    from karl.sim.config import SceneConfig
    from karl.sim.scene import build_scene

    model, info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=False), mode="kinematic")
    datas = [mujoco.MjData(model) for _ in range(n)]
    a = shared_memory.SharedMemory(name=shm_in)
    b = shared_memory.SharedMemory(name=shm_out)
    qpos = np.ndarray((n, nq), np.float64, buffer=a.buf)
    out = np.ndarray((n,), np.bool_, buffer=b.buf)
    conn.send(b"ready")
    try:
        while conn.recv_bytes() == b"go":
            collide_batch(model, datas, qpos, info.geom_is_pad, info.geom_is_object, out)
            conn.send_bytes(b"done")
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        del qpos, out
        a.close()
        b.close()


class CollisionWorker:
    """A second process that computes :func:`collide_batch` for N envs on request.

    Write the states into :attr:`qpos` (shared memory), call :meth:`start`, do other work,
    then :meth:`wait` returns the (N,) collision flags.
    """

    def __init__(self, obj: ObjectSpec, scene: str, n: int, nq: int) -> None:
        self._shm_in = shared_memory.SharedMemory(create=True, size=max(8, n * nq * 8))
        self._shm_out = shared_memory.SharedMemory(create=True, size=max(8, n))
        self.qpos = np.ndarray((n, nq), np.float64, buffer=self._shm_in.buf)
        self.out = np.ndarray((n,), np.bool_, buffer=self._shm_out.buf)
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main, args=(child, obj, scene, n, nq, self._shm_in.name, self._shm_out.name), daemon=True
        )
        self._proc.start()
        child.close()
        if self._conn.recv() != b"ready":  # pragma: no cover - startup failure raises in recv
            raise RuntimeError("collision worker failed to start")
        self._busy = False

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    def start(self) -> None:
        self._conn.send_bytes(b"go")
        self._busy = True

    def wait(self) -> np.ndarray:
        if self._busy:
            self._conn.recv_bytes()
            self._busy = False
        return self.out.copy()

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._conn.send_bytes(b"stop")
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout=2)
            if self._proc.is_alive():
                self._proc.terminate()
        self._conn.close()
        del self.qpos, self.out
        for shm in (self._shm_in, self._shm_out):
            shm.close()
            shm.unlink()

    def __del__(self) -> None:  # best effort when the env is garbage-collected
        try:
            if self._shm_in is not None:
                self.close()
                self._shm_in = None
        except Exception:  # noqa: BLE001
            pass
