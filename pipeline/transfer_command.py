"""``nearrigid transfer``: its arguments and its run (:func:`pipeline.transfer_job.transfer_animation`).
Standard library only at import time.
"""

from __future__ import annotations

import argparse

from .options import finite_float

EPILOG = """\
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
  nearrigid transfer walk/ --target walk-pose.obj --correction posed -o out/walk
      the same character in another pose: the source's reference is posed onto the target through
      its own skin and the deformations are taken from there (near exact; across characters of
      other proportions, e.g. horse -> camel, the Sec. 5 correction measures better)
  nearrigid transfer anim.npz --target other.obj --plain -o out/plain
      plain Sumner-Popovic transfer between meshes with the same connectivity

outputs in OUTDIR: frames/<target>_from_<source frame>.obj (or transferred.npz for an .npz source; the
target's vertex order),
labels.npy / labels.txt (parts on the target), source_labels.npy, parts.ply, report.json (timings).
"""


def setup(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", nargs="+", metavar="SOURCE_ANIM", help="the source animation (anything `segment` reads)")
    p.add_argument("--target", required=True, metavar="TARGET_MESH", help="the target mesh")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="result folder (must not exist or be empty, "
                   "unless --force); written in a temporary folder and renamed into place")
    p.add_argument("--force", action="store_true",
                   help="replace an existing OUTDIR holding nearrigid's earlier results (refused if it "
                        "holds any file nearrigid did not write)")
    p.add_argument("--markers", metavar="FILE", help="marker pairs (N, then `src, tgt` 0-based per line) for a target with other connectivity")
    p.add_argument("--plain", action="store_true", help="plain deformation transfer, no segmentation or Sec. 5 correction")
    p.add_argument("--correction", choices=("smooth", "parts", "posed", "auto"), default="smooth",
                   help="rest-pose correction: Sec. 5 per-part rotations blended across part boundaries (smooth, "
                        "default) or one rotation per part (parts, the paper's Eq. 9 as written), or the source's "
                        "reference posed onto the target through its smooth skin (posed: best for the same "
                        "character in another pose), or posed when the posed source lands on the target and "
                        "smooth otherwise (auto)")
    p.add_argument("--reference", metavar="FILE", help="the source's reference-pose mesh")
    p.add_argument("--correspondence-mesh", metavar="FILE", help="the target in a pose like the source reference, used only for the correspondence")
    p.add_argument("--format", choices=("obj", "npz"), help="output format (default: the source's family)")
    p.add_argument("--no-cache", action="store_true", help="recompute the marker correspondence instead of using the cache")
    p.add_argument("--cache", metavar="FILE", help="also write the transferred animation as a point cache for a DCC: "
                   ".abc (Alembic, needs nearrigid[alembic]) or .usd / .usdc / .usda (needs nearrigid[usd]), one "
                   "sample per frame")
    p.add_argument("--fps", type=finite_float, default=30.0, help="samples per second of --cache, 0.001 to 1000 (default 30)")


def run(args: argparse.Namespace) -> int:
    from .progress import stage_progress
    from .io.readers import stderr_progress
    from .export_job import check_fps
    from .transfer_job import transfer_animation

    progress = stage_progress(quiet=args.quiet)
    report = transfer_animation(
        args.input[0] if len(args.input) == 1 else list(args.input), args.target, args.output, markers=args.markers, plain=args.plain,
        progress=None if args.quiet else stderr_progress("transferring"), reference=args.reference,
        correspondence_mesh=args.correspondence_mesh, fmt=args.format, cache_dir=False if args.no_cache else None,
        read_progress=progress("reading frames"), force=args.force, correction=args.correction,
        point_cache=args.cache, fps=check_fps(args.fps),
    )
    if not args.quiet:
        timings = report.get("timings", {}) if isinstance(report, dict) else {}
        print(f"transferred onto {args.target}; results in {args.output}/")
        if timings:
            print("time (s): " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items() if isinstance(v, (int, float))))
    return 0
