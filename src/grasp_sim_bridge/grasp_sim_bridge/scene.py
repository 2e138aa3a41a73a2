"""The static surroundings (floor, table) and the dynamic objects of a pybullet grasping scene."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from aegdn_core.errors import InputError
from grasp_sim_bridge.config import SimConfig
from grasp_sim_bridge.frames import transform_from_pose
from grasp_sim_bridge.objects import ObjectSpec

__all__ = [
    "TABLE_URDF_TOP_Z_M",
    "SceneBuilder",
]

_LOG = logging.getLogger(__name__)

TABLE_URDF_TOP_Z_M = 0.625
"""Top of ``table/table.urdf`` above its origin: a 1.5 × 1 × 0.05 m box centred at z = 0.6 m."""

_DROP_PAUSE_S = 0.25
_FELL_OFF_MARGIN_M = 0.05


class SceneBuilder:
    """Loads the floor and table once, then drops, tracks and removes objects for each scene."""

    def __init__(self, client: Any, config: SimConfig, step: Callable[[int], None]) -> None:
        self._client = client
        self._config = config
        self._step = step
        floor_z_m = config.table_top_z_m - TABLE_URDF_TOP_Z_M
        self._plane = client.loadURDF("plane.urdf", [0.0, 0.0, floor_z_m])
        centre_x_m, centre_y_m = config.table_centre_xy_m
        self._table = client.loadURDF("table/table.urdf", [centre_x_m, centre_y_m, floor_z_m], useFixedBase=True)
        self._table_rgba = client.getVisualShapeData(self._table)[0][7]
        self._objects: list[int] = []
        self._rest_z_m: dict[int, float] = {}

    @property
    def object_ids(self) -> tuple[int, ...]:
        """Body ids of the objects now in the scene, in drop order."""
        return tuple(self._objects)

    @property
    def table_id(self) -> int:
        """pybullet body id of the table."""
        return self._table

    def clear(self) -> None:
        """Remove every object."""
        for body in self._objects:
            self._client.removeBody(body)
        self._objects.clear()
        self._rest_z_m.clear()

    def remove(self, body_id: int) -> None:
        """Remove one object."""
        self._check(body_id)
        self._client.removeBody(body_id)
        self._objects.remove(body_id)
        self._rest_z_m.pop(body_id, None)

    def drop(
        self, specs: Sequence[ObjectSpec], pose_rng: np.random.Generator, appearance_rng: np.random.Generator
    ) -> tuple[int, ...]:
        """Drop ``specs`` one by one at random poses over the workspace, then let everything settle.

        Colours are drawn from ``appearance_rng`` when appearance randomisation is on.
        """
        config = self._config
        low = np.array(config.workspace_min_xy_m)
        high = np.array(config.workspace_max_xy_m)
        if config.randomize_appearance:
            self._client.changeVisualShape(self._table, -1, rgbaColor=[*appearance_rng.uniform(0.3, 1.0, size=3), 1.0])
        else:
            self._client.changeVisualShape(self._table, -1, rgbaColor=list(self._table_rgba))
        for spec in specs:
            xy_m = pose_rng.uniform(low, high)
            # Half the longest side of clearance: the object starts clear of the table in any orientation.
            z_m = config.table_top_z_m + config.drop_height_m + spec.size_m[2] / 2
            quaternion = Rotation.random(random_state=pose_rng).as_quat()
            body = self._client.loadURDF(
                spec.urdf_path, [float(xy_m[0]), float(xy_m[1]), z_m], quaternion.tolist(), globalScaling=spec.scale
            )
            self._client.changeDynamics(
                body,
                -1,
                lateralFriction=config.object_lateral_friction,
                spinningFriction=config.object_spinning_friction_m,
                rollingFriction=config.object_rolling_friction_m,
            )
            if config.randomize_appearance:
                self._client.changeVisualShape(body, -1, rgbaColor=[*appearance_rng.uniform(0.05, 1.0, size=3), 1.0])
            self._objects.append(body)
            self._step(round(_DROP_PAUSE_S / config.time_step_s))
        self._settle()
        for body in self._objects:
            if self.centre_height(body) < config.table_top_z_m - _FELL_OFF_MARGIN_M:
                _LOG.warning("object %d fell off the table", body)
        self.record_rest_heights()
        return tuple(self._objects)

    def _settle(self) -> None:
        max_steps = round(self._config.max_settle_time_s / self._config.time_step_s)
        for _ in range(max_steps):
            speeds = [np.linalg.norm(self._client.getBaseVelocity(body)[0]) for body in self._objects]
            if not speeds or max(speeds) < self._config.settle_speed_m_s:
                return
            self._step(1)

    def object_pose(self, body_id: int) -> NDArray[np.float64]:
        """``T_base_object`` of the URDF base link; pybullet reports the centre of mass instead."""
        self._check(body_id)
        position, orientation = self._client.getBasePositionAndOrientation(body_id)
        inertial_position, inertial_orientation = self._client.getDynamicsInfo(body_id, -1)[3:5]
        T_base_com = transform_from_pose(position, orientation)
        T_link_com = transform_from_pose(inertial_position, inertial_orientation)
        return T_base_com @ np.linalg.inv(T_link_com)

    def centre_height(self, body_id: int) -> float:
        """Height (m) of an object's centre of mass."""
        self._check(body_id)
        return float(self._client.getBasePositionAndOrientation(body_id)[0][2])

    def record_rest_heights(self) -> None:
        """Remember every object's centre height now, the reference of the lift test."""
        self._rest_z_m = {body: self.centre_height(body) for body in self._objects}

    def rest_height(self, body_id: int) -> float:
        """Centre height recorded at the last settle or gripper close."""
        self._check(body_id)
        return self._rest_z_m[body_id]

    def _check(self, body_id: int) -> None:
        if body_id not in self._objects:
            raise InputError(f"body {body_id} is not an object of this scene (objects: {self._objects})")
