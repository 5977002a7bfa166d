"""The pipeline's parameters: :class:`PipelineParams`, one frozen record holding the paper's
:class:`nearrigid.SegmentParams` and the refinement's :class:`nearrigid.refinement.params.RefineParams`.

Every option of ``segment``, ``batch`` (command line and manifest) and the API ends up as a field
here, checked once in ``__post_init__`` (:class:`ParameterError` names the field); ``--help``
shows the fields' defaults (:mod:`pipeline.options`), ``report.json`` records ``to_dict()`` and
batch resume hashes it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

import numpy as np

import nearrigid
from nearrigid import SegmentParams
from nearrigid.constants import MAX_PARTS, MIN_FACES_PER_PART
from nearrigid.refinement.params import RefineParams

#: ``PipelineParams.method`` values (``--method``).
METHODS = ("refined", "paper")

#: Refinement rounds on the original mesh's band (the coarse refinement already placed the parts).
FINE_ITERATIONS = 2
#: With ``parts``: the band this many times wider, and these rounds. At a count asked for, the
#: boundaries are worth more work (lion-poses K = 30: 3.114 with the default band, 3.108 with 4
#: rounds, 3.101 with 4 rounds in a band twice as wide; horse-gallop K = 10 / 20 / 30 and
#: lion-poses K = 10 / 20 within 0.013 of the default width at 4 rounds).
PARTS_BAND_FACTOR = 2.0
PARTS_FINE_ITERATIONS = 4


@dataclass(frozen=True)
class PipelineParams:
    """Everything that decides a result (the report serialises it; batch hashes it).

    Attributes
    ----------
    target_faces : int
        Coarse face count for the segmentation; meshes at or below it are segmented as they are.
    simplify : bool
        False segments the original mesh directly (slow on large meshes: the paper's setting).
    refine : bool
        Re-cut the propagated boundaries on the original mesh (Sec. 3.4 with fine ``D_ij``).
    fine_band : float
        Half-width of the fine refinement band in coarse mean dual-edge lengths.
    segment : SegmentParams
        The paper's parameters for the coarse segmentation.
    method : {"refined", "paper"}
        ``"refined"``: the paper's segmentation, then the global rigid-fit refinement and part
        count (:func:`nearrigid.refinement.refine.refine`, :func:`nearrigid.refinement.split_merge.split_merge`) on
        the coarse mesh and in a band around the boundaries on the original one; ``"paper"``:
        the paper's steps only.
    parts : int or None
        Exactly this many connected parts (``method="refined"``).
    max_error : float or None
        The fewest parts whose rigidity error is at most this (``method="refined"``).
    refinement : RefineParams
        The rigid-fit refinement's parameters (``λ``, deformation weight, reach, rounds, sweeps,
        part cost), for the coarse search and the band on the original mesh (whose rounds are
        :data:`FINE_ITERATIONS` / :data:`PARTS_FINE_ITERATIONS`).
    parts_band_factor : float
        With ``parts``: the band on the original mesh this many times wider than ``fine_band``.

    Raises
    ------
    ParameterError
        A value out of range, naming the field (the one check of every pipeline option: the CLI
        and the batch manifest only parse text and TOML into these fields).
    """

    target_faces: int = 3000
    simplify: bool = True
    refine: bool = True
    fine_band: float = 1.5
    segment: SegmentParams = field(default_factory=SegmentParams)
    method: str = "refined"
    parts: int | None = None
    max_error: float | None = None
    refinement: RefineParams = field(default_factory=RefineParams)
    parts_band_factor: float = PARTS_BAND_FACTOR

    def __post_init__(self):
        def need(ok: bool, name: str, problem: str):
            if not ok:
                raise ParameterError(name, problem)

        need(self.method in METHODS, "method", f"expected one of {', '.join(METHODS)}, got {self.method!r}")
        need(self.parts is None or self.max_error is None, "max_error", "give parts or max_error, not both")
        need(_is_int(self.target_faces) and self.target_faces >= 1, "target_faces",
             f"expected a positive integer, got {self.target_faces!r}")
        need(self.parts is None or (_is_int(self.parts) and 1 <= self.parts <= MAX_PARTS), "parts",
             f"expected a number of parts from 1 to {MAX_PARTS}, got {self.parts!r}")
        need(self.max_error is None or _is_finite(self.max_error, 0.0), "max_error",
             f"expected a finite non-negative rigidity error, got {self.max_error!r}")
        need(_is_finite(self.fine_band, 0.0), "fine_band", f"expected a finite number >= 0, got {self.fine_band!r}")
        need(_is_finite(self.parts_band_factor, 1.0), "parts_band_factor",
             f"expected a finite number >= 1, got {self.parts_band_factor!r}")
        need((self.parts is None and self.max_error is None) or self.method == "refined",
             "parts" if self.parts is not None else "max_error", "parts and max_error need method 'refined'")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["segment"] = self.segment.to_dict()
        d["refinement"] = asdict(self.refinement)
        return d


class ParameterError(nearrigid.InputError):
    """A pipeline parameter out of range: ``name`` is the :class:`PipelineParams` field, ``problem`` what is wrong."""

    def __init__(self, name: str, problem: str):
        self.name, self.problem = name, problem
        super().__init__(f"{name}: {problem}")

    def __reduce__(self):
        return type(self), (self.name, self.problem)


def max_part_count(params: PipelineParams, n_faces: int) -> int:
    """Most parts ``parts=K`` may ask for on a mesh of ``n_faces`` faces: ``min(MAX_PARTS, faces
    searched / MIN_FACES_PER_PART)``, the faces searched being the coarse mesh's (``min(n_faces,
    target_faces)``) when simplifying (:data:`nearrigid.constants.MAX_PARTS`)."""
    searched = min(int(n_faces), int(params.target_faces)) if params.simplify else int(n_faces)
    return max(1, min(MAX_PARTS, searched // MIN_FACES_PER_PART))


def check_part_count(params: PipelineParams, n_faces: int) -> None:
    """Refuse ``parts`` above :func:`max_part_count` before the search starts (ParameterError ``parts``)."""
    top = max_part_count(params, n_faces)
    if params.parts is not None and params.parts > top:
        searched = "the coarse mesh's " if params.simplify and n_faces > params.target_faces else ""
        raise ParameterError("parts", f"{params.parts} parts asked, at most {top} on this mesh (at least "
                                      f"{MIN_FACES_PER_PART} of {searched}{min(n_faces, params.target_faces) if searched else n_faces} "
                                      f"faces per part, never more than {MAX_PARTS})")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_finite(v, lo: float) -> bool:
    return isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and np.isfinite(v) and v >= lo


def refine_keywords(rp: RefineParams, **changes) -> dict:
    """The refinement parameters as the keyword of ``nearrigid.refine`` / ``nearrigid.split_merge``.

    The one place the pipeline hands them over: every call of the refinement takes
    ``**refine_keywords(params.refinement, ...)``, i.e. ``refine_params=``. ``changes`` replace
    fields (the band's ``max_iterations``). The part cost travels in the record (only
    ``split_merge`` reads it).
    """
    return {"refine_params": dataclasses.replace(rp, **changes) if changes else rp}
