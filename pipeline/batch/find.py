"""Where the animations of a batch are: folder trees searched for them, command-line inputs expanded.

:func:`find_animations` walks a folder tree (a folder of mesh frames, every ``.npz``, every
``.pc2`` with its mesh); :func:`_expand_cli_input` turns one command-line or manifest input (a
path, a quoted glob, a folder tree) into ``(inputs, wanted name)`` pairs. Standard library only.
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path
from typing import Sequence

MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl")  # pipeline.io.readers.MESH_EXTENSIONS (checked in the tests)

_GLOB_CHARS = re.compile(r"[*?\[]")
_LEFTOVER = re.compile(r"\.(tmp|old)-(\d+)-[0-9a-f]+")


def _natural_key(name: str):
    parts = re.split(r"(\d+)", name.lower())
    return tuple((int(p), "") if i % 2 else (-1, p) for i, p in enumerate(parts)), name


def _is_result_folder(names: set) -> bool:
    return "report.json" in names and "labels.npy" in names


def _mesh_for_cache(pc2: Path, meshes: list[Path]) -> Path | None:
    same = [m for m in meshes if m.stem == pc2.stem]
    if same:
        return same[0]
    return meshes[0] if len(meshes) == 1 else None


def _animations_in_folder(folder: Path, files: list[str]) -> list[tuple[tuple, tuple]]:
    """``(inputs, relative name parts)`` of the animations directly in ``folder``."""
    paths = [folder / f for f in sorted(files, key=_natural_key) if not f.startswith(".")]
    meshes = [p for p in paths if p.suffix.lower() in MESH_EXTENSIONS]
    found = []
    used = set()
    for pc2 in (p for p in paths if p.suffix.lower() == ".pc2"):
        mesh = _mesh_for_cache(pc2, [m for m in meshes if m not in used])
        if mesh is not None:
            used.add(mesh)
            found.append(((str(pc2), str(mesh)), (pc2.stem,)))
        else:  # read_animation will say that the cache needs exactly one mesh
            found.append(((str(pc2),), (pc2.stem,)))
    found += [((str(p),), (p.stem,)) for p in paths if p.suffix.lower() == ".npz"]
    rest = [m for m in meshes if m not in used]
    if rest:
        # The folder itself when all its meshes are frames (so --reference names resolve in it).
        inputs = (str(folder),) if len(rest) == len(meshes) else tuple(str(m) for m in rest)
        found.insert(0, (inputs, ()))
    return found


def find_animations(root, exclude: Sequence = ()) -> list[tuple[tuple, tuple]]:
    """Animations in a folder tree, in natural order.

    Parameters
    ----------
    root : str or os.PathLike
        A folder.
    exclude : sequence of paths
        Folders not to enter (the batch's ``OUTROOT``).

    Returns
    -------
    list of (inputs, rel)
        ``inputs`` a tuple of paths for ``read_animation``; ``rel`` the name parts relative to
        ``root`` (``()`` for meshes directly in ``root``). A folder holding mesh files is one
        animation (its frames; a ``.pc2`` takes the mesh with its stem, or the only mesh, out of
        them); every ``.npz`` and ``.pc2`` is one. Hidden folders, nearrigid result folders
        (``report.json`` + ``labels.npy``), the temporary folders of a result swap and ``exclude``
        are skipped.
    """
    root = Path(root)
    skip = {os.path.realpath(p) for p in exclude}
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = sorted(
            (d for d in dirnames if not d.startswith(".") and not _LEFTOVER.search(d)
             and os.path.realpath(here / d) not in skip),
            key=_natural_key)
        if _is_result_folder(set(filenames)):
            dirnames[:] = []
            continue
        rel = here.relative_to(root).parts
        for inputs, sub in _animations_in_folder(here, filenames):
            found.append((inputs, rel + sub))
    return found


def _expand_cli_input(text: str, exclude: Sequence) -> list[tuple[tuple, str]]:
    """``(inputs, wanted name)`` for one command-line or manifest input."""
    from ..errors import InputError

    p = Path(text)
    if not p.exists():
        if not _GLOB_CHARS.search(text):
            raise InputError(p, "no such file or folder")
        hits = sorted(glob.glob(text), key=lambda h: _natural_key(h))
        if not hits:
            raise InputError(text, "nothing matches this pattern")
        if all(os.path.isfile(h) and Path(h).suffix.lower() in MESH_EXTENSIONS for h in hits):
            # The frames of one animation, as `segment 'run/frame_*.obj'` reads them.
            parent = p.parent
            base = parent.name if parent.name and not _GLOB_CHARS.search(str(parent)) else Path.cwd().name
            return [((text,), base)]
        out = []
        for h in hits:  # several animations (e.g. 'data/*.npz'): each match on its own
            if os.path.isdir(h) or Path(h).suffix.lower() in (".npz", ".pc2"):
                try:
                    out += _expand_cli_input(h, exclude)
                except InputError:
                    if not os.path.isdir(h):
                        raise
        if not out:
            raise InputError(text, "no animations among the files and folders this pattern matches")
        return out
    if p.is_file():
        if p.suffix.lower() == ".pc2":
            siblings = [q for q in sorted(p.parent.iterdir(), key=lambda q: _natural_key(q.name))
                        if q.is_file() and q.suffix.lower() in MESH_EXTENSIONS and not q.name.startswith(".")]
            mesh = _mesh_for_cache(p, siblings)
            return [((text, str(mesh)) if mesh is not None else (text,), p.stem)]
        return [((text,), p.stem)]
    found = find_animations(p, exclude)
    if not found:
        raise InputError(p, f"no animations found in this folder tree (folders of {'/'.join(MESH_EXTENSIONS)} "
                            f"frames, .npz or .pc2 files)")
    top = p.resolve().name or "item"
    return [(inputs, "__".join(rel) if rel else top) for inputs, rel in found]
