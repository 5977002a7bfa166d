"""The refinement's parameters: one frozen record, settable from ``segment()``, the pipeline and the CLI."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ..constants import (REFINE_ALPHA, REFINE_LAMBDA, REFINE_MAX_ITERATIONS, REFINE_MAX_SWEEPS, REFINE_REACH,
                         SPLIT_MERGE_PART_COST)
from ..validate import InputError


@dataclass(frozen=True)
class RefineParams:
    """Parameters of the rigid-fit refinement and of the part-count search. All are dimensionless.

    Attributes
    ----------
    lam : float
        ``λ``, weight of the boundary term of ``E(L) = Σ a_f r_f(L_f) + λ Σ ℓ_ij c_ij [L_i ≠ L_j]``:
        a cut of length ``sqrt(area)`` costs as much as raising the squared rigidity error (per
        mille) by ``lam``.
    deformation_weight : float
        Weight of the deformation factor in the boundary weight ``c_ij`` (an Eq. 8 style
        capacity, cheap where ``D_ij`` is large).
    reach : float
        How far a part may grow in one expansion sweep, as a fraction of ``sqrt(area)``.
    max_iterations : int
        Rounds of (rigid fits, expansion sweeps).
    max_sweeps : int
        Expansion sweeps per round.
    part_cost : float
        The default part count: a split is made if it lowers the energy by more than this, a merge
        if it raises it by less.
    """

    lam: float = REFINE_LAMBDA
    deformation_weight: float = REFINE_ALPHA
    reach: float = REFINE_REACH
    max_iterations: int = REFINE_MAX_ITERATIONS
    max_sweeps: int = REFINE_MAX_SWEEPS
    part_cost: float = SPLIT_MERGE_PART_COST

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise InputError(f"RefineParams.{f.name} must be an integer >= 1, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= float(value) < float("inf"):
                raise InputError(f"RefineParams.{f.name} must be a finite number >= 0, got {value!r}")

    def updated(self, **overrides) -> "RefineParams":
        """A copy with the named fields replaced (validated again); an unknown name is an :class:`InputError`."""
        if not overrides:
            return self
        unknown = sorted(set(overrides) - {f.name for f in fields(self)})
        if unknown:
            raise InputError(f"unknown refinement parameter(s) {', '.join(unknown)}; expected {', '.join(f.name for f in fields(self))}")
        return replace(self, **overrides)


def as_refine_params(params: RefineParams | None = None, **overrides) -> RefineParams:
    """``params`` (default :class:`RefineParams()`) with ``overrides`` of its fields: what every refinement entry point takes."""
    if params is not None and not isinstance(params, RefineParams):
        raise InputError(f"refine_params: expected a RefineParams, got {type(params).__name__}")
    return (RefineParams() if params is None else params).updated(**overrides)
