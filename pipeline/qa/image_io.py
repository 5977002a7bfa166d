"""PNG files of sheet images (Pillow), written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from nearrigid.validate import InputError


def check_png_path(path) -> Path:
    """``path`` as a Path if it names a ``.png`` in an existing folder; else :class:`InputError`."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"{path}: expected a .png file name")
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    return path


def encode_png(image) -> bytes:
    """``(H, W, 3) uint8`` as the bytes of an 8-bit RGB PNG."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), mode="RGB").save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def write_png(path, image) -> Path:
    """Write ``(H, W, 3) uint8`` as PNG atomically.

    Through :func:`pipeline.io.atomic.atomic_file` with ``cleanup``: the PNG is built under the
    locked sibling ``NAME.tmp-PID-HEX`` and renamed onto ``path``; one a killed run left behind
    is removed by the next write of ``path``.
    """
    from ..io.atomic import atomic_file

    path = Path(path)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"{path}: expected an (H, W, 3) image, got shape {img.shape}")
    check_png_path(path)
    data = encode_png(img)
    with atomic_file(path, "wb", cleanup=True) as f:
        f.write(data)
    return path


def read_png(path) -> np.ndarray:
    """Read a PNG as ``(H, W, 3) uint8`` (alpha dropped, grey expanded)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with Image.open(path) as im:
            return np.ascontiguousarray(np.asarray(im.convert("RGB")))
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: not a readable PNG ({exc})") from None
