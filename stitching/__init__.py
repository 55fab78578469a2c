"""telestitch's stitching algorithm: align a forward wide-angle and a downward fisheye camera
once, then stitch every frame pair into one FDF frame. numpy + OpenCV only.

>>> model = align(ff, df)
>>> frame = Stitcher(model).stitch(ff, df)
"""

from .align import Aligner, align
from .errors import AlignmentError, FrameSizeError
from .model import AlignmentModel
from .stitcher import Stitcher

__all__ = ["Aligner", "AlignmentError", "AlignmentModel", "FrameSizeError", "Stitcher", "align"]
