"""``nearrigid``: the command line. Argument parsing only; every command calls into ``pipeline``.

Commands live in :data:`COMMANDS` (name -> :class:`Command`); adding one means writing a
``setup(parser)`` that declares its arguments and a ``run(args) -> int``, and adding the entry.
Heavy modules (numpy, nearrigid, Open3D) are imported inside ``run`` so ``--help`` stays instant.

``segment`` lives in :mod:`pipeline.segment_command`. Errors are classified once
(:func:`pipeline.segment_job.classify_error`): bad input (exit 2) and a failing environment (a
full disk, no permission: naming the path; exit 3) print one line ``nearrigid: error: <file>:
<problem>`` on stderr; anything else is an internal error: one line, exit 1. With ``--debug`` the exception
propagates with its traceback. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable, NamedTuple

from . import segment_command, transfer_command
from .options import PROG, HelpFormatter, VersionAction, _command_in, add_skin_options, positive_int

log = logging.getLogger("nearrigid.cli")


class Command(NamedTuple):
    """One subcommand: ``setup(parser)`` adds its arguments, ``run(args)`` does it and returns the exit code."""

    help: str
    description: str
    epilog: str
    setup: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def _inputs(args) -> str | list:
    return args.input[0] if len(args.input) == 1 else list(args.input)


# ----------------------------------------------------------------------------- export

EXPORT_EPILOG = """\
examples:
  nearrigid export out/horse -o out/horse.glb
      one joint per part, every vertex bound rigidly to its part, keys at 30 fps
  nearrigid export out/horse -o out/horse-smooth.glb --skin smooth --fps 24
      up to 4 joints per vertex, weights and joint motions fitted to the animation (SSDR)
  nearrigid export out/horse -o horse.glb --input ../data/horse-gallop
      the animation moved: say where it is (it must be the same animation)
  nearrigid export out/horse -o out/horse.usd
      UsdSkel (SkelRoot, Skeleton, SkelAnimation, bound mesh with a part primvar and subsets)
  nearrigid export out/horse -o out/horse.fbx
      FBX written by Blender's exporter (armature + mesh, one key per frame)
  nearrigid export out/horse -o horse.glb --joint-names names.json
      rename joints: {"0": "hips", "leg_front.L.2": "forearm.L"} (part index or default name)

Joints sit at the pivots the parts turn about and only rotate (the root also moves); each
joint's +Y points along its bone; mirrored chains are named .L / .R (leg_front.L.2).

The animation is re-read from the input recorded in OUTDIR/report.json and must be unchanged;
a result made from several clips is exported with one animation per clip, named after it, all
sharing one skeleton and skin (glTF and USD; FBX carries the first clip). NAME.glb.export.json
(NAME.usd.export.json, ...) is written beside NAME.glb|.usd|.fbx: the file's sha256, the error
of the written animation (the file played back: glTF by our reader, USD by UsdSkel.BakeSkinning,
FBX by Blender's importer; 1000 x RMS / bbox diagonal, as report.json), per clip too, its size
against the raw float32 vertex cache, the joints. An existing FILE is replaced only when
nearrigid wrote it (its report names its sha256, or our id is inside); the file lands first,
then its report, so a report always describes the file beside it. Coordinates are written as they are, +Y up (glTF's and the USD stage's upAxis).
"""


def _setup_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("outdir", metavar="OUTDIR", help="a result folder written by `nearrigid segment`")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="the file to write (atomically), by its suffix: "
                   ".glb (glTF binary), .usd / .usdc / .usda (UsdSkel; needs nearrigid[usd]), .fbx (written by "
                   "Blender: needs bpy, NEARRIGID_BLENDER_PYTHON)")
    add_skin_options(p)
    p.add_argument("--input", nargs="+", metavar="INPUT", help="the animation, one INPUT per clip as `segment` takes "
                   "them (default: the clips recorded in OUTDIR's report)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of --input('s first clip)")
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
    p.add_argument("--mesh", metavar="PATH", help="the mesh to read inside an .abc or .usd file (default: its "
                   "only mesh, else its only animated one)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def _run_info(args: argparse.Namespace) -> int:
    from .info import format_mesh_info, mesh_info
    from .progress import stage_progress
    from .io.readers import read_animation

    progress = stage_progress(quiet=args.quiet)
    anim = read_animation(_inputs(args), reference=args.reference, progress=progress("reading frames"), mesh=args.mesh)
    info = mesh_info(anim)
    if args.json:
        import json

        print(json.dumps({"source": anim.source, **info, **({"cache": anim.metadata} if anim.metadata else {})}, indent=2))
    else:
        print(format_mesh_info(info, name=anim.source))
        if anim.metadata:
            from .io.cache_reader import cache_summary

            print(cache_summary(anim.metadata))
    return 0


def _batch():
    """``pipeline.batch``, imported when ``batch`` is the command (about 30 ms of every start otherwise)."""
    from . import batch

    return batch


# ----------------------------------------------------------------------------- render and view

RENDER_EPILOG = """\
examples:
  nearrigid render out/horse -o out/horse-sheet.png
      six frames of the animation: parts coloured (top), deformation heat map (bottom), and a bar
      chart of the rigidity error per part; the animation is re-read from the input recorded in
      out/horse/report.json
  nearrigid render out/horse -o sheet.png --input ../shared/data/horse-gallop --columns 8
      the input moved: say where it is; eight frames
  nearrigid render out/horse -o front.png --view front
      from the figure's front (default: its front or side, never from behind)
  nearrigid render out/horse-to-camel -o transfer.png
      a transfer result: source and target side by side
  nearrigid segment ../shared/data/horse-gallop -o out/horse --render
      the same sheet written as out/horse/sheet.png right after segmenting
"""

VIEW_HELP = ("camera: front, side, back, top or a direction X,Y,Z from the figure to the camera "
             "(default: its front or side, chosen from its shape and motion)")


def _setup_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("outdir", metavar="OUTDIR", help="a result folder written by `nearrigid segment`")
    p.add_argument("-o", "--output", required=True, metavar="PNG", help="the contact sheet to write")
    p.add_argument("--input", nargs="+", metavar="INPUT", help="the animation (default: the input recorded in OUTDIR's report)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of --input")
    p.add_argument("--columns", type=positive_int, default=6, help="frames per row (default 6)")
    p.add_argument("--tile", type=positive_int, nargs=2, default=(320, 240), metavar=("W", "H"), help="tile size in pixels (default 320 240)")
    p.add_argument("--backend", choices=("numpy", "open3d"), default="numpy",
                   help="rasteriser: the built-in numpy z-buffer (default; fast and predictable) or Open3D's OffscreenRenderer")
    p.add_argument("--view", default="auto", metavar="VIEW", help=VIEW_HELP)


def _run_render(args: argparse.Namespace) -> int:
    from .qa.camera import parse_view
    from .qa.display import load_for_display, sheet_arguments
    from .qa.render import render_sheet

    view = parse_view(args.view)
    shown = load_for_display(args.outdir, args.input, args.reference, view=view)
    render_sheet(shown.frames, shown.faces, shown.labels, path=args.output, n_columns=args.columns,
                 size=tuple(args.tile), backend=args.backend, **sheet_arguments(shown, view))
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
    p.add_argument("--fps", type=float, default=12.0, help="playback frames per second, 0.001 to 1000 (default 12)")
    p.add_argument("--view", default="auto", metavar="VIEW", help=VIEW_HELP)
    p.add_argument("--screenshot", metavar="PNG", help="render one frame (--frame) to PNG and exit")
    p.add_argument("--frame", type=int, default=0, help="the frame --screenshot shows, numbered as on the sheet (default 0)")


def _run_view(args: argparse.Namespace) -> int:
    from .errors import InputError
    from .export_job import check_fps
    from .qa.camera import parse_view
    from .qa.display import load_for_display, viewer_arguments
    from .qa.viewer import NoDisplayError, view

    direction = parse_view(args.view)
    check_fps(args.fps)
    if args.labels:
        shown = load_for_display(None, args.source, args.reference, labels_path=args.labels)
    else:
        if len(args.source) != 1:
            raise InputError(" ".join(args.source), "expected one result folder (or an animation with --labels)")
        shown = load_for_display(args.source[0], None, args.reference, view=direction)
    try:
        view(shown.frames, shown.faces, shown.labels, fps=args.fps, screenshot=args.screenshot, frame=args.frame,
             **viewer_arguments(shown, direction))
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
        epilog=segment_command.EPILOG,
        setup=segment_command.setup,
        run=segment_command.run,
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
        epilog=transfer_command.EPILOG,
        setup=transfer_command.setup,
        run=transfer_command.run,
    ),
    "export": Command(
        help="write a segment result as a rig (glTF .glb, USD UsdSkel, FBX): one joint per part, a key per frame",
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
        epilog=lambda: _batch().EPILOG,
        setup=lambda p: _batch().setup(p),
        run=lambda args: _batch().run(args),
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


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``nearrigid`` parser with every command of :data:`COMMANDS`.

    Parameters
    ----------
    only : str, optional
        Declare the arguments of this command alone (``main`` passes the one being run, so a
        run does not import what the others' ``setup`` needs); every command is still listed in
        ``--help``. Default, or a name not in :data:`COMMANDS`: all of them.
    """
    fmt = HelpFormatter
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=fmt, epilog=MAIN_EPILOG,
        description="Segment animated triangle meshes into near-rigid parts (Lee, Wang & Chen 2006).",
    )
    parser.add_argument("--version", action=VersionAction)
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
        from .segment_job import EXIT_CODES, classify_error

        kind, message = classify_error(exc)
        if kind != "internal":
            print(f"{PROG}: error: {message}", file=sys.stderr)
            return EXIT_CODES[kind]
        print(f"{PROG}: internal error: {message} (run with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)


if __name__ == "__main__":
    sys.exit(main())
