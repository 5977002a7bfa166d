"""Command-line option types and the defaults ``--help`` shows: one home for ``cli`` and ``batch``.

Standard library only, so building a parser imports nothing heavy.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable

# Defaults shown in --help without importing nearrigid (0.5 s); tests/test_cli.py checks they
# match nearrigid.SegmentParams() and pipeline.run.PipelineParams().
HELP_DEFAULTS = {
    "target_faces": 3000,
    "delta": 0.15,
    "epsilon": 1.0,
    "gamma": 0.1,
    "alpha": 0.5,
    "stop_area": 0.003,
    "method": "refined",
}


def int_at_least(minimum: int, what: str, bound: str) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum``; "expected <what>" when ``text`` is not
    an integer, "expected <bound>" when it is too small."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected {bound}, got {v}")
        return v

    return parse


positive_int = int_at_least(1, "a positive integer", "a positive integer")
worker_count = int_at_least(0, "a number of workers", "0 or more workers")  # batch --jobs: 0 = in-process


def finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def non_negative_error(text: str) -> float:
    """``--max-error``: a finite rigidity error of 0 or more."""
    v = finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a rigidity error of 0 or more, got {text!r}")
    return v


def add_part_count_options(g) -> None:
    """``--method``, ``--parts K`` and ``--max-error E`` (``segment`` and ``batch``); the last two exclude each other."""
    g.add_argument("--method", choices=("refined", "paper"),
                   help=f"'refined': the paper's segmentation, then parts moved to where they move most rigidly "
                        f"(a global rigid-fit refinement); 'paper': the paper's steps only (default {HELP_DEFAULTS['method']})")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--parts", type=positive_int, metavar="K", help="exactly K connected parts (refined method)")
    x.add_argument("--max-error", type=non_negative_error, metavar="E",
                   help="the fewest parts whose rigidity error (as in report.json, on your mesh) is at most E: no "
                        "merge of two neighbouring parts stays within E; up to 64 parts (refined method)")


def add_skin_options(p) -> None:
    """``--skin`` and ``--fps`` of a glTF export, on a parser or an argument group."""
    p.add_argument("--skin", choices=("rigid", "smooth"), default="rigid",
                   help="rigid: every vertex follows its part; smooth: up to 4 joints per vertex from its part and "
                        "the adjacent ones, weights fitted to the animation (default rigid)")
    p.add_argument("--fps", type=finite_float, default=30.0, help="frames per second of the keys, > 0 (default 30)")


def add_export_options(p: argparse.ArgumentParser, what: str) -> None:
    """``--export glb|usd|fbx`` with ``--skin`` / ``--fps``, for ``segment`` and ``batch``."""
    g = p.add_argument_group("rigged export (glTF, USD, FBX)")
    g.add_argument("--export", choices=("glb", "usd", "fbx"), help=what)
    add_skin_options(g)
