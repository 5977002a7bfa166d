"""nearrigid: segment a deforming mesh into near-rigid parts (Lee, Wang & Chen 2006).

Arrays in, arrays out: ``frames (T, n, 3) float64`` with ``frames[0]`` the reference pose,
``faces (m, 3) int64``. No file formats and no Open3D here; see ``pipeline`` for those.
"""

from importlib import import_module

from ._validate import InputError
from .boundary import cut_capacities, refine_boundaries, smooth_boundaries
from .clustering import cluster_faces, merge_islands
from .dual_graph import DualGraph, combined_weights, deformation_distance, dual_graph, robust_mean
from .features import Features, extract_features
from .part_swap import PartSwap, part_swap
from .pooling import PooledDeformation, pool_deformation
from .propagated_error import propagated_error
from .refine import Refinement, RigidEnergy, refine
from .merge_errors import merge_errors
from .gradients import deformation_gradients, degenerate_faces, frame_gradients, reference_frames_inverse
from .rigidity import RigidityError, fit_rigid_motions, piecewise_rigid_error, rigidity_error, unit_face_areas, vertex_labels
from .segment import SegmentParams, Segmentation, segment
from .split_merge import PartCount, UnreachablePartCount, split_merge
from .unit_frame import UnitFrame, unit_frame

#: Names imported from their module on first use (PEP 562): the segmentation never needs them,
#: and ``synthetic`` alone pulls in ``scipy.ndimage`` (about 0.1 s of every command's start).
_LAZY = {
    "adjusted_rand_index": "compare",
    "SyntheticAnimation": "synthetic",
    "articulated_animation": "synthetic",
    "two_bone_bend": "synthetic",
    "DeformationTransfer": "transfer",
}

#: Their modules, which ``import nearrigid`` used to load too (``nearrigid.transfer.transfer``).
_LAZY_MODULES = frozenset(_LAZY.values())


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        return import_module(f".{name}", __name__)  # the import binds it as an attribute
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | _LAZY_MODULES)


__all__ = [
    "DeformationTransfer",
    "DualGraph",
    "Features",
    "InputError",
    "PartCount",
    "PartSwap",
    "Refinement",
    "RigidEnergy",
    "RigidityError",
    "UnreachablePartCount",
    "SegmentParams",
    "SyntheticAnimation",
    "Segmentation",
    "adjusted_rand_index",
    "articulated_animation",
    "cluster_faces",
    "combined_weights",
    "cut_capacities",
    "deformation_distance",
    "deformation_gradients",
    "degenerate_faces",
    "dual_graph",
    "extract_features",
    "fit_rigid_motions",
    "frame_gradients",
    "merge_errors",
    "merge_islands",
    "part_swap",
    "piecewise_rigid_error",
    "pool_deformation",
    "propagated_error",
    "PooledDeformation",
    "reference_frames_inverse",
    "refine",
    "refine_boundaries",
    "rigidity_error",
    "robust_mean",
    "segment",
    "smooth_boundaries",
    "split_merge",
    "two_bone_bend",
    "UnitFrame",
    "unit_face_areas",
    "unit_frame",
    "vertex_labels",
]
