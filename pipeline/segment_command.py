"""``nearrigid segment``: its arguments and its run (the :mod:`pipeline.segment_job` with a progress bar,
an optional contact sheet and the printed summary). Standard library only at import time.
"""

from __future__ import annotations

import argparse

from .options import (DEFAULT, PROG, add_export_options, add_part_count_options, add_refinement_options,
                      finite_float, integer)


EPILOG = """\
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
  nearrigid segment shot.abc --mesh /char/body -o out/shot
      an Alembic (or USD) cache: the animated mesh (--mesh picks one of several), in world space
  nearrigid segment ../shared/data/horse-gallop ../shared/data/horse-poses -o out/horse2 --export glb
      two clips of one character: one segmentation over all their frames, one rig, one glTF
      animation per clip (named after it); the first clip's reference pose is the bind pose
  nearrigid segment --frames run/f0001.obj run/f0002.obj run/f0003.obj --reference run/rest.obj -o out/run
      the frame files of one clip, listed one by one
  nearrigid segment ../shared/data/horse-gallop -o out/fine --no-simplify --gamma 0.2
      segment the original mesh directly (slow) with a looser merge threshold

outputs in OUTDIR (written into a temporary folder, renamed into place at the end):
  labels.npy, labels.txt   part of every face, in the input's face order
  report.json              input summary, parameters, parts, rigidity error, timings, versions
  segments.ply             reference pose coloured by part (face and vertex colours)
  rigid.npz                best rigid motion R, t of every part in every frame
  deformation.npz          D_ij heat map data and feature faces; coarse.npz: the coarse mesh
  parts/                   one mesh per part (--part-meshes)
  animation.glb            skinned glTF, one joint per part (--export glb; or animation.usd / .fbx: --export usd / fbx);
                           animation.glb.export.json (.usd..., .fbx...): its sha256, error and size
"""


def setup(p: argparse.ArgumentParser) -> None:
    d = DEFAULT
    p.add_argument("input", nargs="*", metavar="INPUT",
                   help="one clip per INPUT: a folder of per-frame meshes (.obj .ply .off .stl), a quoted glob, "
                        "an .npz, a .pc2 followed by its mesh, or an .abc / .usd / .usda / .usdc / .usdz cache; "
                        "several clips of one character (one connectivity) give one segmentation, the first "
                        "clip's reference pose is the bind pose")
    p.add_argument("--frames", nargs="+", metavar="FILE", help="the frame files of one clip (instead of INPUT)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="result folder (must not exist or be empty, "
                   "unless --force)")
    p.add_argument("--reference", metavar="FILE", help="the reference-pose mesh of the (first) clip's folder or "
                   "file list (default: picked by name, see the examples)")
    p.add_argument("--mesh", metavar="PATH", help="the mesh to read inside an .abc or .usd file (default: its "
                   "only mesh, else its only animated one)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing OUTDIR holding nearrigid's earlier results (refused if it "
                        "holds any file nearrigid did not write)")
    p.add_argument("--part-meshes", action="store_true", help="also write parts/part_XX.ply, one mesh per part")
    p.add_argument("--render", action="store_true", help="also write OUTDIR/sheet.png: parts and heat map over the animation, rigidity per part "
                   "(drawn with the other results, before they are put in place)")
    add_export_options(p, "also write OUTDIR/animation.glb|.usd|.fbx (a skinned glTF, UsdSkel or FBX (through Blender): "
                          "one joint per part) and OUTDIR/animation.FORMAT.export.json")
    g = p.add_argument_group("coarse-to-fine")
    g.add_argument("--target-faces", type=integer, metavar="N",
                   help=f"segment a simplified mesh of about N faces, then carry the labels back (default {d['target_faces']})")
    g.add_argument("--no-simplify", action="store_true", help="segment the original mesh directly (slow on large meshes)")
    g.add_argument("--no-refine", action="store_true",
                   help="keep the propagated boundaries instead of re-cutting them on the original mesh")
    add_part_count_options(p.add_argument_group("parts"))
    add_refinement_options(p.add_argument_group("rigid-fit refinement"))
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
    """``PipelineParams`` from parsed ``segment`` arguments (unset options keep the defaults).

    The records check the values (once, there); a refused one is reported under its option's name.
    """
    import nearrigid
    from nearrigid import SegmentParams
    from nearrigid.refinement.params import RefineParams

    from .errors import InputError
    from .options import option_name
    from .params import ParameterError, PipelineParams

    seg = {k: getattr(args, k) for k in ("delta", "epsilon", "gamma", "alpha", "stop_area")
           if getattr(args, k, None) is not None}
    kw = {"segment": SegmentParams(**seg), "simplify": not args.no_simplify, "refine": not args.no_refine}
    for k in ("method", "parts", "max_error", "target_faces"):
        if getattr(args, k, None) is not None:
            kw[k] = getattr(args, k)
    try:
        if getattr(args, "lam", None) is not None:
            kw["refinement"] = RefineParams(lam=args.lam)
    except nearrigid.InputError as exc:
        raise InputError("--lambda", str(exc)) from None
    try:
        return PipelineParams(**kw)
    except ParameterError as exc:
        raise InputError(option_name(exc.name), exc.problem) from None


def run(args: argparse.Namespace) -> int:
    from .progress import stage_progress
    from .segment_job import SegmentJob, check_job, run_segment_job

    export = (args.export, args.skin, args.fps) if args.export else None
    job = SegmentJob(inputs=tuple(args.input), reference=args.reference, params=pipeline_params(args),
                     outdir=args.output, force=args.force, part_meshes=args.part_meshes, export=export,
                     extra_report={"command": [PROG, *args.argv]}, frames=tuple(args.frames or ()), mesh=args.mesh,
                     render=args.render)
    check_job(job)
    progress = stage_progress(quiet=args.quiet)
    done = run_segment_job(job, progress=progress)
    if not args.quiet:
        _print_summary(args, done.outdir)
    return 0


def _print_summary(args, out) -> None:
    import json

    from .report import summary_text

    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    print(summary_text(report, outdir=args.output))
    if args.render:
        print(f"contact sheet: {out / 'sheet.png'}")
    if args.export:
        from .export_job import export_name, find_report
        from .export_job import summary_text as export_summary

        report = find_report(out / export_name(args.export))  # the report that names the file's sha256
        if report is not None:
            print(export_summary(report))
