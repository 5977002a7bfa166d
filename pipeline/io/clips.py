"""Several clips of one character read as one animation: one segmentation, one rig, a take per clip.

``nearrigid segment CLIP_A CLIP_B ... -o OUT``: every positional input is one clip
(:func:`clip_inputs`), each read by :func:`pipeline.io.readers.read_animation`. The clips must
share one connectivity; the first clip's reference pose is the bind pose. :func:`concatenate`
puts their frames one after the other into one :class:`pipeline.animation.Animation` whose
``clips`` record where each came from (``report.json`` ``clips``), so the segmentation, the rigid
fits and the skin see every frame of every clip. ``nearrigid export`` reads them again with
:func:`reread_clips`, checking each clip's content hash.

A clip in other units than the first (its median edge length differs by more than
:data:`nearrigid.constants.CLIP_SCALE_TOLERANCE`) is scaled to the first clip's units, with a
warning; the factor is recorded (``scale``) and applied again on re-reading.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..animation import Animation, ClipSource
from ..errors import InputError
from .mesh_formats import MESH_EXTENSIONS

log = logging.getLogger(__name__)

_GLOB_CHARS = re.compile(r"[*?\[]")
_ONE_CLIP = ("each INPUT is one clip (a folder, an .npz, a .pc2 followed by its mesh, a quoted glob); "
             "give one clip's frame files with --frames or a quoted glob")


def _is_mesh_file(item: str) -> bool:
    p = Path(item)
    return p.suffix.lower() in MESH_EXTENSIONS and not p.is_dir() and not _GLOB_CHARS.search(item)


def clip_inputs(inputs: Sequence | None, frames: Sequence | None = None) -> list[list[str]]:
    """Group command-line inputs into clips, each a list ``read_animation`` takes.

    Parameters
    ----------
    inputs : sequence of str, optional
        Positional inputs: each folder, ``.npz`` (or other animation file), glob pattern is one
        clip; a ``.pc2`` takes the mesh file after it as its connectivity. When every input is
        a mesh file, they are the frame files of one clip (a shell-expanded glob).
    frames : sequence of str, optional
        ``--frames FILE...``: the frame files of one clip (not with ``inputs``).

    Returns
    -------
    list of list of str
        One entry per clip, in order.
    """
    inputs = [str(p) for p in inputs or ()]
    if frames:
        if inputs:
            raise InputError("--frames", f"--frames gives the frame files of one clip; not with INPUT ({inputs[0]})")
        return [[str(p) for p in frames]]
    if not inputs:
        raise InputError("<inputs>", "no input given: a folder, an .npz, a .pc2 and its mesh, or --frames FILE...")
    if all(_is_mesh_file(p) for p in inputs):
        return [inputs]
    clips, i = [], 0
    while i < len(inputs):
        item = inputs[i]
        if _is_mesh_file(item):
            raise InputError(item, f"a mesh file among several clips: {_ONE_CLIP}")
        if Path(item).suffix.lower() == ".pc2" and i + 1 < len(inputs) and _is_mesh_file(inputs[i + 1]):
            clips.append([item, inputs[i + 1]])
            i += 2
            continue
        clips.append([item])
        i += 1
    return clips


def clip_name(spec: Sequence[str]) -> str:
    """A clip's name: the folder's name, the animation file's stem, or a file list's folder."""
    first = Path(spec[0])
    if first.is_dir():
        return first.resolve().name or "clip"
    if len(spec) == 1 and not _GLOB_CHARS.search(spec[0]) and not _is_mesh_file(spec[0]):
        return first.stem or "clip"
    if len(spec) == 2 and first.suffix.lower() == ".pc2":
        return first.stem or "clip"
    parents = {Path(p).parent for p in spec}
    if len(parents) == 1 and not _GLOB_CHARS.search(str(first.parent)):
        name = first.parent.resolve().name
        if name:
            return name
    return re.sub(r"[*?\[\]]", "", first.stem) or "clip"


def unique_names(names: Sequence[str]) -> list[str]:
    """``names`` with repeats made unique by ``-2``, ``-3``, ... (the first keeps its name)."""
    seen, out = set(), []
    for name in names:
        new, k = name, 2
        while new in seen:
            new, k = f"{name}-{k}", k + 1
        seen.add(new)
        out.append(new)
    return out


def _abs_inputs(spec: Sequence[str]) -> tuple:
    return tuple(os.path.abspath(p) for p in spec)


def _abs_reference(reference, spec: Sequence[str]) -> str | None:
    if reference is None:
        return None
    from .readers import resolve_reference

    folder = Path(spec[0]) if Path(spec[0]).is_dir() else None
    return os.path.abspath(resolve_reference(reference, folder))


def check_connectivity(first: Animation, first_name: str, clip: Animation, name: str) -> None:
    """InputError naming ``clip`` unless it has ``first``'s vertex count and faces."""
    what = f"clip {name} does not share the first clip's ({first_name}) connectivity"
    if clip.n_vertices != first.n_vertices or clip.n_faces != first.n_faces:
        raise InputError(clip.source, f"{what}: {clip.n_vertices} vertices / {clip.n_faces} faces, "
                                      f"{first_name} has {first.n_vertices} / {first.n_faces}")
    differ = np.flatnonzero((clip.faces != first.faces).any(axis=1))
    if differ.size:
        f = int(differ[0])
        raise InputError(clip.source, f"{what}: {differ.size} faces differ, the first is face {f} "
                                      f"({' '.join(map(str, clip.faces[f]))} against {' '.join(map(str, first.faces[f]))})")


def clip_scale(bind: np.ndarray, pose: np.ndarray, faces: np.ndarray) -> float:
    """The factor taking ``pose`` into ``bind``'s units: the median ratio of their edge lengths.

    Parameters
    ----------
    bind, pose : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    float
        1.0 when the ratio is within :data:`nearrigid.constants.CLIP_SCALE_TOLERANCE` of 1.
    """
    from nearrigid.constants import CLIP_SCALE_TOLERANCE

    E = np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    a = np.linalg.norm(bind[E[:, 0]] - bind[E[:, 1]], axis=1)
    b = np.linalg.norm(pose[E[:, 0]] - pose[E[:, 1]], axis=1)
    ok = (a > 0) & (b > 0)
    if not ok.any():
        return 1.0
    s = float(np.median(a[ok] / b[ok]))
    return 1.0 if abs(s - 1.0) <= CLIP_SCALE_TOLERANCE else s


Stage = Callable[[str], Callable[[int, int], None] | None]


def read_clips(specs: Sequence[Sequence[str]], reference=None, stage: Stage | None = None,
               workers: int | None = None, mesh: str | None = None) -> list[Animation]:
    """Read every clip of :func:`clip_inputs`, checking that they share the first one's connectivity.

    ``reference`` is the first clip's reference pose (the bind pose); ``stage(label)`` gives a
    progress bar per clip; ``mesh`` picks the mesh inside an Alembic or USD clip. Every clip's ``clips`` holds its own :class:`ClipSource` (``start``
    0), which :func:`concatenate` moves.
    """
    from .readers import read_animation
    from .recorded_input import part_digests

    names = unique_names([clip_name(s) for s in specs])
    anims = []
    for i, (spec, name) in enumerate(zip(specs, names)):
        ref = reference if i == 0 else None
        bar = stage(f"reading {name}" if len(specs) > 1 else "reading frames") if stage is not None else None
        anim = read_animation(spec[0] if len(spec) == 1 else list(spec), reference=ref, progress=bar, workers=workers,
                              mesh=mesh)
        if anims:
            check_connectivity(anims[0], names[0], anim, name)
        anim.clips = (ClipSource(name=name, source=anim.source, inputs=_abs_inputs(spec),
                                 reference=_abs_reference(ref, spec), start=0, stop=anim.n_frames,
                                 content_sha256=anim.digest(), digests=part_digests(anim.frames, anim.faces)),)
        anims.append(anim)
    return anims


def concatenate(anims: Sequence[Animation], scales: Sequence[float] | None = None) -> Animation:
    """One animation of the clips' frames, one after the other, and where each clip is.

    Parameters
    ----------
    anims : sequence of Animation
        From :func:`read_clips` (each with its one ``ClipSource``).
    scales : sequence of float, optional
        Factor per clip (re-reading a result); default :func:`clip_scale` against the first
        clip's reference pose.

    Returns
    -------
    Animation
        ``frames[0]`` the first clip's reference pose; with several clips, frame names are
        ``CLIP/FRAME``. A single clip is returned as it is.
    """
    if len(anims) == 1:
        return anims[0]
    bind, faces = anims[0].frames[0], anims[0].faces
    parts, clips, names, start = [], [], [], 0
    for i, anim in enumerate(anims):
        src = anim.clips[0]
        s = (1.0 if i == 0 else clip_scale(bind, anim.frames[0], faces)) if scales is None else float(scales[i])
        if s != 1.0 and scales is None:
            log.warning("%s: clip %s is in other units than %s (edge lengths x %.4g); scaled by %.6g to match",
                        anim.source, src.name, anims[0].clips[0].name, 1.0 / s, s)
        parts.append(anim.frames if s == 1.0 else anim.frames * s)
        stop = start + anim.n_frames
        clips.append(ClipSource(src.name, src.source, src.inputs, src.reference, start, stop, src.content_sha256, s,
                                src.digests))
        names += [f"{src.name}/{fn}" for fn in anim.frame_names]
        start = stop
    frames = np.concatenate(parts, axis=0)
    return Animation(frames, faces, names, " + ".join(a.source for a in anims), clips=tuple(clips))


def read_segment_input(inputs, frames=None, reference=None, stage: Stage | None = None,
                       mesh: str | None = None) -> Animation:
    """``segment``'s input: the clips of :func:`clip_inputs` read and put together (:func:`concatenate`)."""
    return concatenate(read_clips(clip_inputs(inputs, frames), reference=reference, stage=stage, mesh=mesh))


def reread_clips(records: Sequence[dict], outdir, inputs=None, reference=None, stage: Stage | None = None,
                 mesh: str | None = None) -> Animation:
    """The animation a result folder was made from, read again from ``report.json``'s ``clips``.

    Parameters
    ----------
    records : sequence of dict
        ``report.json``'s ``clips`` (:meth:`ClipSource.to_dict`).
    outdir : path
        The result folder, for messages.
    inputs, reference : optional
        Where the clips are now (the same grouping as :func:`clip_inputs`), when they moved.

    Raises
    ------
    InputError
        One line naming the clip: missing, another clip count, or its content hash changed.
    """
    from .readers import read_animation
    from .recorded_input import check_same_input, part_digests

    names = [str(r["name"]) for r in records]
    if inputs is not None:
        specs = clip_inputs(inputs)
        if len(specs) != len(records):
            raise InputError("--input", f"{len(specs)} clips given; {outdir} was made from {len(records)} "
                                        f"({', '.join(names)}), in that order")
        refs = [reference] + [None] * (len(specs) - 1)
    else:
        specs = [list(r["inputs"]) for r in records]
        refs = [r.get("reference") for r in records]
    anims = []
    for spec, ref, rec, name in zip(specs, refs, records, names):
        bar = stage(f"reading {name}") if stage is not None else None
        try:
            anim = read_animation(spec[0] if len(spec) == 1 else list(spec), reference=ref, progress=bar,
                                  mesh=mesh)
        except InputError as exc:
            raise InputError(exc.path, f"{exc.problem} (clip {name} of {outdir}; pass --input if it moved)") from None
        check_same_input(anim, {"content_sha256": None, **rec}, outdir, f"the clip {name}")
        anim.clips = (ClipSource(name, anim.source, _abs_inputs(spec), rec.get("reference"), 0, anim.n_frames,
                                 rec["content_sha256"], digests=part_digests(anim.frames, anim.faces)),)
        anims.append(anim)
    return concatenate(anims, scales=[float(r.get("scale", 1.0)) for r in records])


def rig_clips(anim: Animation) -> tuple:
    """The rig's :class:`nearrigid.rig.rig.Clip` ranges of ``anim``'s clips (empty: one clip of all frames)."""
    from nearrigid.rig.rig import Clip

    return tuple(Clip(c.name, c.start, c.stop) for c in anim.clips)
