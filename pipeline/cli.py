"""``nearrigid``: the command line. Argument parsing only; every command calls into ``pipeline``.

Commands live in :data:`COMMANDS` (name -> :class:`Command`); adding one means writing a
``setup(parser)`` that declares its arguments and a ``run(args) -> int``, and adding the entry.
Heavy modules (numpy, nearrigid, Open3D) are imported inside ``run`` so ``--help`` stays instant.

Errors: bad input (:class:`nearrigid.InputError`, which :class:`pipeline.errors.InputError`
subclasses), a failed simplification and ``OSError`` print one line ``nearrigid: error: <file>:
<problem>`` on stderr and exit 2; anything else is an internal error: one line, exit 1. With
``--debug`` the exception propagates with its traceback. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Callable, NamedTuple

from .options import HELP_DEFAULTS, add_export_options, add_part_count_options, add_skin_options, finite_float, positive_int

PROG = "nearrigid"

log = logging.getLogger("nearrigid.cli")



class Command(NamedTuple):
    """One subcommand: ``setup(parser)`` adds its arguments, ``run(args)`` does it and returns the exit code."""

    help: str
    description: str
    epilog: str
    setup: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# ----------------------------------------------------------------------------- segment

SEGMENT_EPILOG = """\
examples:
  nearrigid segment ../shared/data/horse-gallop -o out/horse
      a folder of per-frame OBJ files; the reference pose is the file without digits
      (horse-gallop.obj), else one named *reference*, else the first in natural order
  nearrigid segment data/default.npz -o out/demo --force --part-meshes
      one .npz (frames, faces); replace earlier results, also write one mesh per part
  nearrigid segment ../shared/data/horse-gallop -o out/horse20 --parts 20
      exactly 20 connected parts (--max-error 4 instead: the fewest parts with rigidity error <= 4)
  nearrigid segment 'run/frame_*.obj' --reference run/rest.obj -o out/run
      a glob (quoted) and an explicit reference pose
  nearrigid segment anim.pc2 mesh.obj -o out/pc2
      a point cache with the mesh giving its connectivity
  nearrigid segment ../shared/data/horse-gallop -o out/fine --no-simplify --gamma 0.2
      segment the original mesh directly (slow) with a looser merge threshold

outputs in OUTDIR (written into a temporary folder, renamed into place at the end):
  labels.npy, labels.txt   part of every face, in the input's face order
  report.json              input summary, parameters, parts, rigidity error, timings, versions
  segments.ply             reference pose coloured by part (face and vertex colours)
  rigid.npz                best rigid motion R, t of every part in every frame
  deformation.npz          D_ij heat map data and feature faces; coarse.npz: the coarse mesh
  parts/                   one mesh per part (--part-meshes)
  animation.glb            skinned glTF, one joint per part (--export glb); animation.export.json: its error and size
"""


def _setup_segment(p: argparse.ArgumentParser) -> None:
    d = HELP_DEFAULTS
    p.add_argument("input", nargs="+", metavar="INPUT",
                   help="a folder of per-frame meshes (.obj .ply .off .stl), a glob, a list of mesh files, "
                        "one .npz, or a .pc2 with its mesh")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="result folder (must not exist or be empty, "
                   "unless --force)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of a folder or file list "
                   "(default: picked by name, see the examples)")
    p.add_argument("--force", action="store_true", help="replace an existing OUTDIR holding earlier results")
    p.add_argument("--part-meshes", action="store_true", help="also write parts/part_XX.ply, one mesh per part")
    p.add_argument("--render", action="store_true", help="also write OUTDIR/sheet.png: parts and heat map over the animation, rigidity per part")
    add_export_options(p, "also write OUTDIR/animation.glb (a skinned glTF: one joint per part) and OUTDIR/animation.export.json")
    g = p.add_argument_group("coarse-to-fine")
    g.add_argument("--target-faces", type=positive_int, metavar="N",
                   help=f"segment a simplified mesh of about N faces, then carry the labels back (default {d['target_faces']})")
    g.add_argument("--no-simplify", action="store_true", help="segment the original mesh directly (slow on large meshes)")
    g.add_argument("--no-refine", action="store_true",
                   help="keep the propagated boundaries instead of re-cutting them on the original mesh")
    add_part_count_options(p.add_argument_group("parts"))
    g = p.add_argument_group("segmentation parameters (Lee, Wang & Chen 2006)")
    g.add_argument("--delta", type=finite_float, metavar="X",
                   help=f"Eq. 5 weight of the geodesic term against the deformation term, 0..1 (default {d['delta']})")
    g.add_argument("--epsilon", type=finite_float, metavar="X",
                   help=f"a face is deformable if a dual edge has D_ij / avg(D) above this, > 0 (default {d['epsilon']})")
    g.add_argument("--gamma", type=finite_float, metavar="X",
                   help=f"merge threshold on max_t ||N - N'||_F^2 between regions' rotations, >= 0; "
                        f"0.1 is about 13 degrees (default {d['gamma']})")
    g.add_argument("--alpha", type=finite_float, metavar="X",
                   help=f"Eq. 8 weight of the deformation term in the boundary min-cut, 0..1 (default {d['alpha']})")
    g.add_argument("--stop-area", type=finite_float, metavar="X",
                   help=f"stop adding feature regions smaller than this fraction of the area (default {d['stop_area']})")


def pipeline_params(args: argparse.Namespace):
    """``PipelineParams`` from parsed ``segment`` arguments (unset options keep the defaults)."""
    from nearrigid import SegmentParams

    from .run import PipelineParams

    seg = {k: getattr(args, k) for k in ("delta", "epsilon", "gamma", "alpha", "stop_area")
           if getattr(args, k, None) is not None}
    kw = {"segment": SegmentParams(**seg), "simplify": not args.no_simplify, "refine": not args.no_refine}
    for k in ("method", "parts", "max_error"):
        if getattr(args, k, None) is not None:
            kw[k] = getattr(args, k)
    if args.target_faces is not None:
        kw["target_faces"] = args.target_faces
    return PipelineParams(**kw)


def _inputs(args) -> str | list:
    return args.input[0] if len(args.input) == 1 else list(args.input)


def _run_segment(args: argparse.Namespace) -> int:
    import nearrigid

    from .coarse import SimplificationError
    from .errors import InputError
    from .max_error import UnreachableMaxError
    from .io.outputs import check_outdir, write_results
    from .progress import stage_progress
    from .io.readers import read_animation
    from .report import summary_text
    from .run import segment_animation

    params = pipeline_params(args)
    inputs = list(args.input) + ([args.reference] if args.reference else [])
    # Refuse a bad OUTDIR (or --fps) before minutes of work, not after.
    check_outdir(args.output, inputs, args.force)
    if args.export:
        from .export_job import check_fps

        check_fps(args.fps)
    progress = stage_progress(quiet=args.quiet)

    t0 = time.perf_counter()
    anim = read_animation(_inputs(args), reference=args.reference, progress=progress("reading frames"))
    t_read = time.perf_counter() - t0
    log.info("%s: %d frames, %d vertices, %d faces", anim.source, anim.n_frames, anim.n_vertices, anim.n_faces)
    try:
        result = segment_animation(anim, params, progress=progress)
    except SimplificationError as exc:
        raise InputError(anim.source, f"simplification failed: {exc}") from exc
    except InputError:
        raise
    except nearrigid.UnreachablePartCount as exc:
        raise InputError("--parts", str(exc)) from None
    except UnreachableMaxError as exc:
        raise InputError("--max-error", str(exc)) from None
    except nearrigid.InputError as exc:
        # Array-level messages do not know the file; run.py's sometimes already start with it.
        if str(exc).startswith(anim.source):
            raise
        raise InputError(anim.source, str(exc)) from exc

    progress("writing results")
    also = None
    if args.export:
        from .export_job import export_into_results

        also = export_into_results(anim, args.skin, args.fps, progress=progress)
    out = write_results(args.output, anim, result, params, part_meshes=args.part_meshes, force=args.force,
                        extra_report={"timings": {"read": t_read}, "command": [PROG, *args.argv]}, inputs=inputs,
                        also=also)
    if args.render:
        from .qa.render import render_sheet

        progress("rendering sheet.png")
        heat = result.face_deformation if result.D.any() else None
        render_sheet(anim.frames, anim.faces, result.labels, heat, result.rigidity.per_part, path=out / "sheet.png",
                     part_history=result.part_history or None)
    if not args.quiet:
        import json

        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
        print(summary_text(report, outdir=args.output))
        if args.render:
            print(f"contact sheet: {out / 'sheet.png'}")
        if args.export:
            from .export_job import report_path
            from .export_job import summary_text as export_summary

            print(export_summary(json.loads(report_path(out / "animation.glb").read_text(encoding="utf-8"))))
    return 0


# ----------------------------------------------------------------------------- export

EXPORT_EPILOG = """\
examples:
  nearrigid export out/horse -o out/horse.glb
      one joint per part, every vertex bound rigidly to its part, keys at 30 fps
  nearrigid export out/horse -o out/horse-smooth.glb --skin smooth --fps 24
      up to 4 joints per vertex, weights and joint motions fitted to the animation (SSDR)
  nearrigid export out/horse -o horse.glb --input ../data/horse-gallop
      the animation moved: say where it is (it must be the same animation)
  nearrigid export out/horse -o horse.glb --joint-names names.json
      rename joints: {"0": "hips", "leg_front.L.2": "forearm.L"} (part index or default name)

Joints sit at the pivots the parts turn about and only rotate (the root also moves); each
joint's +Y points along its bone; mirrored chains are named .L / .R (leg_front.L.2).

The animation is re-read from the input recorded in OUTDIR/report.json and must be unchanged.
FILE.export.json is written beside FILE.glb: the error of the written animation (read back and
played: 1000 x RMS / bbox diagonal, as report.json), its size against the raw float32 vertex
cache, the joints. Coordinates are written as they are; glTF reads them as +Y up.
"""


def _setup_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("outdir", metavar="OUTDIR", help="a result folder written by `nearrigid segment`")
    p.add_argument("-o", "--output", required=True, metavar="FILE.glb", help="the glTF binary to write (atomically)")
    add_skin_options(p)
    p.add_argument("--input", nargs="+", metavar="INPUT", help="the animation (default: the input recorded in OUTDIR's report)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of --input")
    p.add_argument("--joint-names", metavar="FILE", help='a JSON object renaming joints: {"3": "hip.L", '
                                                         '"leg_front.L.2": "forearm.L", ...} (part index or default name)')


def _run_export(args: argparse.Namespace) -> int:
    from .export_job import export_animation, summary_text
    from .progress import stage_progress

    report = export_animation(args.outdir, args.output, skin=args.skin, fps=args.fps, inputs=args.input,
                              reference=args.reference, progress=stage_progress(quiet=args.quiet),
                              joint_names=args.joint_names)
    if not args.quiet:
        print(summary_text(report))
    return 0


# ----------------------------------------------------------------------------- info

INFO_EPILOG = """\
examples:
  nearrigid info ../shared/data/horse-gallop
      frames, vertices, faces, components, boundary and non-manifold edges, degenerate faces, bbox
  nearrigid info ../shared/data/horse-gallop/horse-gallop.obj
      one mesh (a one-frame animation)
  nearrigid info data/default.npz --json
      the same numbers as JSON
"""


def _setup_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", nargs="+", metavar="INPUT", help="anything `nearrigid segment` reads, or a single mesh")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of a folder or file list")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def _run_info(args: argparse.Namespace) -> int:
    from .info import format_mesh_info, mesh_info
    from .progress import stage_progress
    from .io.readers import read_animation

    progress = stage_progress(quiet=args.quiet)
    anim = read_animation(_inputs(args), reference=args.reference, progress=progress("reading frames"))
    info = mesh_info(anim)
    if args.json:
        import json

        print(json.dumps({"source": anim.source, **info}, indent=2))
    else:
        print(format_mesh_info(info, name=anim.source))
    return 0


# ----------------------------------------------------------------------------- transfer

TRANSFER_EPILOG = """\
examples:
  nearrigid transfer ../shared/data/horse-poses --target ../shared/data/camel-poses/camel-reference.obj \\
      --markers ../shared/data/horse-camel-markers/horse_camel.cons --plain -o out/camel
      horse poses onto the camel, whose rest pose matches the horse's: plain transfer through a
      marker correspondence (the Sec. 5 correction would turn the camel's parts to the horse's stance)
  nearrigid transfer ../shared/data/horse-poses --target ../shared/data/camel-poses/camel-05.obj \\
      --markers ../shared/data/horse-camel-markers/horse_camel.cons \\
      --correspondence-mesh ../shared/data/camel-poses/camel-reference.obj -o out/camel05
      a target whose rest pose differs (camel-05): the Sec. 5 correction (--correction smooth, the
      default, or parts); the correspondence is found on the camel's reference
  nearrigid transfer anim.npz --target other.obj --plain -o out/plain
      plain Sumner-Popovic transfer between meshes with the same connectivity

outputs in OUTDIR: frames/*.obj (or transferred.npz for an .npz source; the target's vertex order),
labels.npy / labels.txt (parts on the target), source_labels.npy, parts.ply, report.json (timings).
"""


def _setup_transfer(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", nargs="+", metavar="SOURCE_ANIM", help="the source animation (anything `segment` reads)")
    p.add_argument("--target", required=True, metavar="TARGET_MESH", help="the target mesh")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="result folder (must not exist or be empty, "
                   "unless --force); written in a temporary folder and renamed into place")
    p.add_argument("--force", action="store_true", help="replace an existing OUTDIR holding earlier results")
    p.add_argument("--markers", metavar="FILE", help="marker pairs (N, then `src, tgt` 0-based per line) for a target with other connectivity")
    p.add_argument("--plain", action="store_true", help="plain deformation transfer, no segmentation or Sec. 5 correction")
    p.add_argument("--correction", choices=("smooth", "parts"), default="smooth",
                   help="Sec. 5 rest-pose correction: per-part rotations blended across part boundaries (smooth, "
                        "default) or one rotation per part (parts, the paper's Eq. 9 as written)")
    p.add_argument("--reference", metavar="FILE", help="the source's reference-pose mesh")
    p.add_argument("--correspondence-mesh", metavar="FILE", help="the target in a pose like the source reference, used only for the correspondence")
    p.add_argument("--format", choices=("obj", "npz"), help="output format (default: the source's family)")
    p.add_argument("--no-cache", action="store_true", help="recompute the marker correspondence instead of using the cache")


def _run_transfer(args: argparse.Namespace) -> int:
    from .progress import stage_progress
    from .io.readers import stderr_progress
    from .transfer_job import transfer_animation

    progress = stage_progress(quiet=args.quiet)
    report = transfer_animation(
        _inputs(args), args.target, args.output, markers=args.markers, plain=args.plain,
        progress=None if args.quiet else stderr_progress("transferring"), reference=args.reference,
        correspondence_mesh=args.correspondence_mesh, fmt=args.format, cache_dir=False if args.no_cache else None,
        read_progress=progress("reading frames"), force=args.force, correction=args.correction,
    )
    if not args.quiet:
        timings = report.get("timings", {}) if isinstance(report, dict) else {}
        print(f"transferred onto {args.target}; results in {args.output}/")
        if timings:
            print("time (s): " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items() if isinstance(v, (int, float))))
    return 0


def _batch():
    """``pipeline.batch``, imported when ``batch`` is the command (about 30 ms of every start otherwise)."""
    from . import batch

    return batch


def _batch_epilog() -> str:
    return _batch().EPILOG


def _setup_batch(p: argparse.ArgumentParser) -> None:
    _batch().setup(p)


def _run_batch(args: argparse.Namespace) -> int:
    return _batch().run(args)


# ----------------------------------------------------------------------------- render and view

RENDER_EPILOG = """\
examples:
  nearrigid render out/horse -o out/horse/sheet.png
      six frames of the animation: parts coloured (top), deformation heat map (bottom), and a bar
      chart of the rigidity error per part; the animation is re-read from the input recorded in
      out/horse/report.json
  nearrigid render out/horse -o sheet.png --input ../shared/data/horse-gallop --columns 8
      the input moved: say where it is; eight frames
  nearrigid segment ../shared/data/horse-gallop -o out/horse --render
      the same sheet written as out/horse/sheet.png right after segmenting
"""


def _setup_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("outdir", metavar="OUTDIR", help="a result folder written by `nearrigid segment`")
    p.add_argument("-o", "--output", required=True, metavar="PNG", help="the contact sheet to write")
    p.add_argument("--input", nargs="+", metavar="INPUT", help="the animation (default: the input recorded in OUTDIR's report)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of --input")
    p.add_argument("--columns", type=positive_int, default=6, help="frames per row (default 6)")
    p.add_argument("--tile", type=positive_int, nargs=2, default=(320, 240), metavar=("W", "H"), help="tile size in pixels (default 320 240)")
    p.add_argument("--backend", choices=("numpy", "open3d"), default="numpy",
                   help="rasteriser: the built-in numpy z-buffer (default; fast and predictable) or Open3D's OffscreenRenderer")


def _run_render(args: argparse.Namespace) -> int:
    from .qa.display import load_for_display
    from .qa.render import render_sheet

    shown = load_for_display(args.outdir, args.input, args.reference)
    render_sheet(shown.frames, shown.faces, shown.labels, shown.face_heat, shown.rigidity_per_part, path=args.output,
                 n_columns=args.columns, size=tuple(args.tile), backend=args.backend, part_history=shown.part_history)
    if not args.quiet:
        print(f"wrote {args.output}")
    return 0


def _view_epilog() -> str:
    from .qa.viewer_keys import KEY_HELP

    return """\
examples:
  nearrigid view out/horse
      the result folder's parts over its animation (re-read from the input in report.json)
  nearrigid view ../shared/data/horse-gallop --labels out/horse/labels.npy
      any animation with any labels file (one label per face)

""" + KEY_HELP


def _setup_view(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", nargs="+", metavar="OUTDIR_OR_INPUT", help="a result folder, or an animation with --labels")
    p.add_argument("--labels", metavar="NPY", help="labels (.npy or .txt, one per face) for an animation INPUT")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of the input")
    p.add_argument("--fps", type=float, default=12.0, help="playback frames per second (default 12)")


def _run_view(args: argparse.Namespace) -> int:
    from .errors import InputError
    from .qa.display import load_for_display
    from .qa.viewer import NoDisplayError, view

    if args.labels:
        shown = load_for_display(None, args.source, args.reference, labels_path=args.labels)
    else:
        if len(args.source) != 1:
            raise InputError(" ".join(args.source), "expected one result folder (or an animation with --labels)")
        shown = load_for_display(args.source[0], None, args.reference)
    try:
        view(shown.frames, shown.faces, shown.labels, face_heat=shown.face_heat, feature_faces=shown.feature_faces,
             coarse=shown.coarse, fps=args.fps)
    except NoDisplayError as exc:
        raise InputError("view", str(exc)) from None
    return 0


#: Subcommands in the order ``--help`` lists them. ``render``, ``view``, ``transfer`` and ``batch``
#: are added here the same way.
COMMANDS: dict[str, Command] = {
    "segment": Command(
        help="segment an animated mesh into near-rigid parts",
        description="Segment an animated triangle mesh (one connectivity, T frames; the first is the reference "
                    "pose) into near-rigid parts (Lee, Wang & Chen 2006) and write the labels, a coloured mesh, "
                    "the per-part rigid motions and a report to OUTDIR.",
        epilog=SEGMENT_EPILOG,
        setup=_setup_segment,
        run=_run_segment,
    ),
    "info": Command(
        help="print an animation's sizes, components, defects and bounding box",
        description="Read an animation (or one mesh) and print frames, vertices, faces, connected components, "
                    "boundary and non-manifold edges, degenerate and duplicate faces, and the bounding box.",
        epilog=INFO_EPILOG,
        setup=_setup_info,
        run=_run_info,
    ),
    "render": Command(
        help="write a contact sheet PNG of a result (parts, heat map, rigidity per part)",
        description="Render a result folder headless into one PNG: several frames of the animation with parts "
                    "coloured, the same frames with the deformation heat map (each face's largest D_ij, the "
                    "paper's Fig. 2a), and the rigidity error of every part as a bar chart.",
        epilog=RENDER_EPILOG,
        setup=_setup_render,
        run=_run_render,
    ),
    "view": Command(
        help="open an Open3D window on a result: play, step, boundaries, heat map, features, coarse mesh",
        description="Interactive visual QA in an Open3D window: the mesh coloured by part over the animation.",
        epilog=_view_epilog,
        setup=_setup_view,
        run=_run_view,
    ),
    "transfer": Command(
        help="transfer a source animation onto another character (deformation transfer, Sec. 5)",
        description="Deformation transfer (Sumner & Popovic 2004) of a source animation onto a target mesh. Unless "
                    "--plain, the source is segmented into near-rigid parts and each part's rest-pose rotation is "
                    "corrected first (Lee, Wang & Chen 2006, Sec. 5), so the target's rest pose may differ.",
        epilog=TRANSFER_EPILOG,
        setup=_setup_transfer,
        run=_run_transfer,
    ),
    "export": Command(
        help="write a segment result as a skinned glTF (.glb): one joint per part, a key per frame",
        description="Turn a `nearrigid segment` result folder into a rigged animation that Blender, game engines "
                    "and web viewers play: a skeleton with one joint per part (a tree along the longest part "
                    "boundaries, joints at the pivots, rotation-only below the root, +Y along the bones, mirrored "
                    "names), a rigid or smooth linear-blend skin, and one keyframe per input frame.",
        epilog=EXPORT_EPILOG,
        setup=_setup_export,
        run=_run_export,
    ),
    "batch": Command(
        help="segment many animations: resumable, one failure never stops the rest, local or Dask",
        description="Segment many animations (inputs, folder trees searched for them, or a TOML manifest) into "
                    "OUTROOT/<name>/, exactly as `segment` would, on a local process pool or a Dask cluster. "
                    "Items already done with unchanged inputs and parameters are skipped; failures are "
                    "recorded in OUTROOT/batch-summary.json and the rest go on.",
        epilog=_batch_epilog,
        setup=_setup_batch,
        run=_run_batch,
    ),
}

MAIN_EPILOG = """\
examples:
  nearrigid segment ../shared/data/horse-gallop -o out/horse
  nearrigid info ../shared/data/horse-gallop
  nearrigid segment --help      (every option of a command, with more examples)

exit status: 0 success, 2 bad input or arguments (one line naming the file), 1 internal error.
"""


# ----------------------------------------------------------------------------- parser and main


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("nearrigid")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


class _VersionAction(argparse.Action):
    """``--version``: looks the version up only when asked (``importlib.metadata`` costs ~20 ms)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {_version()}")  # stdout, as argparse's own "version" action
        parser.exit()


def _command_in(argv: list) -> str | None:
    """The subcommand ``argv`` names: its first word not starting with ``-`` (the top-level
    options take no values), or None."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``nearrigid`` parser with every command of :data:`COMMANDS`.

    Parameters
    ----------
    only : str, optional
        Declare the arguments of this command alone (``main`` passes the one being run, so a
        run does not import what the others' ``setup`` needs); every command is still listed in
        ``--help``. Default, or a name not in :data:`COMMANDS`: all of them.
    """
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=fmt, epilog=MAIN_EPILOG,
        description="Segment animated triangle meshes into near-rigid parts (Lee, Wang & Chen 2006).",
    )
    parser.add_argument("--version", action=_VersionAction)
    parser.add_argument("--debug", action="store_true", help="show tracebacks and DEBUG logs")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars, log lines or summary; only errors")
    # SUPPRESS: a subcommand's unset --debug must not reset `nearrigid --debug segment ...`.
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks and DEBUG logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    setup = set(COMMANDS) if only not in COMMANDS else {only}
    for name, cmd in COMMANDS.items():
        if name not in setup:
            sub.add_parser(name, help=cmd.help, add_help=False)  # listed, never parsed
            continue
        p = sub.add_parser(name, help=cmd.help, description=cmd.description,
                           epilog=cmd.epilog() if callable(cmd.epilog) else cmd.epilog,
                           formatter_class=fmt, parents=[common])
        cmd.setup(p)
    return parser


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _user_error(exc: BaseException) -> str | None:
    """The message for an expected error (bad input, simplification, file system), else None."""
    if isinstance(exc, OSError):
        if exc.filename is not None:
            target = f" -> {exc.filename2}" if getattr(exc, "filename2", None) else ""
            return f"{exc.filename}{target}: {exc.strerror or exc}"
        return str(exc) or type(exc).__name__
    # Imported here: `nearrigid` pulls in scipy, and --help should not pay for it.
    if "nearrigid" in sys.modules or "pipeline.coarse" in sys.modules:
        import nearrigid

        from .coarse import SimplificationError

        if isinstance(exc, (nearrigid.InputError, SimplificationError)):
            return str(exc)
    return None


def main(argv=None) -> int:
    """Run ``nearrigid`` with ``argv`` (default ``sys.argv[1:]``) and return the exit code.

    Without ``argv`` (the ``nearrigid`` program, ``python -m pipeline.cli``) the process is
    about to exit when this returns, and :func:`gc.freeze` is called first: the interpreter's
    shutdown then skips re-scanning every object scipy and the run created for cycles (about
    60 ms of each command). Shutdown is otherwise the normal one (``atexit``, flushing, module
    clean-up); only ``__del__`` of objects left in reference cycles may not run, which Python
    does not promise at exit anyway. The process is ours then, so glibc's malloc thresholds are
    also fixed at their adaptive ceilings first (:func:`pipeline.allocator.tune_allocator`:
    freed temporaries reused instead of faulted in again), and before that, before numpy is
    imported, OpenBLAS's idle threads are told to sleep instead of spinning
    (:func:`pipeline.blas_wait.blas_threads_sleep`).
    """
    if argv is None:
        from .blas_wait import blas_threads_sleep

        blas_threads_sleep()
        from .allocator import tune_allocator

        tune_allocator()
        try:
            return _main(list(sys.argv[1:]))
        finally:
            import gc

            gc.freeze()
    return _main(list(argv))


def _main(argv: list) -> int:
    parser = build_parser(only=_command_in(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    args.argv = argv
    debug = bool(getattr(args, "debug", False))
    quiet = bool(getattr(args, "quiet", False))

    handler = logging.StreamHandler(sys.stderr)  # the current stderr: a test's capture, or the terminal
    handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO)
    try:
        return COMMANDS[args.command].run(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        if debug:
            raise
        print(f"{PROG}: internal error: out of memory (try a smaller --target-faces, or fewer frames)", file=sys.stderr)
        return 1
    except Exception as exc:
        if debug:
            raise
        message = _user_error(exc)
        if message is not None:
            print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr)
            return 2
        detail = _one_line(f"{type(exc).__name__}: {exc}")
        print(f"{PROG}: internal error: {detail} (run with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)


if __name__ == "__main__":
    sys.exit(main())
