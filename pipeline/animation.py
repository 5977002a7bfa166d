"""The ``Animation`` record: the frames and the one connectivity every reader returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nearrigid import validate as _validate


@dataclass(frozen=True)
class ClipSource:
    """One clip of an animation made of several (:mod:`pipeline.io.clips`): frames ``start .. stop - 1``.

    Attributes
    ----------
    name : str
        Unique among the animation's clips (the folder or file stem).
    source : str
        As given, for messages.
    inputs : tuple of str
        Absolute paths (or a glob pattern) that :func:`pipeline.io.readers.read_animation` reads again.
    reference : str or None
        Absolute path of the clip's reference-pose file when one was given.
    start, stop : int
    content_sha256 : str
        :meth:`Animation.digest` of the clip as read (before ``scale``).
    scale : float
        Factor the clip's coordinates were multiplied by to be in the first clip's units.
    digests : dict
        ``faces_sha256`` / ``reference_sha256`` of the clip as read
        (:func:`pipeline.io.recorded_input.part_digests`), so a changed clip is told apart.
    """

    name: str
    source: str
    inputs: tuple
    reference: str | None
    start: int
    stop: int
    content_sha256: str
    scale: float = 1.0
    digests: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The clip's entry in ``report.json`` (``clips``)."""
        return {"name": self.name, "source": self.source, "inputs": list(self.inputs), "reference": self.reference,
                "start": int(self.start), "stop": int(self.stop), "frames": int(self.stop - self.start),
                "content_sha256": self.content_sha256, "scale": float(self.scale), **self.digests}


@dataclass(eq=False)
class Animation:
    """An animated triangle mesh: ``T`` poses of ``n`` vertices sharing ``m`` faces.

    Parameters
    ----------
    frames : (T, n, 3) float64
        Vertex positions per frame, C-contiguous; ``frames[0]`` is the reference pose.
    faces : (m, 3) int64
        Triangles indexing ``0..n-1``, in the input file's order.
    frame_names : list of str, length T
        One name per frame (the file stem when read from a folder); defaults to
        ``"0000", "0001", ...``.
    source : str
        Where the animation came from (folder, file or pattern), for messages and reports.
    clips : tuple of ClipSource
        The clips it was put together from (:func:`pipeline.io.clips.read_clips`), in frame
        order; empty when it was read as one animation.
    metadata : dict
        What the file said about itself, JSON-ready, for the report: for an Alembic or USD
        cache the mesh read, times or time codes, fps, up axis and metres per unit
        (:mod:`pipeline.io.cache_reader`); empty for the other formats.

    Notes
    -----
    Construction validates and converts through :mod:`nearrigid.validate` (so a bad array
    raises :class:`nearrigid.InputError`); a single frame (``T = 1``) is allowed here so a lone
    mesh can be inspected, the algorithm itself asks for at least two. Vertex and face order are
    exactly the input's: labels and outputs line up with the user's files.
    """

    frames: np.ndarray
    faces: np.ndarray
    frame_names: list[str] = field(default_factory=list)
    source: str = ""
    clips: tuple = ()
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.frames = _validate.as_frames(self.frames, name="frames", min_frames=1)
        self.faces = _validate.as_faces(self.faces, self.frames.shape[1], name="faces")
        names = [str(s) for s in self.frame_names]
        if not names:
            names = [f"{t:04d}" for t in range(self.frames.shape[0])]
        if len(names) != self.frames.shape[0]:
            raise _validate.InputError(
                f"frame_names: expected {self.frames.shape[0]} names (one per frame), got {len(names)}")
        self.frame_names = names
        self.source = str(self.source)
        self.clips = tuple(self.clips)
        self.metadata = dict(self.metadata)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T`` (the reference pose included)."""
        return int(self.frames.shape[0])

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``n``."""
        return int(self.frames.shape[1])

    @property
    def n_faces(self) -> int:
        """Number of triangles ``m``."""
        return int(self.faces.shape[0])

    @property
    def reference(self) -> np.ndarray:
        """``(n, 3)`` reference pose, ``frames[0]`` (a view)."""
        return self.frames[0]

    def digest(self) -> str:
        """sha256 (hex) of the frames and faces as read: shapes, float64 and int64 bytes.

        Independent of the file format and of where the files are, so a moved input still
        matches and an edited one does not (``report.json`` records it; ``nearrigid export``
        checks it). About 1 s per GB of frames; remembered while ``frames`` and ``faces`` are
        the same arrays (a clip's hash taken on reading is not computed again for the report).
        """
        import hashlib

        cached = self.__dict__.get("_digest")
        if cached is not None and cached[0] is self.frames and cached[1] is self.faces:
            return cached[2]

        h = hashlib.sha256(b"nearrigid-animation\0")
        h.update(np.array(self.frames.shape + self.faces.shape, dtype="<i8").tobytes())
        h.update(memoryview(np.ascontiguousarray(self.frames, dtype="<f8")).cast("B"))
        h.update(memoryview(np.ascontiguousarray(self.faces, dtype="<i8")).cast("B"))
        self.__dict__["_digest"] = (self.frames, self.faces, h.hexdigest())
        return self.__dict__["_digest"][2]

    def __repr__(self) -> str:
        return (f"Animation(T={self.n_frames}, vertices={self.n_vertices}, faces={self.n_faces}, "
                f"source={self.source!r})")
