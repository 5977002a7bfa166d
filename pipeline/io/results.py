"""A result folder read back: :func:`load_results` (the viewers, ``render``, ``export``, batch resume).

The files are described in :mod:`pipeline.io.outputs`, which writes them; every array is checked
against the others' sizes, and a bad file is an :class:`pipeline.errors.InputError` naming it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

#: Files every result folder has (``coarse.npz`` and ``parts/`` only sometimes).
REQUIRED_FILES = ("labels.npy", "labels.txt", "report.json", "segments.ply", "rigid.npz", "deformation.npz")


def _unflat(flat: np.ndarray, offsets: np.ndarray) -> tuple:
    return tuple(flat[offsets[k]:offsets[k + 1]] for k in range(len(offsets) - 1))


def result_colors(labels, pairs) -> np.ndarray:
    """``(K, 3)`` float part colours in ``[0, 1]`` (:func:`pipeline.colors.part_colors`)."""
    from ..colors import part_colors

    return part_colors(labels, pairs)


@dataclass(frozen=True, eq=False)
class CoarseResults:
    """``coarse.npz`` of a result folder (see the module docstring)."""

    frames: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    coarse_of_face: np.ndarray
    vertex_map: np.ndarray
    pairs: np.ndarray
    D: np.ndarray
    face_deformation: np.ndarray
    deformable: np.ndarray
    feature_faces: tuple


@dataclass(frozen=True, eq=False)
class Results:
    """A result folder read back by :func:`load_results`.

    Attributes
    ----------
    outdir : Path
    report : dict
        ``report.json``.
    labels : (m,) int64
    reference : (n, 3) float64
        Reference pose from ``segments.ply`` (float32 precision).
    faces : (m, 3) int64
    part_colors : (K, 3) float64 in [0, 1]
    R : (K, T, 3, 3) float64
    t : (K, T, 3) float64
    vertex_part : (n,) int64
    frame_names : list of str
    pairs : (E, 2) int64
    D : (E,) float64
    face_deformation : (m,) float64
    D_computed : bool
    feature_faces : tuple of (s_k,) int64
    coarse : CoarseResults or None
    parts : list of Path
        ``parts/part_XX.ply`` files (empty when not written).
    """

    outdir: Path
    report: dict
    labels: np.ndarray
    reference: np.ndarray
    faces: np.ndarray
    part_colors: np.ndarray
    R: np.ndarray
    t: np.ndarray
    vertex_part: np.ndarray
    frame_names: list
    pairs: np.ndarray
    D: np.ndarray
    face_deformation: np.ndarray
    D_computed: bool
    feature_faces: tuple
    coarse: CoarseResults | None
    parts: list

    @property
    def n_parts(self) -> int:
        return int(self.labels.max()) + 1


def _load_npz(path: Path, keys) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise InputError(path, f"missing arrays {', '.join(missing)}; not written by this nearrigid version?")
            return {k: z[k] for k in z.files}
    except InputError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(path, f"not a readable .npz archive ({exc})") from None


def _expect(path, name, arr, shape) -> None:
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InputError(path, f"'{name}' has shape {arr.shape}, expected {want}")


def _hex_to_rgb(text: str) -> list:
    return [int(text[i:i + 2], 16) / 255.0 for i in (1, 3, 5)]


def _load_coarse(path: Path, m: int) -> CoarseResults:
    """``coarse.npz`` of a result folder whose original mesh has ``m`` faces."""
    c = _load_npz(path, ("frames", "faces", "labels", "coarse_of_face", "vertex_map", "pairs", "D", "face_deformation",
                         "deformable", "feature_faces", "feature_offsets"))
    _expect(path, "coarse_of_face", c["coarse_of_face"], (m,))
    _expect(path, "labels", c["labels"], (len(c["faces"]),))
    return CoarseResults(
        frames=c["frames"], faces=c["faces"], labels=c["labels"], coarse_of_face=c["coarse_of_face"],
        vertex_map=c["vertex_map"], pairs=c["pairs"], D=c["D"], face_deformation=c["face_deformation"],
        deformable=c["deformable"], feature_faces=_unflat(c["feature_faces"], c["feature_offsets"]),
    )


def load_results(outdir) -> Results:
    """Read a result folder written by :func:`pipeline.io.outputs.write_results`.

    Parameters
    ----------
    outdir : str or os.PathLike

    Returns
    -------
    Results

    Raises
    ------
    InputError
        Naming the file: a missing file, an unreadable one, or arrays whose sizes disagree.
    """
    from .readers import read_mesh

    outdir = Path(outdir)
    if not outdir.is_dir():
        raise InputError(outdir, "no such result folder")
    missing = [f for f in REQUIRED_FILES if not (outdir / f).is_file()]
    if missing:
        raise InputError(outdir, f"not a complete nearrigid result folder: missing {', '.join(missing)}")
    try:
        report = json.loads((outdir / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(outdir / "report.json", f"not readable JSON ({exc})") from None
    try:
        labels = np.load(outdir / "labels.npy", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(outdir / "labels.npy", f"not a readable .npy array ({exc})") from None
    labels = labels.astype(np.int64, copy=False)
    V, F = read_mesh(outdir / "segments.ply")
    m, n = len(F), len(V)
    _expect(outdir / "labels.npy", "labels", labels, (m,))
    K = int(labels.max()) + 1

    rig = _load_npz(outdir / "rigid.npz", ("R", "t", "vertex_part", "frame_names"))
    T = len(rig["frame_names"])
    _expect(outdir / "rigid.npz", "R", rig["R"], (K, T, 3, 3))
    _expect(outdir / "rigid.npz", "t", rig["t"], (K, T, 3))
    _expect(outdir / "rigid.npz", "vertex_part", rig["vertex_part"], (n,))

    de = _load_npz(outdir / "deformation.npz", ("pairs", "D", "face_deformation", "D_computed",
                                                "feature_faces", "feature_offsets"))
    E = len(de["pairs"])
    _expect(outdir / "deformation.npz", "pairs", de["pairs"], (E, 2))
    _expect(outdir / "deformation.npz", "D", de["D"], (E,))
    _expect(outdir / "deformation.npz", "face_deformation", de["face_deformation"], (m,))
    _expect(outdir / "deformation.npz", "feature_offsets", de["feature_offsets"], (K + 1,))

    coarse = _load_coarse(outdir / "coarse.npz", m) if (outdir / "coarse.npz").is_file() else None
    parts_meta = report.get("parts") or []
    if len(parts_meta) == K and all("color" in p for p in parts_meta):
        colors = np.array([_hex_to_rgb(p["color"]) for p in parts_meta], dtype=np.float64)
    else:
        colors = result_colors(labels, de["pairs"])
    parts_dir = outdir / "parts"
    part_files = sorted(parts_dir.glob("part_*.ply")) if parts_dir.is_dir() else []
    return Results(
        outdir=outdir,
        report=report,
        labels=labels,
        reference=V,
        faces=F,
        part_colors=colors,
        R=rig["R"],
        t=rig["t"],
        vertex_part=rig["vertex_part"].astype(np.int64, copy=False),
        frame_names=[str(s) for s in rig["frame_names"]],
        pairs=de["pairs"].astype(np.int64, copy=False),
        D=de["D"],
        face_deformation=de["face_deformation"],
        D_computed=bool(de["D_computed"]),
        feature_faces=_unflat(de["feature_faces"], de["feature_offsets"]),
        coarse=coarse,
        parts=part_files,
    )
