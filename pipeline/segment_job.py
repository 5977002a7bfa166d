"""``nearrigid segment`` as one job: read -> segment -> (export) -> write, and the one error classifier.

:func:`run_segment_job` is what the CLI (``segment``) and a batch worker
(:func:`pipeline.batch.task.run_item`) both run; :func:`classify_error` is what both (and every
other command) use to tell bad input from a failing environment from our own bug. Standard
library only at import time, so the CLI's error path costs nothing before nearrigid is loaded.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import sys
import time

log = logging.getLogger(__name__)

#: ``OSError`` numbers that mean the input is not there or not a file: bad input, not environment.
INPUT_ERRNOS = frozenset({errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP})

#: The three kinds :func:`classify_error` returns.
ERROR_KINDS = ("input", "environment", "internal")
#: The exit status of each kind (every command, and ``batch`` by its worst item: internal, then
#: environment, then input). 0 is success, 130 Ctrl-C.
EXIT_CODES = {"input": 2, "environment": 3, "internal": 1}


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _os_error(exc: OSError) -> tuple[str, str]:
    """A file-system error names its path: a missing path is the input's, anything else (full disk,
    permissions, read-only or failing device) the environment's."""
    if exc.filename is None:
        return "environment", _one_line(exc) or type(exc).__name__
    target = f" -> {exc.filename2}" if getattr(exc, "filename2", None) else ""
    kind = "input" if exc.errno in INPUT_ERRNOS else "environment"
    return kind, _one_line(f"{exc.filename}{target}: {exc.strerror or exc}")


def classify_error(exc: BaseException, source: str = "") -> tuple[str, str]:
    """``(kind, message)`` of an exception: ``kind`` one of :data:`ERROR_KINDS`, ``message`` one line.

    The one convention of every command (exit status :data:`EXIT_CODES`):

    ``"input"`` (exit 2): what the user gave is wrong: bad files, arrays or parameters
    (:class:`nearrigid.InputError`, which :class:`pipeline.errors.InputError` subclasses), a
    failed simplification, a missing input path, an ``OUTDIR`` that cannot take results
    (:class:`pipeline.io.outdir.OutputDirError`); array-level messages are prefixed with
    ``source`` (the animation) when they do not name it.
    ``"environment"`` (exit 3): the machine failed a correct request: any other ``OSError`` (a
    full disk, no permission, a read-only file system, an I/O error, an ``OUTROOT`` locked by
    another batch), naming the path.
    ``"internal"`` (exit 1): everything else (our bug), ``MemoryError`` as "out of memory".
    """
    if isinstance(exc, OSError):
        return _os_error(exc)
    if isinstance(exc, MemoryError):
        return "internal", "out of memory"
    # Only if loaded: an error before nearrigid was imported cannot be one of its types.
    if "nearrigid" in sys.modules:
        import nearrigid

        from .coarse import SimplificationError
        from .errors import InputError

        if isinstance(exc, SimplificationError):
            return "input", _one_line(f"{source}: simplification failed: {exc}" if source else f"simplification failed: {exc}")
        if isinstance(exc, InputError):
            return "input", _one_line(exc)
        if isinstance(exc, nearrigid.InputError):
            msg = _one_line(exc)
            return "input", msg if not source or msg.startswith(source) else f"{source}: {msg}"
    return "internal", _one_line(f"{type(exc).__name__}: {exc}")


@dataclasses.dataclass(frozen=True)
class SegmentJob:
    """One ``segment`` run: what to read, the parameters, where to write.

    Attributes
    ----------
    inputs : tuple of str
        The clips (:func:`pipeline.io.clips.clip_inputs`: one clip per folder, pattern, ``.npz``,
        cache, or ``.pc2`` + mesh; loose frame files make one clip).
    reference : str or None
        The reference-pose mesh (``--reference``).
    params : pipeline.params.PipelineParams
    outdir : str
    force : bool
        Replace earlier results in ``outdir``.
    part_meshes : bool
        Also write ``parts/``.
    export : tuple or None
        ``(format, skin, fps)``: also write ``animation.FORMAT`` (glb, usd, fbx) into the result folder.
    frames : tuple of str
        The frame files of one clip (``--frames``).
    mesh : str or None
        The mesh inside an Alembic or USD cache (``--mesh``).
    extra_report : dict
        Merged into ``report.json`` (``command``, ``batch``).
    render : bool
        Also draw ``sheet.png`` (``segment --render``), inside the temporary folder before the swap.
    """

    inputs: tuple
    reference: str | None
    params: object
    outdir: str
    force: bool = False
    part_meshes: bool = False
    export: tuple | None = None
    extra_report: dict = dataclasses.field(default_factory=dict)
    frames: tuple = ()
    mesh: str | None = None
    render: bool = False

    @property
    def recorded_inputs(self) -> list:
        """Every path the job reads (``report.json``'s inputs; never overwritten)."""
        return list(self.inputs) + list(self.frames) + ([self.reference] if self.reference else [])


@dataclasses.dataclass(frozen=True, eq=False)
class SegmentOutcome:
    """What a finished job leaves: the animation read, the result, the folder written, seconds reading."""

    anim: object
    result: object
    outdir: object
    read_seconds: float


def check_job(job: SegmentJob) -> None:
    """Refuse a bad ``outdir`` (or export ``fps``) before minutes of work, not after."""
    from .io.outputs import check_outdir

    check_outdir(job.outdir, job.recorded_inputs, job.force)
    if job.export:
        from .export_job import check_export

        check_export(job.export[0], job.export[2])


def run_segment_job(job: SegmentJob, progress=None) -> SegmentOutcome:
    """Read, segment, (export,) write ``job.outdir`` as one unit.

    Raises
    ------
    pipeline.errors.InputError
        Bad input, naming the file (or ``--parts`` / ``--max-error`` when the asked count or
        bound cannot be reached); other exceptions are left to :func:`classify_error`.
    """
    from .io.clips import read_segment_input
    from .io.outputs import write_results
    from .params import check_part_count
    from .run import segment_animation

    t0 = time.perf_counter()
    anim = read_segment_input(list(job.inputs), list(job.frames) or None, reference=job.reference, stage=progress,
                              mesh=job.mesh)
    t_read = time.perf_counter() - t0
    log.info("%s: %d frames, %d vertices, %d faces", anim.source, anim.n_frames, anim.n_vertices, anim.n_faces)
    try:
        check_part_count(job.params, anim.n_faces)
        result = segment_animation(anim, job.params, progress=progress)
    except Exception as exc:
        named = _named(exc, anim.source)
        if named is exc:
            raise
        raise named from exc
    bar = progress("writing results") if progress is not None else None
    extras = []
    if job.export:
        from .export_job import export_into_results

        fmt, skin, fps = job.export
        extras.append(export_into_results(anim, skin, fps, progress=progress, fmt=fmt))
    if job.render:
        extras.append(_sheet_into_results(anim, result, progress))
    also = (lambda folder, target: [name for add in extras for name in add(folder, target)]) if extras else None
    extra = {**job.extra_report, "timings": {"read": t_read, **job.extra_report.get("timings", {})}}
    out = write_results(job.outdir, anim, result, job.params, part_meshes=job.part_meshes, force=job.force,
                        extra_report=extra, inputs=job.recorded_inputs, also=also, progress=bar)
    return SegmentOutcome(anim=anim, result=result, outdir=out, read_seconds=t_read)


def _sheet_into_results(anim, result, progress):
    """``write_results(also=...)`` hook: ``sheet.png`` drawn into the new result folder before the
    swap, so a failure (a full disk) leaves the old result as it was and nothing new."""

    def also(folder, target) -> list[str]:
        from .qa.render import render_sheet

        if progress is not None:
            progress("rendering sheet.png")
        heat = result.face_deformation if result.D.any() else None
        render_sheet(anim.frames, anim.faces, result.labels, heat, result.rigidity.per_part,
                     path=folder / "sheet.png", part_history=result.part_history or None,
                     final_error=result.rigidity.overall)
        return ["sheet.png"]

    return also


def _named(exc: Exception, source: str) -> Exception:
    """A segmentation's bad-input exception as a :class:`pipeline.errors.InputError` naming what is to blame."""
    import nearrigid

    from .coarse import SimplificationError
    from .errors import InputError
    from .max_error import UnreachableMaxError
    from .params import ParameterError

    if isinstance(exc, SimplificationError):
        return InputError(source, f"simplification failed: {exc}")
    if isinstance(exc, nearrigid.UnreachablePartCount):
        return InputError("--parts", str(exc))
    if isinstance(exc, UnreachableMaxError):
        return InputError("--max-error", str(exc))
    if isinstance(exc, ParameterError) and exc.name == "parts":
        return InputError("--parts", exc.problem)
    if isinstance(exc, ParameterError) or not isinstance(exc, nearrigid.InputError) or isinstance(exc, InputError):
        return exc
    kind, message = classify_error(exc, source)
    return InputError(source, message[len(source) + 2:] if message.startswith(f"{source}: ") else message)
