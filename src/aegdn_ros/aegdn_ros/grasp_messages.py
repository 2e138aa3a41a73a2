"""From the core's :class:`~aegdn_core.pipeline.Detection` to the detector's output messages; pure functions.

- ``aegdn_interfaces/GraspArray``: every located candidate, best first, pose in the header's frame;
- ``geometry_msgs/PoseStamped``: the best grasp;
- ``visualization_msgs/MarkerArray``: one gripper-shaped ``LINE_LIST`` per grasp, drawn in the grasp's
  own frame (z = approach, y = closing line, origin between the fingertips at grasp depth): two fingers
  ending at the grasp depth, the jaw edge across each fingertip, the palm joining the fingers and a
  stem behind it. A ``DELETEALL`` comes first so markers of an earlier frame never linger.
"""

from __future__ import annotations

from geometry_msgs.msg import Point, PoseStamped
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from aegdn_core.pipeline import Detection, GraspCandidate
from aegdn_interfaces.msg import Grasp, GraspArray
from aegdn_ros.conversions import matrix_to_pose
from aegdn_ros.errors import ConversionError

__all__ = [
    "FINGER_LENGTH_M",
    "MARKER_LINE_WIDTH_M",
    "MARKER_NAMESPACE",
    "STEM_LENGTH_M",
    "best_grasp_pose",
    "candidate_to_grasp",
    "detection_to_grasp_array",
    "grasp_markers",
    "gripper_points",
]

FINGER_LENGTH_M = 0.04
"""Drawn finger length, from the palm to the fingertip at grasp depth."""
STEM_LENGTH_M = 0.03
"""Drawn length of the wrist stem behind the palm."""
MARKER_LINE_WIDTH_M = 0.003
MARKER_NAMESPACE = "grasps"
_MIN_DRAWN_OPENING_M = 0.002
"""A closed (zero-width) prediction is still drawn as two visible fingers."""


def candidate_to_grasp(candidate: GraspCandidate) -> Grasp:
    """The message of one located candidate, with its pose in the base frame."""
    pose = candidate.in_base
    rect = candidate.image.rectangle
    if pose is None:
        reason = candidate.rejection or "it was detected without a camera pose"
        raise ConversionError(
            f"grasp at pixel ({rect.center_x:.1f}, {rect.center_y:.1f}) has no base-frame pose: {reason}"
        )
    return Grasp(
        pose=matrix_to_pose(pose.T_frame_grasp),
        opening_width_m=float(pose.opening_m),
        jaw_size_m=float(pose.jaw_m),
        quality=float(candidate.image.quality),
        center_x_px=float(rect.center_x),
        center_y_px=float(rect.center_y),
        angle_rad=float(rect.angle_rad),
        opening_width_px=float(rect.opening_px),
        jaw_size_px=float(rect.jaw_px),
    )


def detection_to_grasp_array(detection: Detection, header: Header) -> GraspArray:
    """Every candidate with a base-frame pose, best first (the detector's order), under ``header``.

    Candidates without a pose (no valid depth near them) are left out; the caller reports them.
    ``header.frame_id`` must be the frame the poses are in.
    """
    located = [c for c in detection.candidates if c.in_base is not None]
    frames = {c.in_base.frame for c in located if c.in_base is not None}
    if frames - {header.frame_id}:
        raise ConversionError(f"grasp poses are in frames {sorted(frames)} but the header says {header.frame_id!r}")
    return GraspArray(header=header, grasps=[candidate_to_grasp(c) for c in located])


def best_grasp_pose(grasps: GraspArray) -> PoseStamped | None:
    """The first (best) grasp's pose under the array's header; None when the array is empty."""
    if not grasps.grasps:
        return None
    return PoseStamped(header=grasps.header, pose=grasps.grasps[0].pose)


def gripper_points(opening_m: float, jaw_m: float) -> list[Point]:
    """Segment end points (pairs) of a gripper in its grasp frame, for a ``LINE_LIST``."""
    half_open = max(opening_m, _MIN_DRAWN_OPENING_M) / 2.0
    half_jaw = jaw_m / 2.0
    palm_z = -FINGER_LENGTH_M
    segments = [
        ((0.0, -half_open, palm_z), (0.0, -half_open, 0.0)),  # finger
        ((0.0, half_open, palm_z), (0.0, half_open, 0.0)),  # finger
        ((-half_jaw, -half_open, 0.0), (half_jaw, -half_open, 0.0)),  # jaw edge at the fingertip
        ((-half_jaw, half_open, 0.0), (half_jaw, half_open, 0.0)),  # jaw edge at the fingertip
        ((0.0, -half_open, palm_z), (0.0, half_open, palm_z)),  # palm
        ((0.0, 0.0, palm_z), (0.0, 0.0, palm_z - STEM_LENGTH_M)),  # stem
    ]
    return [Point(x=x, y=y, z=z) for segment in segments for (x, y, z) in segment]


def _quality_colour(quality: float) -> ColorRGBA:
    # Red for poor, green for good; quality is clipped to [0, 1] because untrained maps leave it.
    q = min(max(quality, 0.0), 1.0)
    return ColorRGBA(r=1.0 - q, g=q, b=0.0, a=1.0)


def grasp_markers(grasps: GraspArray, namespace: str = MARKER_NAMESPACE) -> MarkerArray:
    """A ``DELETEALL`` then one gripper ``LINE_LIST`` per grasp (id = rank), coloured by quality."""
    markers = [Marker(header=grasps.header, ns=namespace, action=Marker.DELETEALL)]
    for rank, grasp in enumerate(grasps.grasps):
        marker = Marker(header=grasps.header, ns=namespace, id=rank, type=Marker.LINE_LIST, action=Marker.ADD)
        marker.pose = grasp.pose
        marker.scale.x = MARKER_LINE_WIDTH_M
        marker.color = _quality_colour(float(grasp.quality))
        marker.points = gripper_points(float(grasp.opening_width_m), float(grasp.jaw_size_m))
        markers.append(marker)
    return MarkerArray(markers=markers)
