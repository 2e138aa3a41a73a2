"""Headless pybullet simulator of the grasp loop: a Franka Panda with a wrist camera, objects, grasps.

The simulator modules import no ROS; the bridge node wraps them. Modules:
- ``config``: :class:`SimConfig`, every physics/render/task setting with its unit;
- ``objects``: the ``pybullet_data`` object catalogue and its train/test split;
- ``camera_rig``: the hand → camera mount ``T_HAND_CAMERA``, intrinsics, pybullet matrices, depth;
- ``frames``: pose maths and the grasp-pose → hand-pose mapping;
- ``arm``: Panda IK and motion primitives; ``scene``: table and objects;
- ``rendering``: the wrist camera's renderer (EGL plugin or tiny); ``trial``: one grasp trial;
- ``world``: :class:`SimWorld`, which puts them together; ``records``: what it returns;
- ``floating_hand``, ``labelling``, ``dataset_gen``, ``label_check``: the synthetic grasp dataset
  (physics-verified labels in Jacquard's format; see DATASET.md).

ROS nodes and tools (these import rclpy): ``bridge`` (the simulator as ROS topics and services),
``trials`` (the grasp-trial runner, the README's main job), ``report``, ``make_sample_bags``.

``objects.test_objects`` is deliberately not re-exported here: a test module importing a name
that starts with ``test`` would have pytest collect it.
"""

from grasp_sim_bridge.camera_rig import T_HAND_CAMERA
from grasp_sim_bridge.config import SimConfig
from grasp_sim_bridge.frames import FINGERTIP_CENTRE_IN_HAND_M, hand_pose_from_grasp_pose, top_down_grasp_pose
from grasp_sim_bridge.objects import ObjectSpec, object_by_name, object_catalogue, objects_for_split, train_objects
from grasp_sim_bridge.records import Frame, GraspOutcome, MotionResult, SceneInfo
from grasp_sim_bridge.world import SimWorld, observation_hand_pose

__all__ = [
    "FINGERTIP_CENTRE_IN_HAND_M",
    "T_HAND_CAMERA",
    "Frame",
    "GraspOutcome",
    "MotionResult",
    "ObjectSpec",
    "SceneInfo",
    "SimConfig",
    "SimWorld",
    "hand_pose_from_grasp_pose",
    "object_by_name",
    "object_catalogue",
    "objects_for_split",
    "observation_hand_pose",
    "top_down_grasp_pose",
    "train_objects",
]
