"""Message ⇄ array conversion, without a ROS graph."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, Quaternion
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from aegdn_core.camera import matrix_from_xyz_quat
from aegdn_ros.conversions import (
    array_to_image,
    camera_info_to_intrinsics,
    color_to_rgb,
    depth_to_metres,
    image_to_array,
    matrix_to_pose,
    ns_to_time,
    pose_to_matrix,
    time_to_ns,
)
from aegdn_ros.errors import ConversionError

HEIGHT, WIDTH = 4, 5


def _rgb() -> np.ndarray:
    return np.arange(HEIGHT * WIDTH * 3, dtype=np.uint8).reshape(HEIGHT, WIDTH, 3)


def _raw_image(
    data: bytes, encoding: str, step: int, height: int = HEIGHT, width: int = WIDTH, big: bool = False
) -> Image:
    msg = Image(height=height, width=width, encoding=encoding, step=step, is_bigendian=int(big))
    msg.data = data
    return msg


@pytest.mark.parametrize(
    ("encoding", "array"),
    [
        ("rgb8", np.arange(HEIGHT * WIDTH * 3, dtype=np.uint8).reshape(HEIGHT, WIDTH, 3)),
        ("bgr8", np.arange(HEIGHT * WIDTH * 3, dtype=np.uint8).reshape(HEIGHT, WIDTH, 3)),
        ("mono8", np.arange(HEIGHT * WIDTH, dtype=np.uint8).reshape(HEIGHT, WIDTH)),
        ("32FC1", np.linspace(0.1, 2.0, HEIGHT * WIDTH, dtype=np.float32).reshape(HEIGHT, WIDTH)),
        ("16UC1", np.arange(HEIGHT * WIDTH, dtype=np.uint16).reshape(HEIGHT, WIDTH) * 300),
        ("mono16", np.arange(HEIGHT * WIDTH, dtype=np.uint16).reshape(HEIGHT, WIDTH) * 7),
    ],
)
def test_every_encoding_survives_a_round_trip_through_an_image_message(encoding: str, array: np.ndarray) -> None:
    msg = array_to_image(array, encoding)
    assert (msg.height, msg.width, msg.encoding) == (HEIGHT, WIDTH, encoding)
    assert msg.step == WIDTH * (array.shape[2] if array.ndim == 3 else 1) * array.dtype.itemsize
    back = image_to_array(msg)
    assert back.dtype == array.dtype
    np.testing.assert_array_equal(back, array)


def test_array_to_image_keeps_the_header() -> None:
    header = Header(stamp=Time(sec=3, nanosec=4), frame_id="camera_color_optical_frame")
    msg = array_to_image(_rgb(), "rgb8", header)
    assert msg.header.frame_id == "camera_color_optical_frame"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 4)


def test_reading_an_image_views_its_bytes_without_copying_them() -> None:
    msg = array_to_image(_rgb(), "rgb8")
    view = image_to_array(msg)
    assert not view.flags.owndata
    msg.data[0] = 99  # the view sees the message's own buffer change
    assert view[0, 0, 0] == 99


def test_bgr8_is_turned_into_rgb_order() -> None:
    rgb = _rgb()
    msg = array_to_image(rgb[:, :, ::-1], "bgr8")
    np.testing.assert_array_equal(color_to_rgb(msg), rgb)


def test_rgb8_colour_comes_back_unchanged() -> None:
    rgb = _rgb()
    np.testing.assert_array_equal(color_to_rgb(array_to_image(rgb, "rgb8")), rgb)


def test_a_depth_encoding_is_not_accepted_as_colour() -> None:
    msg = array_to_image(np.ones((HEIGHT, WIDTH), np.float32), "32FC1")
    with pytest.raises(ConversionError, match="colour image has encoding '32FC1'"):
        color_to_rgb(msg)


def test_16uc1_millimetres_become_metres_with_zero_as_nan() -> None:
    millimetres = np.array([[0, 500], [1234, 65535]], dtype=np.uint16)
    depth = depth_to_metres(array_to_image(millimetres, "16UC1"))
    assert depth.dtype == np.float32
    assert math.isnan(depth[0, 0])
    np.testing.assert_allclose(depth[[0, 1, 1], [1, 0, 1]], [0.5, 1.234, 65.535], rtol=1e-6)


def test_32fc1_depth_keeps_metres_and_marks_nan_zero_and_negative_invalid() -> None:
    metres = np.array([[0.5, np.nan], [0.0, -1.0]], dtype=np.float32)
    depth = depth_to_metres(array_to_image(metres, "32FC1"))
    assert depth[0, 0] == pytest.approx(0.5)
    assert np.isnan(depth[[0, 1, 1], [1, 0, 1]]).all()


def test_16uc1_and_32fc1_of_the_same_scene_give_identical_metres() -> None:
    millimetres = np.array([[600, 0], [655, 700]], dtype=np.uint16)
    metres = millimetres.astype(np.float32) / np.float32(1000.0)
    metres[millimetres == 0] = np.nan
    from_16 = depth_to_metres(array_to_image(millimetres, "16UC1"))
    from_32 = depth_to_metres(array_to_image(metres, "32FC1"))
    np.testing.assert_array_equal(from_16, from_32)


def test_a_colour_encoding_is_not_accepted_as_depth() -> None:
    with pytest.raises(ConversionError, match="depth image has encoding 'rgb8'"):
        depth_to_metres(array_to_image(_rgb(), "rgb8"))


@pytest.mark.parametrize(("encoding", "dtype"), [("16UC1", ">u2"), ("32FC1", ">f4")])
def test_big_endian_images_are_read_in_native_byte_order(encoding: str, dtype: str) -> None:
    values = np.arange(1, HEIGHT * WIDTH + 1).reshape(HEIGHT, WIDTH).astype(dtype)
    msg = _raw_image(values.tobytes(), encoding, step=WIDTH * 2 if encoding == "16UC1" else WIDTH * 4, big=True)
    array = image_to_array(msg)
    assert array.dtype.isnative
    np.testing.assert_array_equal(array, values.astype(values.dtype.newbyteorder("=")))


def test_row_padding_in_the_step_is_skipped() -> None:
    rgb = _rgb()
    padding = 3
    rows = np.zeros((HEIGHT, WIDTH * 3 + padding), dtype=np.uint8)
    rows[:, : WIDTH * 3] = rgb.reshape(HEIGHT, -1)
    msg = _raw_image(rows.tobytes(), "rgb8", step=WIDTH * 3 + padding)
    np.testing.assert_array_equal(image_to_array(msg), rgb)


def test_a_step_shorter_than_a_row_is_refused() -> None:
    msg = _raw_image(bytes(HEIGHT * WIDTH * 3), "rgb8", step=WIDTH * 3 - 1)
    with pytest.raises(ConversionError, match="needs step >= 15"):
        image_to_array(msg)


def test_too_few_bytes_for_the_stated_size_are_refused() -> None:
    msg = _raw_image(bytes(HEIGHT * WIDTH * 3 - 1), "rgb8", step=WIDTH * 3)
    with pytest.raises(ConversionError, match="got step 15 and 59 bytes"):
        image_to_array(msg)


def test_an_unknown_encoding_is_refused_by_name() -> None:
    msg = _raw_image(bytes(HEIGHT * WIDTH * 2), "yuv422", step=WIDTH * 2)
    with pytest.raises(ConversionError, match="unsupported image encoding 'yuv422'"):
        image_to_array(msg)


def test_an_empty_image_is_refused() -> None:
    msg = _raw_image(b"", "rgb8", step=0, height=0, width=0)
    with pytest.raises(ConversionError, match="empty rgb8 image"):
        image_to_array(msg)


def test_writing_an_unknown_encoding_is_refused() -> None:
    with pytest.raises(ConversionError, match="unsupported image encoding 'rgba8'"):
        array_to_image(_rgb(), "rgba8")


def test_writing_an_array_with_the_wrong_channel_count_is_refused() -> None:
    with pytest.raises(ConversionError, match="rgb8 needs 3 channel"):
        array_to_image(np.zeros((HEIGHT, WIDTH), np.uint8), "rgb8")


def test_camera_info_gives_the_intrinsics_of_k() -> None:
    info = CameraInfo(width=640, height=480, k=[615.0, 0.0, 320.5, 0.0, 616.0, 240.5, 0.0, 0.0, 1.0])
    intrinsics = camera_info_to_intrinsics(info)
    assert (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy) == (615.0, 616.0, 320.5, 240.5)
    assert (intrinsics.width, intrinsics.height) == (640, 480)


def test_camera_info_with_zero_focal_length_is_refused() -> None:
    info = CameraInfo(width=640, height=480)  # k defaults to all zeros
    with pytest.raises(ConversionError, match="unusable CameraInfo: camera fx must be finite and positive"):
        camera_info_to_intrinsics(info)


def test_stamps_convert_to_nanoseconds_and_back() -> None:
    stamp = Time(sec=1_700_000_000, nanosec=123_456_789)
    ns = time_to_ns(stamp)
    assert ns == 1_700_000_000_123_456_789
    back = ns_to_time(ns)
    assert (back.sec, back.nanosec) == (stamp.sec, stamp.nanosec)


def test_a_pose_survives_a_round_trip_through_a_matrix() -> None:
    T = matrix_from_xyz_quat([0.1, -0.2, 0.3, 0.2, -0.4, 0.1, 0.9])
    pose = matrix_to_pose(T)
    np.testing.assert_allclose(pose_to_matrix(pose), T, atol=1e-12)
    assert pose.orientation.w > 0


def test_a_pose_with_a_zero_quaternion_is_refused() -> None:
    with pytest.raises(ConversionError, match="unusable pose: quaternion norm must be non-zero"):
        pose_to_matrix(Pose(orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)))
