"""``unit_frame()``: the translation and scale that bring a pose to unit size.

Valid float64 coordinates can be far from unit size (1e-200 or 1e200 m), and the method squares
lengths (areas, ``||x||^2`` sums in the rigid fits, quadrics in the simplification): at 1e200 an
area overflows to ``inf`` and at 1e-200 it underflows to 0. Every stage is scale-invariant in
exact arithmetic, so the work is done in the frame of the reference pose's bounding box and the
results are mapped back to the input's units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import validate as _validate

#: A box whose centre is within this many ulps of the origin and whose half-extent is within this
#: many ulps of 1 is already in unit coordinates: mapping it again would only add round-off.
_UNIT_ULPS = 16

@dataclass(frozen=True)
class UnitFrame:
    """``x_unit = (x - center) / scale``.

    Attributes
    ----------
    center : (3,) float64
        The reference bounding-box centre.
    scale : float
        Its largest half-extent. Not rounded to a power of two: the same animation in other
        units must give the same unit coordinates up to round-off, because the simplification
        (fast-simplification rounds to float32) and the greedy stages decide on them.
    """

    center: np.ndarray
    scale: float

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and not np.any(self.center)

    def to_unit(self, X) -> np.ndarray:
        """Points ``(..., 3)`` in unit coordinates (``X`` itself when the frame is the identity).

        Raises :class:`nearrigid.InputError` when a point is too far from the reference pose for
        float64 (more than ~1e308 reference sizes away).
        """
        X = np.asarray(X, dtype=np.float64)
        if self.is_identity:
            return X
        with np.errstate(over="ignore", invalid="ignore"):
            U = np.subtract(X, self.center)
            U /= self.scale  # in place: one (T, n, 3) array, not two
            # One pass: a non-finite term makes the sum non-finite (a finite sum overflows only
            # with points ~1e300 reference sizes away, refused just the same).
            ok = np.isfinite(U.sum())
        if not ok:
            raise _validate.InputError(f"coordinates span more than float64 can hold relative to the reference pose "
                                       f"(bounding-box half-size {self.scale:.3g})")
        return U

    def from_unit(self, X) -> np.ndarray:
        """Points ``(..., 3)`` back in the input's units."""
        X = np.asarray(X, dtype=np.float64)
        if self.is_identity:
            return X
        return X * self.scale + self.center

    def translations_from_unit(self, R, t) -> np.ndarray:
        """Translations of rigid motions ``x' = R x + t`` fitted in unit coordinates, in input units.

        Parameters
        ----------
        R : (..., 3, 3) float64
        t : (..., 3) float64
            In unit coordinates.

        Returns
        -------
        (..., 3) float64
            ``scale * t + center - R @ center`` (rotations are the same in both frames).
        """
        t = np.asarray(t, dtype=np.float64)
        if self.is_identity:
            return t
        return t * self.scale + self.center - np.einsum("...ab,b->...a", np.asarray(R, dtype=np.float64), self.center)

    def translations_to_unit(self, R, t) -> np.ndarray:
        """The inverse of :meth:`translations_from_unit`."""
        t = np.asarray(t, dtype=np.float64)
        if self.is_identity:
            return t
        Rc = np.einsum("...ab,b->...a", np.asarray(R, dtype=np.float64), self.center)
        return (t - self.center + Rc) / self.scale


IDENTITY = UnitFrame(center=np.zeros(3), scale=1.0)


def unit_frame(V) -> UnitFrame:
    """The frame in which the bounding box of ``V`` is centred and of unit size.

    Parameters
    ----------
    V : (n, 3) float64
        The reference pose (finite).

    Returns
    -------
    UnitFrame
        ``center`` the box centre and ``scale`` its largest half-extent, so unit coordinates of
        ``V`` lie in ``[-1, 1]``. A pose already in unit coordinates (within round-off) and a
        pose whose points coincide get the identity, so applying ``unit_frame`` twice copies
        nothing.

    Notes
    -----
    Computed without overflow for any finite input: the centre and half-extents are formed from
    halves (``lo / 2 + hi / 2``), never from a sum or a product. Lee, Wang & Chen's quantities
    are ratios (Eq. 4 divides by ``Geod``; Eq. 5 and the thresholds are normalised by ``avg(D)``
    and the mesh area), so the segmentation is the same in either frame.
    """
    V = _validate.as_vertices(V, "V")
    lo, hi = V.min(axis=0), V.max(axis=0)
    center = 0.5 * lo + 0.5 * hi
    scale = float(np.max(0.5 * hi - 0.5 * lo))
    tol = _UNIT_ULPS * np.finfo(np.float64).eps
    if not scale > 0 or (abs(scale - 1.0) <= tol and np.all(np.abs(center) <= tol)):
        return IDENTITY
    return UnitFrame(center=center, scale=scale)
