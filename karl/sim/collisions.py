"""Robot collision flags for a batch of kinematic states, in-process or in a worker process.

:func:`collide_batch` is the one definition of a collision: per env, ``mj_kinematics`` +
``mj_collision`` on its ``MjData``, and any robot contact other than a finger touching the
object counts.  :class:`CollisionWorker` runs the same function in a second process on a
shared-memory copy of the states, so the MuJoCo pass of one control step overlaps with the
simulator's numpy work (perception, EKF, grasp selection) on the other core.  Results are
identical to the in-process pass (tested).

Work sharing: the worker takes chunks of :data:`CHUNK` envs from the front of the batch while
the main process, once its own work is done, takes chunks from the back (:meth:`CollisionWorker.help`).
Two counters in shared memory keep the halves apart: ``done_upto`` (the worker has finished
every env below it) and ``claimed_from`` (the main process has taken every env from it on; it
publishes a chunk before computing it).  The worker stops when its next chunk starts at or
beyond ``claimed_from``, the main process stops claiming before it would reach the chunk the
worker may be on.  A stale read can only make both compute the same chunk (same values
written twice), never leave one out.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from multiprocessing import shared_memory

import mujoco
import numpy as np

from karl.objects.spec import ObjectSpec

#: What a collision touched, by the first disallowed contact in this order of precedence: the hand
#: (palm, camera, wrist flange side of the gripper; fingers except on the object) on the object, an arm
#: link on the object, the hand on the table or an obstacle, an arm link on the table or an obstacle,
#: the robot on itself.  ``none`` = no collision.
COLLISION_KINDS = ("none", "hand_object", "arm_object", "hand_static", "arm_static", "self")


def hand_geoms(model: mujoco.MjModel, root_body: str = "gripper_base") -> np.ndarray:
    """(ngeom,) bool: geoms of ``root_body`` and every body below it (the 2F-85 and its camera)."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body)
    if root < 0:
        raise ValueError(f"no body {root_body!r} in the model")
    below = np.zeros(model.nbody, bool)
    for b in range(model.nbody):
        p = b
        while p > 0 and p != root:
            p = model.body_parentid[p]
        below[b] = p == root
    return below[model.geom_bodyid]


def classify_collision(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    qpos: np.ndarray,
    is_finger: np.ndarray,
    is_obj: np.ndarray,
    is_robot: np.ndarray,
    is_hand: np.ndarray,
) -> int:
    """Index into :data:`COLLISION_KINDS` of one kinematic state ``qpos`` (nq,): what its disallowed
    contacts touch (the most specific kind of the list present), 0 when there is none.  The same
    contact test as :func:`collide_batch`."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    kinds = set()
    for c in range(data.ncon):
        g1, g2 = int(data.contact.geom1[c]), int(data.contact.geom2[c])
        if (is_finger[g1] and is_obj[g2]) or (is_finger[g2] and is_obj[g1]):
            continue
        if is_robot[g1] and is_robot[g2]:
            kinds.add(5)
            continue
        r, other = (g1, g2) if is_robot[g1] else (g2, g1)
        if not is_robot[r]:
            continue  # object on the table: not the robot's
        hand = bool(is_hand[r])
        kinds.add((1 if hand else 2) if is_obj[other] else (3 if hand else 4))
    return min(kinds) if kinds else 0


#: Envs per work-sharing chunk (≈ 0.2 ms of MuJoCo work with the UR5e scene).
CHUNK = 32


def collide_batch(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    qpos: np.ndarray,
    is_finger: np.ndarray,
    is_obj: np.ndarray,
    out: np.ndarray,
    *,
    occlusion: tuple[int, np.ndarray, int, np.ndarray] | None = None,
) -> np.ndarray:
    """Fill ``out`` (N,) with collision flags for states ``qpos`` (N, nq), one env after the other
    on one ``MjData`` (which stays in cache: far faster than N of them).

    ``occlusion = (camera, p_world_kp (N, K, 3), object_body, occluded (N, K) bool)`` also fills
    ``occluded`` with :func:`karl.perception.oracle.occluded_in_view` for each env on the way.
    """
    kin, col = mujoco.mj_kinematics, mujoco.mj_collision
    if occlusion is not None:
        from karl.perception.oracle import occluded_in_view

        camera, p_kp, obj_body, occ = occlusion
    for i in range(len(qpos)):
        data.qpos[:] = qpos[i]
        kin(model, data)
        col(model, data)
        hit = False
        if data.ncon:
            g1 = data.contact.geom1[: data.ncon]
            g2 = data.contact.geom2[: data.ncon]
            allowed = (is_finger[g1] & is_obj[g2]) | (is_finger[g2] & is_obj[g1])
            hit = not allowed.all()
        out[i] = hit
        if occlusion is not None:
            mujoco.mj_camlight(model, data)
            occ[i] = occluded_in_view(model, data, camera, p_kp[i], obj_body)
    return out


# Control words in shared memory (int64 each).
_DONE_UPTO, _CLAIMED_FROM, _GO, _DONE, _STOP = range(5)
#: The worker polls for the next pass by spinning this long after one (s): control steps come
#: every few milliseconds during rollouts, and a pipe wake-up would cost a context switch each.
SPIN_S = 0.005
#: ... then by sleeping this long between looks (s).  Long enough that a PPO update phase
#: (torch on both cores) is interrupted rarely; the first step after it waits at most this long.
SLEEP_S = 0.002


def _ctl_offset(n: int) -> int:
    """Byte offset of the control words in the output block (after the N flags, 8-aligned)."""
    return (n + 7) // 8 * 8


#: One object's MuJoCo scene for a pass over its block of envs: ``(model, data, is_finger, is_obj)``.
Scene = tuple  # (mujoco.MjModel, mujoco.MjData, np.ndarray, np.ndarray)


def collide_rows(scenes: list[Scene], bounds: np.ndarray, qpos: np.ndarray, out: np.ndarray, lo: int, hi: int) -> None:
    """:func:`collide_batch` for envs ``lo:hi`` of a batch over several objects: object ``k`` owns rows
    ``bounds[k]:bounds[k + 1]`` and is tested on ``scenes[k]``, with the first ``model.nq`` columns of
    ``qpos`` (N, nq_max) as its states."""
    for k, (model, data, is_finger, is_obj) in enumerate(scenes):
        a, b = max(lo, int(bounds[k])), min(hi, int(bounds[k + 1]))
        if a < b:
            collide_batch(model, data, qpos[a:b, : model.nq], is_finger, is_obj, out[a:b])


def _worker_main(conn, objects: list[ObjectSpec], scene: str, bounds: np.ndarray, nq: int, shm_in: str,
                 shm_out: str) -> None:
    from karl.sim.config import SceneConfig
    from karl.sim.scene import build_scene

    scenes = []
    for obj in objects:
        model, info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=False), mode="kinematic")
        scenes.append((model, mujoco.MjData(model), info.geom_is_pad, info.geom_is_object))
    n = int(bounds[-1])
    a = shared_memory.SharedMemory(name=shm_in)
    b = shared_memory.SharedMemory(name=shm_out)
    qpos = np.ndarray((n, nq), np.float64, buffer=a.buf)
    out = np.ndarray((n,), np.bool_, buffer=b.buf)
    ctl = np.ndarray((5,), np.int64, buffer=b.buf, offset=_ctl_offset(n))
    parent = os.getppid()
    # the pass count is read before "ready": once the parent has it, its first start() may come at once,
    # and a count read after that would take the first pass for one already done (both would then wait)
    seen = int(ctl[_GO])
    conn.send(b"ready")
    clock = time.perf_counter
    try:
        last = clock()
        while not ctl[_STOP]:
            go = int(ctl[_GO])
            if go == seen:
                idle = clock() - last
                if idle < SPIN_S:
                    os.sched_yield()
                    continue
                time.sleep(SLEEP_S)
                if os.getppid() != parent:  # orphaned
                    break
                continue
            w = 0
            while True:
                m = int(ctl[_CLAIMED_FROM])
                if w >= m:
                    break
                e = min(w + CHUNK, m)
                collide_rows(scenes, bounds, qpos, out, w, e)
                w = e
                ctl[_DONE_UPTO] = w
            seen = go
            ctl[_DONE] = go
            last = clock()
    except KeyboardInterrupt:
        pass
    finally:
        del qpos, out, ctl
        a.close()
        b.close()


class CollisionWorker:
    """A second process that computes :func:`collide_batch` for N envs on request.

    Write the states into :attr:`qpos` (shared memory), call :meth:`start`, do other work,
    optionally :meth:`help` with the rest of the batch, then :meth:`wait` returns the (N,)
    collision flags.  Requests and completions are sequence numbers in shared memory (no
    system call per step); the worker spins for :data:`SPIN_S` after each pass, then sleeps
    between looks.

    Over several objects (``objects`` a list, ``bounds`` their (K + 1,) row blocks) the worker builds
    each object's kinematic scene and tests object ``k``'s rows on it (:func:`collide_rows`); ``nq`` is
    then the widest scene's and a row's extra columns are ignored.
    """

    def __init__(self, objects: ObjectSpec | list[ObjectSpec], scene: str, n: int, nq: int,
                 bounds: np.ndarray | None = None) -> None:
        objects = [objects] if isinstance(objects, ObjectSpec) else list(objects)
        bounds = np.array([0, n], np.int64) if bounds is None else np.asarray(bounds, np.int64)
        if len(bounds) != len(objects) + 1 or bounds[0] != 0 or bounds[-1] != n or np.any(np.diff(bounds) < 0):
            raise ValueError(f"bounds must split 0..{n} into {len(objects)} blocks, got {bounds.tolist()}")
        self._shm_in = shared_memory.SharedMemory(create=True, size=max(8, n * nq * 8))
        self._shm_out = shared_memory.SharedMemory(create=True, size=_ctl_offset(n) + 8 * 5)
        self.n = n
        self.bounds = bounds
        self.qpos = np.ndarray((n, nq), np.float64, buffer=self._shm_in.buf)
        self.out = np.ndarray((n,), np.bool_, buffer=self._shm_out.buf)
        self._ctl = np.ndarray((5,), np.int64, buffer=self._shm_out.buf, offset=_ctl_offset(n))
        self._ctl[:] = 0
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main, args=(child, objects, scene, bounds, nq, self._shm_in.name, self._shm_out.name),
            daemon=True,
        )
        self._proc.start()
        child.close()
        # the worker builds every object's scene first; it may also die on start (for instance when the
        # main module cannot be imported again under ``spawn``): never wait on a dead one
        while not self._conn.poll(0.1):
            if not self._proc.is_alive():
                self._release()
                self._shm_in = None  # released: nothing left for __del__
                raise RuntimeError(
                    f"collision worker exited on start (exit code {self._proc.exitcode}); a script that builds "
                    "envs with the collision worker needs an `if __name__ == \"__main__\":` guard")
        self._conn.recv()
        self._busy = False

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    def start(self) -> None:
        """Begin the pass over all N envs (states already in :attr:`qpos`)."""
        ctl = self._ctl
        ctl[_DONE_UPTO] = 0
        ctl[_CLAIMED_FROM] = self.n
        ctl[_GO] += 1  # last: the worker starts when it sees the new sequence number
        self._busy = True

    def help(self, scenes: list[Scene]) -> int:
        """Compute chunks from the back of the batch in this process until the two halves meet.

        ``scenes`` are this process's copies of the objects' scenes, ``(model, data, is_finger, is_obj)``
        per object in block order.  Returns the number of envs computed here.
        """
        if not self._busy:
            return 0
        ctl, s = self._ctl, self.n
        while True:
            lo = s - CHUNK
            if lo < int(ctl[_DONE_UPTO]) + CHUNK:  # the worker may be on the chunk at done_upto
                break
            ctl[_CLAIMED_FROM] = lo  # publish the claim first
            collide_rows(scenes, self.bounds, self.qpos, self.out, lo, s)
            s = lo
        return self.n - s

    def wait(self) -> np.ndarray:
        """The (N,) flags of the pass begun by :meth:`start` (spins until the worker is done)."""
        if self._busy:
            ctl, go = self._ctl, int(self._ctl[_GO])
            while int(ctl[_DONE]) != go:
                if not self._proc.is_alive():
                    raise RuntimeError(f"collision worker died (exit code {self._proc.exitcode})")
                os.sched_yield()
            self._busy = False
        return self.out.copy()

    def close(self) -> None:
        if self._proc.is_alive():
            self._ctl[_STOP] = 1
            self._proc.join(timeout=2)
            if self._proc.is_alive():
                self._proc.terminate()
        self._release()

    def _release(self) -> None:
        self._conn.close()
        del self.qpos, self.out, self._ctl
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
