"""The refinement energy of the part-count search: fits remembered by labelling and by part moments."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import scipy.sparse as sp

from ..constants import UPDATE_MOMENTS_FRACTION
from .energy import RigidEnergy

#: Labellings whose fits :class:`SearchEnergy` remembers (the search returns to the last few).
_REMEMBERED_FITS = 8
#: Bytes of single parts' fits it remembers by their moments (about 10 kB each at 50 frames).
_REMEMBERED_PART_BYTES = 16_000_000


class SearchEnergy(RigidEnergy):
    """:class:`RigidEnergy` that remembers its fits: the search asks for the same ones again and again.

    A step's refinement ends with a fit of its labels, which the merge costs, the split order and
    the next step ask for again; successive labellings differ in a few boundary faces, so a new
    labelling's part moments are the last fully summed ones plus the rows of the faces that
    changed part (moments add), and most parts keep their moments exactly, so their rigid fits
    (``K T`` polar decompositions, the search's largest single cost) are looked up by the moments
    themselves. Results are the same fits to round-off.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fits: OrderedDict = OrderedDict()
        self._parts: OrderedDict = OrderedDict()
        # A remembered fit: its key (a moment row), R and t (12 T values) and sq.
        self._max_parts = max(64, _REMEMBERED_PART_BYTES // (8 * (self.columns.width + 12 * self.T + 1)))
        self._base = None

    def fit_moments(self, M):
        """:meth:`RigidEnergy.fit_moments`, each row's fit remembered by the row's bytes."""
        M = np.ascontiguousarray(M)
        if len(M) == 0:
            return super().fit_moments(M)
        keys = [row.tobytes() for row in M]
        new = [i for i, key in enumerate(keys) if key not in self._parts]
        if new:
            R, t, sq = super().fit_moments(M[new])
            for j, i in enumerate(new):
                self._parts[keys[i]] = (R[j], t[j], sq[j])
        out = [self._parts[key] for key in keys]
        for key in keys:
            self._parts.move_to_end(key)
        while len(self._parts) > self._max_parts:
            self._parts.popitem(last=False)
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), np.array([o[2] for o in out])

    def moments(self, labels, n_parts: int) -> np.ndarray:
        """``(n_parts, width)`` part moments of ``labels`` (:class:`~nearrigid.refinement.moments.MomentLayout`; needs :attr:`face_moments`)."""
        FM = self.face_moments
        if self._base is not None:
            base_labels, base = self._base
            moved = np.flatnonzero(labels != base_labels)
            if len(moved) <= UPDATE_MOMENTS_FRACTION * len(labels):
                rows = max(n_parts, len(base))
                sign = np.concatenate([np.ones(len(moved)), -np.ones(len(moved))])
                S = sp.csr_matrix((sign, (np.concatenate([labels[moved], base_labels[moved]]), np.tile(np.arange(len(moved)), 2))),
                                  shape=(rows, len(moved)))
                M = np.zeros((rows, FM.shape[1]))
                M[:len(base)] = base
                M += S @ FM[moved]
                return M[:n_parts]  # parts numbered past n_parts lost all their faces
        M = self.part_moments(np.arange(len(labels)), labels, n_parts)
        self._base = (labels.copy(), M)
        return M

    def fit(self, labels, n_parts: int, residuals: bool = False):
        if self.face_moments is None:
            return super().fit(labels, n_parts, residuals=residuals)
        key = (n_parts, labels.tobytes())
        out = self._fits.get(key)
        if out is None:
            M = self.moments(labels, n_parts)
            out = (M,) + self.fit_moments(M)
            for a in out:
                a.flags.writeable = False  # shared by every caller that asks again
            self._fits[key] = out
            if len(self._fits) > _REMEMBERED_FITS:
                self._fits.popitem(last=False)
        else:
            self._fits.move_to_end(key)
        return out[1:] if residuals else out[1:3]

    def fitted_moments(self, labels, n_parts: int) -> np.ndarray:
        """The part moments behind :meth:`fit` of ``labels`` (fitting them if not yet done)."""
        self.fit(labels, n_parts)
        return self._fits[(n_parts, labels.tobytes())][0]
