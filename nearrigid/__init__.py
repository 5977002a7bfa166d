"""nearrigid: segment a deforming mesh into near-rigid parts (Lee, Wang & Chen 2006).

The stages live in folders: ``paper/`` (the paper's Sec. 2-4: gradients, dual graph, features,
clustering, boundaries, ``segment``), ``refinement/`` (rigid-fit refinement and part counts),
``rig/`` (skeleton and skinning), ``transfer/`` (Sec. 5 deformation transfer) and ``testing/``
(synthetic animations with known parts, label comparison). Each subpackage's ``__init__`` is
empty, so a module is never shadowed by a function of the same name exported here.

Arrays in, arrays out: ``frames (T, n, 3) float64`` with ``frames[0]`` the reference pose,
``faces (m, 3) int64``. No file formats and no Open3D here; see ``pipeline`` for those.
"""

from importlib import import_module

from .validate import InputError
from .paper.boundary import cut_capacities, smooth_boundaries
from .paper.clustering import cluster_faces, merge_islands
from .paper.dual_graph import DualGraph, combined_weights, deformation_distance, dual_graph, robust_mean
from .paper.features import Features, extract_features
from .refinement.part_swap import PartSwap, part_swap
from .paper.pooling import PooledDeformation, pool_deformation
from .refinement.propagated_error import propagated_error
from .refinement.energy import RigidEnergy
from .refinement.params import RefineParams
from .refinement.refine import Refinement, refine
from .refinement.merge_errors import merge_errors
from .paper.gradients import deformation_gradients, degenerate_faces, frame_gradients, reference_frames_inverse
from .rigidity import RigidityError, fit_rigid_motions, piecewise_rigid_error, rigidity_error, unit_face_areas, vertex_labels
from .paper.segment import SegmentParams, Segmentation, segment
from .refinement.split_merge import PartCount, UnreachablePartCount, split_merge
from .unit_frame import UnitFrame, unit_frame

#: Names imported from their module on first use (PEP 562): the segmentation never needs them,
#: and ``synthetic`` alone pulls in ``scipy.ndimage`` (about 0.1 s of every command's start).
_LAZY = {
    "adjusted_rand_index": "testing.compare",
    "SyntheticAnimation": "testing.synthetic",
    "articulated_animation": "testing.synthetic",
    "two_bone_bend": "testing.synthetic",
    "DeformationTransfer": "transfer.transfer",
}

def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "DeformationTransfer",
    "DualGraph",
    "Features",
    "InputError",
    "PartCount",
    "PartSwap",
    "Refinement",
    "RefineParams",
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
