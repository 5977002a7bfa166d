"""The child process that reads one mesh of an Alembic or USD cache and streams it to its parent.

``python -m pipeline.io.cache_child abc|usd FILE [MESH]`` runs :mod:`pipeline.io.alembic_cache` or
:mod:`pipeline.io.usd_cache` and writes records to stdout, each a one-byte tag, an 8-byte
little-endian length and the payload:

``H``  JSON: ``n`` points, ``times`` (one per sample), ``counts`` and ``indices`` (lengths of
       the two int32 arrays that follow as raw records ``C`` and ``I``), ``meta`` for the report.
``C``, ``I``  the polygons' corner counts and corner indices of sample 0 (int32).
``P``  one sample's ``(n, 3)`` float64 world-space points, in sample order.
``E``  JSON ``{"problem": ...}``: the file cannot be read as asked; nothing follows.

Why a child: the C++ libraries print their own errors on stderr and may abort or crash on a
corrupt file; in a child their output is captured and a crash is the child's exit status, so the
user still sees one line (:mod:`pipeline.io.cache_reader`). It imports numpy and the one
library only (not nearrigid), so it starts quickly; memory here is one sample at a time.
"""

from __future__ import annotations

import json
import struct
import sys

import numpy as np

from .cache_common import CacheProblem

_LEN = struct.Struct("<Q")


def _send(out, tag: bytes, payload) -> None:
    view = memoryview(payload).cast("B")
    out.write(tag + _LEN.pack(view.nbytes))
    out.write(view)


def _send_json(out, tag: bytes, obj) -> None:
    _send(out, tag, json.dumps(obj).encode())


def _open(kind: str, path: str, mesh: str | None):
    if kind == "abc":
        from .alembic_cache import open_alembic_mesh as opener
    else:
        from .usd_cache import open_usd_mesh as opener
    return opener(path, mesh)


def stream(kind: str, path: str, mesh: str | None, out) -> None:
    """Write the records for ``mesh`` of ``path`` to the binary stream ``out`` (see the module notes)."""
    try:
        cache = _open(kind, path, mesh)
        counts = np.ascontiguousarray(cache.counts, dtype="<i4")
        indices = np.ascontiguousarray(cache.indices, dtype="<i4")
        _send_json(out, b"H", {"n": int(cache.n), "times": list(cache.times), "counts": int(counts.size),
                               "indices": int(indices.size), "meta": cache.meta})
        _send(out, b"C", counts)
        _send(out, b"I", indices)
        for P in cache.samples():
            _send(out, b"P", np.ascontiguousarray(P, dtype="<f8"))
    except CacheProblem as exc:
        _send_json(out, b"E", {"problem": str(exc)})
    except ImportError as exc:  # found by the parent but broken here
        extra = "alembic" if kind == "abc" else "usd"
        _send_json(out, b"E", {"problem": f"cannot import the {extra} extra's library ({exc}); "
                                          f"pip install 'nearrigid[{extra}]'"})
    except Exception as exc:  # noqa: BLE001 - whatever the C++ library raised: the file is bad
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[-1].strip()
        name = "Alembic" if kind == "abc" else "USD"
        _send_json(out, b"E", {"problem": f"cannot read it as {name} ({first[:300]})"})
    out.flush()


if __name__ == "__main__":
    stream(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 and sys.argv[3] else None, sys.stdout.buffer)
