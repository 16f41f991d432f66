"""User-facing errors: each carries a message the CLI prints as one line."""


class SeagrassError(Exception):
    """An error the user can act on (bad input, missing file, mismatched model)."""


class ImageError(SeagrassError):
    """An image could not be decoded or is not acceptable."""


class DiskFull(SeagrassError):
    """A file could not be written because its disk (or quota) is full."""


class GridError(SeagrassError):
    """A patch grid is invalid for the image it is applied to."""


class BundleError(SeagrassError):
    """A model bundle is missing, corrupt, too new or does not fit the project."""


class TrainingError(SeagrassError):
    """Training cannot start or go on (bad data, bad settings, unusable checkpoint)."""


class CheckpointMismatch(TrainingError):
    """A training checkpoint cannot be resumed (unreadable, other settings, other model);
    starting the run over is the way on."""


class TrainingCancelled(SeagrassError):
    """Raised by a progress callback to stop training; the last checkpoint stays valid."""
