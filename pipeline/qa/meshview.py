"""One mesh the viewer shows: its animation, parts (and their colours), heat map and feature faces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nearrigid.validate import InputError, as_faces, as_frames
from nearrigid.paper.dual_graph import dual_graph
from nearrigid.unit_frame import unit_frame

from .heat import face_heat
from .palette import heat_colors, part_colors
from .render import boundary_edges, check_labels


@dataclass
class MeshView:
    """One mesh the viewer can show: its animation, parts, and optional heat / feature faces.

    ``feature_faces`` is a ``(k,)`` array of face indices or an ``(m,)`` boolean mask.
    Missing heat is computed from the frames on first use.
    """

    frames: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    face_heat: np.ndarray | None = None
    feature_faces: np.ndarray | None = None
    name: str = "original"
    #: ``(K, 3)`` part colours to use (the original mesh's, so parts keep their colour on the
    #: coarse mesh); default :func:`part_colors` of this mesh.
    colors: np.ndarray | None = None

    def __post_init__(self):
        self.frames = as_frames(self.frames, name=f"{self.name} frames", min_frames=1)
        self.faces = as_faces(self.faces, self.frames.shape[1], name=f"{self.name} faces")
        m = len(self.faces)
        self.labels = check_labels(self.labels, m, name=f"{self.name} labels")
        if self.face_heat is not None:
            self.face_heat = np.asarray(self.face_heat, dtype=np.float64)
            if self.face_heat.shape != (m,):
                raise InputError(f"{self.name} face_heat: expected shape ({m},), got {self.face_heat.shape}")
        self.feature_faces = _feature_indices(self.feature_faces, m, self.name)
        # Pairs and boundary edges only: built in unit coordinates, where areas cannot overflow.
        self.graph = dual_graph(unit_frame(self.frames[0]).to_unit(self.frames[0]), self.faces)
        if self.colors is None or len(self.colors) <= self.labels.max():
            self.colors = part_colors(self.labels, self.graph.pairs)
        self.part_rgb = self.colors[self.labels]
        self.boundary = boundary_edges(self.labels, self.graph)
        self._heat_rgb = None

    @property
    def heat_rgb(self) -> np.ndarray:
        if self._heat_rgb is None:
            if self.face_heat is None:
                self.face_heat = face_heat(self.frames, self.faces, self.graph)
            self._heat_rgb = heat_colors(self.face_heat)
        return self._heat_rgb

    @classmethod
    def coerce(cls, value, name: str = "coarse", colors=None) -> "MeshView":
        """A :class:`MeshView` from itself or a tuple ``(frames, faces, labels[, heat[, features]])``."""
        if isinstance(value, MeshView):
            return value
        try:
            parts = tuple(value)
        except TypeError:
            raise InputError(f"{name}: expected a MeshView or (frames, faces, labels[, face_heat[, feature_faces]]), got {type(value).__name__}") from None
        if not 3 <= len(parts) <= 5:
            raise InputError(f"{name}: expected (frames, faces, labels[, face_heat[, feature_faces]]), got {len(parts)} items")
        return cls(*parts, *([None] * (5 - len(parts))), name=name, colors=colors)


def _feature_indices(value, m: int, name: str) -> np.ndarray:
    if value is None:
        return np.empty(0, dtype=np.int64)
    arr = np.asarray(value)
    if arr.dtype == bool:
        if arr.shape != (m,):
            raise InputError(f"{name} feature_faces: expected a ({m},) mask, got shape {arr.shape}")
        return np.flatnonzero(arr)
    arr = arr.reshape(-1)
    if arr.size and (not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0 or arr.max() >= m):
        raise InputError(f"{name} feature_faces: expected face indices in [0, {m - 1}], got dtype {arr.dtype}, range [{arr.min()}, {arr.max()}]")
    return arr.astype(np.int64)
