"""Start the AE-GDN grasp detector with the package's parameter file (for full ROS 2 installs with launch_ros).

ros2 launch aegdn_ros detector.launch.py params_file:=/path/to/my.yaml camera:=/camera
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    """The detector node, its parameters from ``params_file``, its camera topics under ``camera``."""
    default_params = Path(get_package_share_directory("aegdn_ros")) / "config" / "detector.yaml"
    camera = LaunchConfiguration("camera")
    return LaunchDescription(
        [
            DeclareLaunchArgument("params_file", default_value=str(default_params), description="parameter file"),
            DeclareLaunchArgument("camera", default_value="camera", description="namespace of the camera driver"),
            Node(
                package="aegdn_ros",
                executable="detector",
                name="detector",
                output="screen",
                parameters=[LaunchConfiguration("params_file")],
                remappings=[
                    ("camera/color/image_raw", PathJoinSubstitution([camera, "color", "image_raw"])),
                    (
                        "camera/aligned_depth_to_color/image_raw",
                        PathJoinSubstitution([camera, "aligned_depth_to_color", "image_raw"]),
                    ),
                    ("camera/color/camera_info", PathJoinSubstitution([camera, "color", "camera_info"])),
                ],
            ),
        ]
    )
