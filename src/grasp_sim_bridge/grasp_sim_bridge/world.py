"""Headless pybullet world: a Franka Panda on a table, an eye-in-hand camera, objects, grasp trials.

``SimWorld`` owns its own ``BulletClient`` in DIRECT mode (no global pybullet state) and a seeded
generator; every random choice of a scene comes from ``reset(seed=...)``, so a seed reproduces a
scene. The robot's base frame is the world frame: ``panda_link0`` at the origin, standing on the
tabletop at ``table_top_z_m``.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from types import TracebackType
from typing import Any

import numpy as np
import pybullet
import pybullet_data
from numpy.typing import NDArray
from pybullet_utils import bullet_client

from aegdn_core.errors import InputError
from grasp_sim_bridge.arm import READY_JOINT_POSITIONS_RAD, PandaArm
from grasp_sim_bridge.camera_rig import (
    T_HAND_CAMERA,
    depth_from_buffer,
    intrinsics_from_fov,
    projection_matrix_from_intrinsics,
    view_matrix_from_pose,
)
from grasp_sim_bridge.config import SimConfig
from grasp_sim_bridge.frames import (
    as_transform,
    hand_pose_from_grasp_pose,
    pose_errors,
    yaw_flipped_grasp,
)
from grasp_sim_bridge.objects import PANDA_MAX_OPENING_M, ObjectSpec, Split, objects_for_split
from grasp_sim_bridge.records import Frame, GraspOutcome, MotionResult, SceneInfo
from grasp_sim_bridge.scene import SceneBuilder

__all__ = [
    "SimWorld",
    "observation_hand_pose",
]

_LOG = logging.getLogger(__name__)

_PANDA_URDF = "franka_panda/panda.urdf"
_MOTION_TIMEOUT_S = 5.0
_LIGHT_DISTANCE_M = 3.0
_TINY_PIXEL_SHIFT_PX = (0.5, -0.5)
_POSE_STREAM = 0
_OBJECT_STREAM = 1
_APPEARANCE_STREAM = 2


def observation_hand_pose(config: SimConfig) -> NDArray[np.float64]:
    """``T_base_hand`` with the camera ``observation_camera_height_m`` above the table, looking down.

    The image's up direction is the base +x (away from the robot), its right the base −y, as for
    an operator standing behind the robot.
    """
    T_base_camera = np.eye(4)
    T_base_camera[:3, 0] = (0.0, -1.0, 0.0)
    T_base_camera[:3, 1] = (-1.0, 0.0, 0.0)
    T_base_camera[:3, 2] = (0.0, 0.0, -1.0)
    x_m, y_m = config.observation_xy_m
    T_base_camera[:3, 3] = (x_m, y_m, config.table_top_z_m + config.observation_camera_height_m)
    return T_base_camera @ np.linalg.inv(T_HAND_CAMERA)


class SimWorld:
    """The simulator behind the grasp loop and the synthetic data; use as a context manager.

    ``seed`` (an int or a ``np.random.Generator``) drives the appearance randomisation and depth
    noise until the first ``reset``; ``reset(seed)`` then derives three independent streams from
    its seed: which objects, their poses, and appearance/noise.
    """

    def __init__(self, config: SimConfig | None = None, seed: int | np.random.Generator | None = None) -> None:
        self._config = config if config is not None else SimConfig()
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self._client: Any = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self._connected = True
        self._plugin_id = -1
        self._step_count = 0
        try:
            self._client.setAdditionalSearchPath(pybullet_data.getDataPath())
            self._client.setGravity(0.0, 0.0, -self._config.gravity_m_s2)
            self._client.setPhysicsEngineParameter(
                fixedTimeStep=self._config.time_step_s, numSolverIterations=self._config.solver_iterations
            )
            self._renderer_name, self._renderer_flag = self._start_renderer()
            self._scene = SceneBuilder(self._client, self._config, self._step)
            robot = self._client.loadURDF(_PANDA_URDF, [0.0, 0.0, self._config.table_top_z_m], useFixedBase=True)
            self._arm = PandaArm(self._client, robot, self._config, self._step)
            observation, position_m, orientation_rad = self._arm.solve_ik(
                observation_hand_pose(self._config), np.array(READY_JOINT_POSITIONS_RAD)
            )
            if position_m > self._config.position_tolerance_m or orientation_rad > self._config.orientation_tolerance_rad:
                raise InputError(
                    f"observation pose is out of reach ({position_m:.3f} m, {orientation_rad:.3f} rad off): "
                    "change observation_xy_m or observation_camera_height_m"
                )
            self._observation_q = observation
            self._arm.reset_joints(observation, PANDA_MAX_OPENING_M)
        except BaseException:
            self.close()
            raise
        self._K = intrinsics_from_fov(
            self._config.image_width_px, self._config.image_height_px, self._config.vertical_fov_deg
        )
        render_K = self._K.copy()
        if self._renderer_name == "tiny":
            # The tiny rasteriser samples half a pixel off the centres (measured: +0.5 px in u,
            # −0.5 px in v); moving the principal point the other way lands pixels on K.
            render_K[0, 2] -= _TINY_PIXEL_SHIFT_PX[0]
            render_K[1, 2] -= _TINY_PIXEL_SHIFT_PX[1]
        self._projection = projection_matrix_from_intrinsics(
            render_K, self._config.image_width_px, self._config.image_height_px,
            self._config.near_clip_m, self._config.far_clip_m,
        )

    # ---- lifetime ----------------------------------------------------------------------------

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Unload the renderer plugin and disconnect; safe to call twice."""
        if not self._connected:
            return
        if self._plugin_id >= 0:
            self._client.unloadPlugin(self._plugin_id)
            self._plugin_id = -1
        self._client.disconnect()
        self._connected = False

    # ---- properties --------------------------------------------------------------------------

    @property
    def config(self) -> SimConfig:
        """The settings this world was built with."""
        return self._config

    @property
    def client(self) -> Any:
        """The world's own ``BulletClient`` (for tests and ground-truth queries)."""
        return self._client

    @property
    def renderer_name(self) -> str:
        """``"egl"`` (EGL plugin, OpenGL) or ``"tiny"`` (pybullet's CPU rasteriser)."""
        return self._renderer_name

    @property
    def robot_id(self) -> int:
        """pybullet body id of the Panda."""
        return self._arm.robot_id

    @property
    def object_ids(self) -> tuple[int, ...]:
        """Body ids of the objects now in the scene."""
        return self._scene.object_ids

    @property
    def sim_time_s(self) -> float:
        """Simulated time since construction: steps taken × ``time_step_s``."""
        return self._step_count * self._config.time_step_s

    @property
    def intrinsics(self) -> NDArray[np.float64]:
        """The camera's 3×3 ``K``."""
        return self._K.copy()

    @property
    def observation_joint_positions(self) -> NDArray[np.float64]:
        """Arm joints (rad) of the observation pose."""
        return self._observation_q.copy()

    # ---- scenes ------------------------------------------------------------------------------

    def reset(
        self,
        seed: int,
        n_objects: int = 1,
        split: Split = "test",
        objects: tuple[ObjectSpec, ...] | None = None,
    ) -> SceneInfo:
        """New scene: remove old objects, arm to the observation pose, drop objects, let them settle.

        ``objects`` chooses the objects (then ``n_objects`` is ignored); otherwise ``n_objects``
        distinct objects of ``split`` are drawn. ``n_objects > 1`` makes clutter.
        """
        if seed < 0:
            raise InputError(f"seed must be >= 0, got {seed}")
        chosen = objects if objects is not None else self._sample_objects(seed, n_objects, split)
        if not chosen:
            raise InputError("a scene needs at least one object")
        # Separate streams, so switching appearance randomisation on does not move the objects.
        pose_rng = np.random.default_rng([seed, _POSE_STREAM])
        self._rng = np.random.default_rng([seed, _APPEARANCE_STREAM])
        self._scene.clear()
        self._arm.reset_joints(self._observation_q, PANDA_MAX_OPENING_M)
        body_ids = self._scene.drop(chosen, pose_rng, self._rng)
        return SceneInfo(
            seed=seed,
            split=split if objects is None else "custom",
            body_ids=body_ids,
            specs=tuple(chosen),
            poses=tuple(self._scene.object_pose(body) for body in body_ids),
        )

    def _sample_objects(self, seed: int, n_objects: int, split: Split) -> tuple[ObjectSpec, ...]:
        pool = objects_for_split(split)
        if not 1 <= n_objects <= len(pool):
            raise InputError(f"n_objects must lie in [1, {len(pool)}] for split {split!r}, got {n_objects}")
        picks = np.random.default_rng([seed, _OBJECT_STREAM]).choice(len(pool), size=n_objects, replace=False)
        return tuple(pool[int(index)] for index in picks)

    def object_pose(self, body_id: int) -> NDArray[np.float64]:
        """``T_base_object`` (4×4) of an object's URDF base link (not its centre of mass)."""
        return self._scene.object_pose(body_id)

    def remove_object(self, body_id: int) -> None:
        """Take an object out of the scene (e.g. after a successful pick in clutter)."""
        self._scene.remove(body_id)

    def step(self, steps: int = 1) -> None:
        """Advance the physics by ``steps`` fixed time steps."""
        self._step(steps)

    def _step(self, steps: int) -> None:
        for _ in range(steps):
            self._client.stepSimulation()
        self._step_count += steps

    # ---- camera ------------------------------------------------------------------------------

    def render(self) -> Frame:
        """One frame from the wrist camera at the current hand pose."""
        config = self._config
        T_base_hand = self._arm.hand_pose()
        view = view_matrix_from_pose(T_base_hand @ T_HAND_CAMERA)
        light: dict[str, Any] = {}
        if config.randomize_appearance:
            direction = self._rng.normal(size=3)
            direction[2] = abs(direction[2]) + 0.5
            light = {
                "lightDirection": (direction / np.linalg.norm(direction) * _LIGHT_DISTANCE_M).tolist(),
                "lightColor": self._rng.uniform(0.7, 1.0, size=3).tolist(),
                "lightAmbientCoeff": float(self._rng.uniform(0.4, 0.8)),
                "lightDiffuseCoeff": float(self._rng.uniform(0.3, 0.7)),
                "lightSpecularCoeff": float(self._rng.uniform(0.0, 0.3)),
            }
        width, height = config.image_width_px, config.image_height_px
        _, _, rgba, depth_buffer, segmentation = self._client.getCameraImage(
            width, height, view, self._projection, renderer=self._renderer_flag, **light
        )
        depth_m = depth_from_buffer(np.reshape(depth_buffer, (height, width)), config.near_clip_m, config.far_clip_m)
        if config.depth_noise_std_m > 0.0:
            depth_m = depth_m + self._rng.normal(0.0, config.depth_noise_std_m, size=depth_m.shape).astype(np.float32)
        return Frame(
            rgb=np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3],
            depth_m=depth_m,
            K=self._K,
            T_base_hand=T_base_hand,
            T_hand_camera=T_HAND_CAMERA,
            segmentation=np.reshape(np.asarray(segmentation), (height, width)).astype(np.int32),
            sim_time_s=self.sim_time_s,
        )

    def _start_renderer(self) -> tuple[str, int]:
        choice = self._config.renderer
        if choice in ("auto", "egl"):
            spec = importlib.util.find_spec("eglRenderer")
            if spec is not None and spec.origin is not None:
                self._plugin_id = self._client.loadPlugin(spec.origin, "_eglRendererPlugin")
            if self._plugin_id >= 0:
                _LOG.info("rendering with the EGL plugin (%s)", spec.origin if spec else "?")
                return "egl", pybullet.ER_BULLET_HARDWARE_OPENGL
            if choice == "egl":
                raise InputError("renderer 'egl' was requested but the eglRenderer plugin could not be loaded")
            _LOG.warning("EGL plugin unavailable; falling back to ER_TINY_RENDERER (slower)")
        _LOG.info("rendering with ER_TINY_RENDERER")
        return "tiny", pybullet.ER_TINY_RENDERER

    # ---- motion primitives -------------------------------------------------------------------

    def hand_pose(self) -> NDArray[np.float64]:
        """``T_base_hand`` (4×4) now."""
        return self._arm.hand_pose()

    def joint_state(self) -> tuple[tuple[str, ...], NDArray[np.float64], NDArray[np.float64]]:
        """``(names, positions, velocities)`` of the 7 arm and 2 finger joints."""
        return self._arm.joint_state()

    def move_hand_to(self, T_base_hand_target: NDArray[np.floating], timeout_s: float = _MOTION_TIMEOUT_S) -> MotionResult:
        """Free-space move of the hand (IK + joint position control); see ``PandaArm.move_hand_to``."""
        return self._arm.move_hand_to(T_base_hand_target, timeout_s)

    def move_hand_linear(
        self, T_base_hand_target: NDArray[np.floating], timeout_s: float = _MOTION_TIMEOUT_S
    ) -> MotionResult:
        """Straight-line Cartesian move through closely spaced IK waypoints."""
        return self._arm.move_hand_linear(T_base_hand_target, timeout_s)

    def move_to_observation(self, timeout_s: float = _MOTION_TIMEOUT_S) -> MotionResult:
        """Free-space move back to the observation pose."""
        return self._arm.move_hand_to(observation_hand_pose(self._config), timeout_s)

    def set_gripper_opening(self, opening_m: float) -> MotionResult:
        """Open or close the fingers to ``opening_m`` apart (0 … 0.08 m)."""
        return self._arm.set_gripper_opening(opening_m)

    def close_gripper(self) -> float:
        """Close until the fingers stall on something; returns the finger width (m).

        The objects' rest heights for :meth:`grasp_outcome` are taken just before closing.
        """
        self._scene.record_rest_heights()
        return self._arm.close_gripper()

    def grasp_outcome(self, body_id: int) -> GraspOutcome:
        """Hold the current pose ``hold_time_s``, then judge whether ``body_id`` is held aloft.

        Success: the object's height gain over its rest height is at least ``lift_height_m`` and a
        finger still touches it.
        """
        rest_z_m = self._scene.rest_height(body_id)
        self._step(math.ceil(self._config.hold_time_s / self._config.time_step_s))
        return self._judge(body_id, rest_z_m)

    def _judge(self, body_id: int, rest_z_m: float) -> GraspOutcome:
        gain_m = self._scene.centre_height(body_id) - rest_z_m
        in_contact = any(self._arm.fingers_touching(body_id))
        width_m = self._arm.finger_width_m()
        lifted = gain_m >= self._config.lift_height_m
        success = lifted and in_contact
        message = (
            f"{'held' if success else 'not held'}: height gain {gain_m * 1000:.1f} mm "
            f"(need {self._config.lift_height_m * 1000:.0f}), finger contact {in_contact}, width {width_m * 1000:.1f} mm"
        )
        return GraspOutcome(success, body_id, gain_m, in_contact, width_m, message)

    def execute_top_down_grasp(
        self, T_base_grasp: NDArray[np.floating], opening_m: float, timeout_s: float = _MOTION_TIMEOUT_S
    ) -> GraspOutcome:
        """Pre-grasp above (−approach), open, descend in a line, close, lift, hold, judge.

        ``T_base_grasp`` follows :mod:`grasp_sim_bridge.frames` (z approach, y closing line, origin
        between the fingertips). Of the grasp and its half-turn (the same grasp for parallel jaws)
        the one nearer the current hand yaw is executed. The outcome is that of the object lifted
        highest, or body id −1 when the scene is empty.
        """
        grasp = as_transform(T_base_grasp, "T_base_grasp")
        current = self._arm.hand_pose()
        candidates = [hand_pose_from_grasp_pose(grasp), hand_pose_from_grasp_pose(yaw_flipped_grasp(grasp))]
        hand_goal = min(candidates, key=lambda pose: pose_errors(current, pose)[1])
        _, ik_position_m, ik_orientation_rad = self._arm.solve_ik(hand_goal)
        if ik_position_m > self._config.position_tolerance_m or ik_orientation_rad > self._config.orientation_tolerance_rad:
            return self._failed_trial(f"grasp pose unreachable ({ik_position_m:.3f} m, {ik_orientation_rad:.3f} rad off)")
        if not 0.0 < opening_m <= PANDA_MAX_OPENING_M:
            return self._failed_trial(f"opening {opening_m:.4f} m is outside (0, {PANDA_MAX_OPENING_M}] m")
        pregrasp = hand_goal.copy()
        pregrasp[:3, 3] -= self._config.pregrasp_distance_m * hand_goal[:3, 2]
        self._arm.set_gripper_opening(opening_m)
        approach = self._arm.move_hand_to(pregrasp, timeout_s)
        if not approach.reached:
            return self._failed_trial(f"pre-grasp not reached: {approach.message}")
        descent = self._arm.move_hand_linear(hand_goal, timeout_s)
        if not descent.reached:
            # Fingers touching the object or the table stop the descent short; closing still tries.
            _LOG.info("descent stopped short: %s", descent.message)
        self.close_gripper()
        lift_goal = self._arm.hand_pose()
        lift_goal[2, 3] += self._config.lift_distance_m
        self._arm.move_hand_linear(lift_goal, timeout_s)
        self._step(math.ceil(self._config.hold_time_s / self._config.time_step_s))
        outcomes = [self._judge(body, self._scene.rest_height(body)) for body in self._scene.object_ids]
        if not outcomes:
            return self._failed_trial("no object in the scene")
        return max(outcomes, key=lambda outcome: (outcome.success, outcome.height_gain_m))

    def _failed_trial(self, reason: str) -> GraspOutcome:
        return GraspOutcome(False, -1, 0.0, False, self._arm.finger_width_m(), reason)
