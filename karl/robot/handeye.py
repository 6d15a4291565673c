"""``karl calibrate hand-eye``: measure the wrist camera's mount ``T_flange_cam`` with a ChArUco board.

The board lies still on the table; the arm is moved (through the safety layer) to ``views.count``
camera poses around the start pose, each looking at the board centre from ``views.distance`` m with
the view direction tilted and turned (``hand_eye.toml``).  At every view the controller's flange pose
``T_base_flange`` and one colour frame are taken; the board's corners are found with OpenCV's ChArUco
detector and its pose ``T_cam_board`` solved by PnP with the camera's intrinsics.  The unknown mount
``X = T_flange_cam`` makes ``T_base_board = T_base_flange_i · X · T_cam_board_i`` the same for every
view, the AX = XB problem ``cv2.calibrateHandEye`` solves (``gripper`` = flange, ``target`` = board).

Quality: the spread of ``T_base_board_i`` over the views (RMS distance of the board origins from their
mean, mm; RMS angle from the mean orientation, deg); a good calibration has both small.

In simulation (:func:`calibrate_sim`) a board texture is rendered into the MuJoCo scene
(:func:`board_decorator`) where the start camera looks, and the recovered mount is compared with the
model's (``tests/test_robot_handeye.py``).  :func:`write_hand_eye` stores a result in a camera config's
``[hand_eye]`` table (the rest of the file is kept as written).
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from karl.config import builtin_path, load_file
from karl.errors import ConfigError, KarlError
from karl.geometry import invert, make_T, mat_to_quat, quat_to_mat, quat_to_rotvec, rotvec_to_quat
from karl.robot.camera import Camera
from karl.robot.safety import SafeRobot, require_safe
from karl.sim.config import HandEyeConfig

log = logging.getLogger(__name__)

SUPPORTED_VERSION = 1
#: m the simulated board's face lies above the table top (no depth fighting with the table).
BOARD_LIFT = 0.002
METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class BoardConfig:
    """``[board]``: the ChArUco board (squares, square and marker side in m, ArUco dictionary name)."""

    squares_x: int
    squares_y: int
    square: float
    marker: float
    dictionary: str

    def validate(self) -> None:
        import cv2

        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError("board needs at least 3 x 3 squares")
        if not 0 < self.marker < self.square:
            raise ConfigError("board.marker must be positive and smaller than board.square (m)")
        if not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(f"board.dictionary {self.dictionary!r} is not a cv2.aruco dictionary")

    @property
    def size(self) -> tuple[float, float]:
        """Board extent (m) along its x and y."""
        return self.squares_x * self.square, self.squares_y * self.square

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)


@dataclass(frozen=True)
class ViewsConfig:
    """``[views]``: where the arm goes and how it gets there (see ``hand_eye.toml``)."""

    count: int
    distance: float
    min_tilt_deg: float
    max_tilt_deg: float
    max_spin_deg: float
    seed: int
    min_corners: int
    gain: float
    tolerance: float
    settle_s: float
    timeout_s: float
    method: str

    def validate(self) -> None:
        if self.count < 3:
            raise ConfigError("views.count must be at least 3 (hand-eye needs two independent rotations)")
        if not 0.1 <= self.distance <= 1.5:
            raise ConfigError("views.distance must be in [0.1, 1.5] m")
        if not 0 <= self.min_tilt_deg <= self.max_tilt_deg <= 60:
            raise ConfigError("views need 0 <= min_tilt_deg <= max_tilt_deg <= 60")
        if self.method not in METHODS:
            raise ConfigError(f"views.method must be one of {list(METHODS)} (got {self.method!r})")
        if self.gain <= 0 or self.tolerance <= 0 or self.timeout_s <= 0 or self.settle_s < 0:
            raise ConfigError("views.gain, tolerance, timeout_s must be positive and settle_s >= 0")


@dataclass(frozen=True)
class CalibrationConfig:
    """``hand_eye.toml``."""

    version: int
    board: BoardConfig
    views: ViewsConfig


@lru_cache(maxsize=4)
def load_calibration_config(path: Path | None = None) -> CalibrationConfig:
    """Read and validate ``hand_eye.toml`` (the built-in one when ``path`` is None)."""
    return load_file(CalibrationConfig, path, "hand_eye", SUPPORTED_VERSION)


# ----------------------------------------------------------------------------- the board
def board_image(board: BoardConfig, px_per_square: int = 120) -> np.ndarray:
    """(H, W) uint8 image of the whole board, no margin (row 0 = the board's y = 0 edge)."""
    w, h = board.squares_x * px_per_square, board.squares_y * px_per_square
    return board.cv_board().generateImage((w, h), marginSize=0, borderBits=1)


def board_decorator(board: BoardConfig, p_world_center: np.ndarray):
    """A :func:`~karl.sim.scene.build_scene` ``decorate`` hook that lays the board flat, as a textured,
    non-colliding box whose top face is centred at ``p_world_center`` (3,) m, the board's x along world x.

    (MuJoCo maps the texture onto the box's top face as OpenCV draws the board seen from above; the
    calibration never needs the board's pose, only that it stays put.)"""
    img = board_image(board)
    rgb = np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    sx, sy = board.size
    thickness = 0.001

    def decorate(spec: mujoco.MjSpec) -> None:
        tex = spec.add_texture(
            name="charuco",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            width=rgb.shape[1],
            height=rgb.shape[0],
            nchannel=3,
        )
        tex.data = rgb.tobytes()
        mat = spec.add_material(name="charuco")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "charuco"
        body = spec.worldbody.add_body(
            name="charuco_board", pos=np.asarray(p_world_center, float) - [0.0, 0.0, thickness / 2]
        )
        g = body.add_geom(
            name="charuco_board",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[sx / 2, sy / 2, thickness / 2],
            material="charuco",
        )
        g.contype = 0
        g.conaffinity = 0

    return decorate


def detect_board(
    rgb: np.ndarray, K: np.ndarray, board: BoardConfig, min_corners: int
) -> tuple[np.ndarray, int] | None:
    """``(T_cam_board (4, 4), corners found)`` from one colour image (H, W, 3) uint8 with intrinsics ``K``
    (no distortion), or None when fewer than ``min_corners`` ChArUco corners are found."""
    import cv2

    cb = board.cv_board()
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n < max(min_corners, 4):
        return None
    obj, img = cb.matchImagePoints(corners, ids)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, float), None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, np.asarray(K, float), None, rvec, tvec)
    return make_T(tvec.ravel(), rotvec_to_quat(rvec.ravel())), n


# ----------------------------------------------------------------------------- views and moves
def view_poses(T_world_cam0: np.ndarray, p_world_center: np.ndarray, views: ViewsConfig) -> list[np.ndarray]:
    """Camera poses ``T_world_cam`` (4, 4) looking at the board centre (world, m) from ``views.distance``,
    tilted from the start view direction and turned about the optical axis (``hand_eye.toml [views]``)."""
    rng = np.random.default_rng(views.seed)
    z0 = p_world_center - T_world_cam0[:3, 3]
    z0 /= np.linalg.norm(z0)
    x0 = T_world_cam0[:3, 0]
    out = []
    for k in range(views.count):
        axis = np.cross(z0, rng.standard_normal(3))
        axis /= np.linalg.norm(axis)
        tilt = np.deg2rad(rng.uniform(views.min_tilt_deg, views.max_tilt_deg))
        spin = np.deg2rad(rng.uniform(-views.max_spin_deg, views.max_spin_deg))
        R_tilt = quat_to_mat(rotvec_to_quat(axis * tilt))
        z = R_tilt @ z0
        x = R_tilt @ x0
        x = quat_to_mat(rotvec_to_quat(z * spin)) @ (x - z * (x @ z))
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        out.append(make_T(p_world_center - views.distance * z, R))
    return out


def move_joints(robot: SafeRobot, q_goal: np.ndarray, views: ViewsConfig) -> None:
    """Joint-space P-control to ``q_goal`` (6,) rad through the safety layer, then rest ``settle_s``."""
    t_end = robot.time() + views.timeout_s
    while True:
        s = robot.joint_state()
        e = np.asarray(q_goal, float) - s.q
        if np.max(np.abs(e)) < views.tolerance:
            break
        if s.t > t_end:
            robot.stop()
            raise KarlError(f"calibration move did not reach its pose within {views.timeout_s} s")
        v = robot.command_joint_velocity(views.gain * e)
        if v.stopped:
            raise KarlError(
                f"the safety layer stopped a calibration move (rule {v.rule}); start from a pose "
                "farther from the workspace limits and obstacles"
            )
        robot.sleep_until(s.t + robot.period_s)
    robot.stop()
    robot.sleep_until(robot.time() + views.settle_s)


@dataclass(frozen=True)
class HandEyeResult:
    """A measured mount.

    Attributes:
        T_flange_cam: (4, 4) the camera's optical frame in the flange frame, m.
        views: board views used; corners: ChArUco corners found in each.
        residual_mm, residual_deg: spread of the board pose in the base frame over the views.
        method: the ``cv2.calibrateHandEye`` method.
    """

    T_flange_cam: np.ndarray
    views: int
    corners: list[int]
    residual_mm: float
    residual_deg: float
    method: str

    def as_config(self, camera: str) -> HandEyeConfig:
        """The camera config's ``[hand_eye]`` table for this result."""
        T = self.T_flange_cam
        return HandEyeConfig(
            t_flange_cam=tuple(float(x) for x in T[:3, 3]),
            q_flange_cam=tuple(float(x) for x in mat_to_quat(T[:3, :3])),
            method=self.method,
            poses=self.views,
            residual_mm=round(self.residual_mm, 4),
            residual_deg=round(self.residual_deg, 5),
            camera=camera,
            date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        )


def solve_hand_eye(
    T_base_flange: list[np.ndarray], T_cam_board: list[np.ndarray], method: str = "park"
) -> HandEyeResult:
    """``cv2.calibrateHandEye`` on paired views, with the spread of the board pose as its residual."""
    import cv2

    if len(T_base_flange) < 3:
        raise KarlError(f"hand-eye calibration needs at least 3 board views (got {len(T_base_flange)})")
    flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_base_flange],
        [T[:3, 3:] for T in T_base_flange],
        [T[:3, :3] for T in T_cam_board],
        [T[:3, 3:] for T in T_cam_board],
        method=flag,
    )
    X = make_T(np.asarray(t).ravel(), np.asarray(R))
    boards = [A @ X @ B for A, B in zip(T_base_flange, T_cam_board)]
    p = np.stack([T[:3, 3] for T in boards])
    res_mm = float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))) * 1e3
    q_mean = _mean_rotation([T[:3, :3] for T in boards])
    ang = [np.linalg.norm(quat_to_rotvec(mat_to_quat(q_mean.T @ T[:3, :3]))) for T in boards]
    res_deg = float(np.rad2deg(np.sqrt(np.mean(np.square(ang)))))
    return HandEyeResult(X, len(boards), [], res_mm, res_deg, method)


def _mean_rotation(Rs: list[np.ndarray]) -> np.ndarray:
    """The rotation closest (Frobenius) to the mean of ``Rs`` (3, 3) each."""
    U, _, Vt = np.linalg.svd(np.mean(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def calibrate(
    robot: SafeRobot, camera: Camera, T_flange_cam_nominal: np.ndarray, cfg: CalibrationConfig | None = None
) -> HandEyeResult:
    """Move through the views, collect board poses, solve (module docstring).

    ``T_flange_cam_nominal`` (4, 4): the mount as designed (``camera.toml`` in simulation), used only to
    aim the views; the arm must start where the camera sees the whole board, and goes back there.
    """
    from karl.sim.kinematics import solve_ik

    robot = require_safe(robot)
    cfg = cfg or load_calibration_config()
    v = cfg.views
    K = camera.intrinsics.K
    start = robot.joint_state().q
    frame = camera.read()
    if frame.rgb is None:
        raise KarlError("hand-eye calibration needs colour frames")
    det = detect_board(frame.rgb, K, cfg.board, v.min_corners)
    if det is None:
        raise KarlError("the ChArUco board is not in view: move the arm so the camera sees the whole board")
    T_base_cam0 = robot.T_base_flange() @ T_flange_cam_nominal
    sx, sy = cfg.board.size
    p_center = T_base_cam0 @ det[0] @ np.array([sx / 2, sy / 2, 0.0, 1.0])
    A, B, corners = [], [], []
    try:
        for k, T_base_cam in enumerate(view_poses(T_base_cam0, p_center[:3], v)):
            T_goal = T_base_cam @ invert(T_flange_cam_nominal)
            q_goal, err = solve_ik(T_goal, start)
            if err > 1e-5:  # a second start: where the arm is now (the previous view)
                q_goal, err = solve_ik(T_goal, robot.joint_state().q)
            if err > 1e-5:
                log.warning("view %d: no IK solution (residual %.2e), skipped", k, err)
                continue
            move_joints(robot, q_goal, v)
            f = camera.read()
            d = detect_board(f.rgb, K, cfg.board, v.min_corners)
            if d is None:
                log.warning("view %d: board not found, skipped", k)
                continue
            A.append(robot.T_base_flange())
            B.append(d[0])
            corners.append(d[1])
    except BaseException:
        robot.stop()
        raise
    move_joints(robot, start, v)
    res = solve_hand_eye(A, B, v.method)
    return dataclasses.replace(res, corners=corners)


# ----------------------------------------------------------------------------- writing the result
_TABLE = re.compile(r"^\[hand_eye\][^\n]*\n(?:(?!\[)[^\n]*\n?)*", re.MULTILINE)


def write_hand_eye(path: str | Path, result: HandEyeConfig) -> Path:
    """Store ``result`` as the ``[hand_eye]`` table of the camera config at ``path`` (replacing an earlier
    one, keeping everything else), then check that the file still loads."""
    from karl.sim.config import load_camera_config

    path = Path(path)
    text = path.read_text() if path.is_file() else ""
    if not text:
        raise KarlError(f"camera config not found: {path} (copy karl/config/camera.toml there first)")
    text = _TABLE.sub("", text).rstrip("\n") + "\n\n" + _table_text(result)
    path.write_text(text)
    load_camera_config.cache_clear()
    load_camera_config(path)
    return path


def _table_text(h: HandEyeConfig) -> str:
    def num(x: float) -> str:
        return repr(float(x))

    return (
        "[hand_eye]\n"
        "# Camera mount measured by `karl calibrate hand-eye`: T_flange_cam = (t m, q wxyz),\n"
        "# the optical frame (OpenCV axes) in the flange frame; residuals: spread of the board pose\n"
        "# over the views.\n"
        f"t_flange_cam = [{', '.join(num(x) for x in h.t_flange_cam)}]\n"
        f"q_flange_cam = [{', '.join(num(x) for x in h.q_flange_cam)}]\n"
        f'method = "{h.method}"\n'
        f"poses = {h.poses}\n"
        f"residual_mm = {num(h.residual_mm)}\n"
        f"residual_deg = {num(h.residual_deg)}\n"
        f'camera = "{h.camera}"\n'
        f'date = "{h.date}"\n'
    )


# ----------------------------------------------------------------------------- the simulated cell
def sim_setup(
    cfg: CalibrationConfig | None = None, *, image: tuple[int, int] = (640, 480), realtime: bool = False
):
    """A :class:`~karl.robot.sim.SimWorld` with the board on the table where the home camera's optical axis
    meets it, and its colour camera: ``(world, camera)``.  The object is parked out of view."""
    from karl.robot.sim import SimCamera, SimWorld, model_T_flange_cam

    cfg = cfg or load_calibration_config()
    world = SimWorld(
        None,
        motion=None,
        object_start="away",
        realtime=realtime,
        decorate=board_decorator(cfg.board, np.array([0.0, 0.0, BOARD_LIFT])),
    )
    T_world_cam = world.T_world_flange(world.q) @ model_T_flange_cam(world.model, world.info)
    p, z = T_world_cam[:3, 3], T_world_cam[:3, 2]
    hit = p + z * ((BOARD_LIFT - p[2]) / z[2])  # where the optical axis meets the board's plane
    bid = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, "charuco_board")
    world.model.body_pos[bid, :2] = hit[:2]
    world.advance_to(world.t)
    cam = SimCamera(world, rgb=True, noise=False, width=image[0], height=image[1])
    return world, cam


# ----------------------------------------------------------------------------- the command
def calibrate_cell(
    *,
    backend: str = "sim",
    host: str | None = None,
    camera: str | None = None,
    camera_config: Path | None = None,
    calibration_config: Path | None = None,
    safety_config: Path | None = None,
    write: bool = True,
) -> dict:
    """``karl calibrate hand-eye``: open the backends, calibrate, write ``[hand_eye]`` to the camera config.

    Simulation: the board is rendered where the home camera looks and the result is also compared with the
    model's mount (``sim_error_mm``, ``sim_error_deg``); it is written only to a ``camera_config`` named
    explicitly (marked ``camera = "sim"``, which the real camera refuses).  Hardware: the arm must
    start where the camera sees the whole board; ``camera.toml``'s designed mount (``mount_pos``,
    ``tilt_deg``) aims the views.
    """
    from karl.robot.backends import check_extras, open_camera, open_robot
    from karl.robot.sim import model_T_flange_cam
    from karl.sim.config import SceneConfig, load_camera_config
    from karl.sim.scene import build_scene

    camera = camera or ("sim" if backend == "sim" else "realsense")
    if (backend == "sim") != (camera == "sim"):
        raise KarlError("the simulated robot and camera go together: --backend sim with --camera sim")
    check_extras(backend, camera)
    cfg = load_calibration_config(Path(calibration_config) if calibration_config else None)
    cam_path = Path(camera_config) if camera_config else builtin_path("camera")
    cam_cfg = load_camera_config(cam_path)
    period = 0.05
    world = None
    if backend == "sim":
        world, cam = sim_setup(cfg)
        nominal = cam.T_flange_cam
    else:
        from karl.objects.spec import primitive_object

        obj = primitive_object("box")
        model, info = build_scene(obj, SceneConfig(object=obj.name, visual=False), camera_cfg=cam_cfg)
        nominal = model_T_flange_cam(model, info)
        cam = open_camera(camera, camera_config=cam_path, need_mount=False)
    try:
        robot = open_robot(
            backend, period_s=period, host=host, world=world, safety=safety_config, require_pose=False
        )
        try:
            res = calibrate(robot, cam, nominal, cfg)
        finally:
            robot.close()
    finally:
        cam.close()
    he = res.as_config("sim" if backend == "sim" else cam.intrinsics.model)
    out = {**dataclasses.asdict(he), "corners": res.corners, "T_flange_cam": res.T_flange_cam.tolist()}
    if backend == "sim":
        E = invert(nominal) @ res.T_flange_cam
        out["sim_error_mm"] = float(np.linalg.norm(E[:3, 3]) * 1e3)
        out["sim_error_deg"] = float(np.rad2deg(np.linalg.norm(quat_to_rotvec(mat_to_quat(E[:3, :3])))))
    if write and (
        backend != "sim" or camera_config is not None
    ):  # a simulated mount never lands in the built-in file
        out["written"] = str(write_hand_eye(cam_path, he))
    return out
