"""nearrigid: segment a deforming mesh into near-rigid parts (Lee, Wang & Chen 2006).

Arrays in, arrays out: ``frames (T, n, 3) float64`` with ``frames[0]`` the reference pose,
``faces (m, 3) int64``. No file formats and no Open3D here; see ``pipeline`` for those.
"""

from ._validate import InputError
from .gradients import deformation_gradients, degenerate_faces, frame_gradients, reference_frames_inverse

__all__ = [
    "InputError",
    "deformation_gradients",
    "degenerate_faces",
    "frame_gradients",
    "reference_frames_inverse",
]
