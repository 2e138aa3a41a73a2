"""Named exceptions of ``aegdn_ros``."""

__all__ = ["BagError", "ConversionError"]


class ConversionError(ValueError):
    """A ROS message cannot be turned into arrays (unknown encoding, wrong size, bad intrinsics)."""


class BagError(Exception):
    """A bag cannot be read, written or used: missing, truncated, missing a topic, unknown message type."""
