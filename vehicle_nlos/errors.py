"""The package's exception tree: one clear error at each boundary.

Every error a user can cause with a file or a parameter is a `ConfigError`
naming the file, the key and what was expected, so the command line can print
one line instead of a traceback. Vendor errors (OpenCV, python-can, rosbags,
depthai) are translated at the boundary with ``raise ... from None``.
"""

from __future__ import annotations

from pathlib import Path


class NlosError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(NlosError):
    """A file or parameter is malformed: names the file, the key and what was expected."""

    def __init__(self, message: str, *, file: str | Path | None = None, key: str | None = None,
                 expected: str | None = None) -> None:
        self.message = message  # what is wrong, without the file, key and expectation
        self.file = str(file) if file is not None else None
        self.key = key
        self.expected = expected
        parts = []
        if self.file:
            parts.append(self.file)
        if key:
            parts.append(f"key '{key}'")
        prefix = ": ".join([", ".join(parts)]) if parts else ""
        text = message if not expected else f"{message} (expected {expected})"
        super().__init__(f"{prefix}: {text}" if prefix else text)


class DriveFormatError(ConfigError):
    """A drive.yaml does not follow shared/spec/drive-format.md."""


class LaunchError(ConfigError):
    """A launch file is malformed or names something that does not exist."""


class ParameterError(ConfigError):
    """A node parameter is unknown, ill-typed or out of range."""


class TopicError(NlosError):
    """A topic is unknown or a message of the wrong type was published on it."""


class SourceError(NlosError):
    """A camera source cannot be opened (missing file, no device, unreadable bag).

    ``key`` names the drive.yaml key to blame when the source came from one (None: ``video``)."""

    def __init__(self, message: str, *, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class GeometryError(NlosError):
    """A homography or observation region is unusable (behind the camera, off the image)."""


class CanError(NlosError):
    """A CAN bus cannot be opened or a frame cannot be encoded/decoded."""
