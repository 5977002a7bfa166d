"""nearrigid: segment a deforming mesh into near-rigid parts (Lee, Wang & Chen 2006).

Arrays in, arrays out: ``frames (T, n, 3) float64`` with ``frames[0]`` the reference pose,
``faces (m, 3) int64``. No file formats and no Open3D here; see ``pipeline`` for those.
"""

from ._validate import InputError
from .boundary import cut_capacities, refine_boundaries, smooth_boundaries
from .clustering import cluster_faces, merge_islands
from .compare import adjusted_rand_index
from .dual_graph import DualGraph, combined_weights, deformation_distance, dual_graph, robust_mean
from .features import Features, extract_features
from .pooling import PooledDeformation, pool_deformation
from .gradients import deformation_gradients, degenerate_faces, frame_gradients, reference_frames_inverse
from .rigidity import RigidityError, fit_rigid_motions, rigidity_error, vertex_labels
from .segment import SegmentParams, Segmentation, segment
from .synthetic import SyntheticAnimation, articulated_animation, two_bone_bend
from .transfer import DeformationTransfer

__all__ = [
    "DeformationTransfer",
    "DualGraph",
    "Features",
    "InputError",
    "RigidityError",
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
    "merge_islands",
    "pool_deformation",
    "PooledDeformation",
    "reference_frames_inverse",
    "refine_boundaries",
    "rigidity_error",
    "robust_mean",
    "segment",
    "smooth_boundaries",
    "two_bone_bend",
    "vertex_labels",
]
