"""Ray casting against an object mesh with MuJoCo's ``mj_rayMesh`` (a BVH over the triangles).

Used by the registry's gripper-fit check at import time (:mod:`karl.objects.gripper_fit`) and
by the antipodal grasp sampler (:mod:`karl.grasping.sampling`).  Rays and hits are in the
mesh's own frame (the object frame once imported), distances in metres.
"""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

from karl.objects.mesh_import import MeshImportError


class MeshRaycaster:
    """First hits of rays on one triangle mesh (m, mesh frame); back faces count (rays from inside exit)."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        spec = mujoco.MjSpec()
        m = spec.add_mesh(name="m")
        m.uservert = np.asarray(mesh.vertices, float).ravel()
        m.userface = np.asarray(mesh.faces, np.int32).ravel()
        m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        g = spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="m")
        g.contype = g.conaffinity = 0
        try:
            self.model = spec.compile()
        except ValueError as e:
            raise MeshImportError(f"MuJoCo cannot load the mesh for ray casting: {e}") from None
        self.data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, self.data)
        self._n = np.zeros(3)

    def cast(
        self, origins: np.ndarray, dirs: np.ndarray, max_dist: float | np.ndarray = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays ``origins + t dirs`` (R, 3) within ``max_dist`` (m, scalar or (R,)):
        distances (R,) (inf = none) and face normals (R, 3)."""
        R = len(origins)
        dist = np.full(R, np.inf)
        nrm = np.zeros((R, 3))
        lim = np.broadcast_to(np.asarray(max_dist, float), (R,))
        m, d, n = self.model, self.data, self._n
        origins = np.ascontiguousarray(origins, float)
        dirs = np.ascontiguousarray(dirs, float)
        for i in range(R):
            t = mujoco.mj_rayMesh(m, d, 0, origins[i], dirs[i], n)
            if 0 <= t <= lim[i]:
                dist[i] = t
                nrm[i] = n
        return dist, nrm
