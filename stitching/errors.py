"""Errors raised by the stitching package."""


class AlignmentError(ValueError):
    """The two images cannot be aligned; the message says why and what to try."""


class FrameSizeError(ValueError):
    """A frame does not have the size the alignment model was made for."""
