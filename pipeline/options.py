"""Command-line option types and the defaults ``--help`` shows: one home for ``cli`` and ``batch``.

Standard library only, so building a parser imports nothing heavy. Options only parse text
(a number, an integer); whether a value is allowed is checked once, by the parameter records
(:class:`pipeline.params.PipelineParams`, :class:`nearrigid.SegmentParams`,
:class:`nearrigid.refinement.params.RefineParams`). ``--help`` reads the defaults from those
records' fields when it is printed (:class:`HelpFormatter`), so nothing is copied here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from typing import Callable

#: The program's name in messages and ``report.json``'s command.
PROG = "nearrigid"

#: Options whose name is not the field's (``--lambda`` sets ``RefineParams.lam``).
OPTION_OF_FIELD = {"lam": "--lambda"}


def option_name(field: str) -> str:
    """The command-line option of parameter ``field`` (``max_error`` -> ``--max-error``)."""
    return OPTION_OF_FIELD.get(field, "--" + field.replace("_", "-"))


def field_default(name: str):
    """The default of parameter ``name``: a field of ``PipelineParams``, ``SegmentParams`` or ``RefineParams``."""
    from nearrigid import SegmentParams
    from nearrigid.refinement.params import RefineParams

    from .params import PipelineParams

    for cls in (PipelineParams, SegmentParams, RefineParams):
        for f in dataclasses.fields(cls):
            if f.name == name and f.default is not dataclasses.MISSING:
                return f.default
    raise KeyError(f"no parameter field {name!r} with a default")


class _Placeholders:
    """``DEFAULT["gamma"]`` is ``"{default:gamma}"``, which :class:`HelpFormatter` fills in."""

    def __getitem__(self, name: str) -> str:
        return "{default:%s}" % name


#: Write ``f"... (default {DEFAULT['gamma']})"`` in an option's help.
DEFAULT = _Placeholders()
_PLACEHOLDER = re.compile(r"\{default:(\w+)\}")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """argparse's raw-description formatter, with ``{default:NAME}`` replaced by the field's default.

    The records are imported only when help is printed: building a parser for a run stays light.
    """

    def _expand_help(self, action) -> str:
        return _PLACEHOLDER.sub(lambda m: f"{field_default(m.group(1))}", super()._expand_help(action))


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


def integer(text: str) -> int:
    """An argparse type: any integer (the parameter record says which are allowed)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def add_refinement_options(g) -> None:
    """``--lambda`` (the refinement's boundary weight), for ``segment`` and ``batch``."""
    g.add_argument("--lambda", type=finite_float, metavar="X", dest="lam",
                   help=f"weight of the boundary length against the rigidity error in the rigid-fit refinement, >= 0; "
                        f"larger gives shorter, smoother cuts (default {DEFAULT['lam']})")


def add_part_count_options(g) -> None:
    """``--method``, ``--parts K`` and ``--max-error E`` (``segment`` and ``batch``); the last two exclude each other."""
    g.add_argument("--method", choices=("refined", "paper"),
                   help=f"'refined': the paper's segmentation, then parts moved to where they move most rigidly "
                        f"(a global rigid-fit refinement); 'paper': the paper's steps only (default {DEFAULT['method']})")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--parts", type=integer, metavar="K", help="exactly K connected parts (refined method)")
    x.add_argument("--max-error", type=finite_float, metavar="E",
                   help="the fewest parts whose rigidity error (as in report.json, on your mesh) is at most E: no "
                        "merge of two neighbouring parts stays within E; up to 64 parts (refined method)")


def add_skin_options(p) -> None:
    """``--skin`` and ``--fps`` of a glTF export, on a parser or an argument group."""
    p.add_argument("--skin", choices=("rigid", "smooth"), default="rigid",
                   help="rigid: every vertex follows its part; smooth: up to 4 joints per vertex from its part and "
                        "the adjacent ones, weights fitted to the animation (default rigid)")
    p.add_argument("--fps", type=finite_float, default=30.0, help="frames per second of the keys, 0.001 to 1000 (default 30)")


def add_export_options(p: argparse.ArgumentParser, what: str) -> None:
    """``--export glb|usd|fbx`` with ``--skin`` / ``--fps``, for ``segment`` and ``batch``."""
    g = p.add_argument_group("rigged export (glTF, USD, FBX)")
    g.add_argument("--export", choices=("glb", "usd", "fbx"), help=what)
    add_skin_options(g)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("nearrigid")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


class VersionAction(argparse.Action):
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
