"""Named exceptions of ``aegdn_core``; callers catch these, never bare ``Exception``."""

__all__ = [
    "AegdnError",
    "CheckpointError",
    "DatasetError",
    "InputError",
]


class AegdnError(Exception):
    """Base class of every error raised by ``aegdn_core``."""


class CheckpointError(AegdnError):
    """A checkpoint is missing, malformed, unsafe or does not fit the requested model."""


class DatasetError(AegdnError):
    """A dataset file is missing or does not follow its format."""


class InputError(AegdnError):
    """An image, depth map or camera model given to the pipeline cannot be used."""
