"""Named exceptions of ``aegdn_ros``."""

__all__ = ["ConversionError"]


class ConversionError(ValueError):
    """A ROS message cannot be turned into arrays (unknown encoding, wrong size, bad intrinsics)."""
