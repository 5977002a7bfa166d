"""Text on sheet images: Pillow's built-in scalable FreeType face, drawn into numpy images.

``PIL.ImageFont.load_default(size=...)`` is a FreeType font bundled with Pillow (no font file
on the system needed), anti-aliased at any pixel size. Every call converts the image to Pillow
and back once, so a caller with many labels passes them all to :func:`draw_texts`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: Dark grey of captions and labels.
TEXT_COLOR = (40, 40, 40)


@dataclass(frozen=True)
class Text:
    """One piece of text: ``xy`` in pixels, ``anchor`` as in Pillow (``"la"`` left-top, ``"mm"`` centre)."""

    text: str
    xy: tuple
    size: int = 14
    color: tuple = TEXT_COLOR
    anchor: str = "la"
    halo: tuple | None = None


@lru_cache(maxsize=32)
def font(size: int):
    """Pillow's built-in FreeType face at ``size`` pixels."""
    from PIL import ImageFont

    return ImageFont.load_default(size=max(6, int(size)))


def text_width(text: str, size: int) -> int:
    """Width in pixels of ``text`` at ``size``."""
    return int(np.ceil(font(size).getlength(text)))


def draw_texts(img: np.ndarray, texts, shapes=()) -> None:
    """Draw every :class:`Text` (and Pillow ``shapes``) into ``img (H, W, 3) uint8`` in place.

    ``shapes`` are ``(method, args, kwargs)`` calls on a ``PIL.ImageDraw.Draw`` (e.g.
    ``("line", ([x0, y0, x1, y1],), {"fill": (0, 0, 0), "width": 2})``), drawn before the text.
    """
    from PIL import Image, ImageDraw

    pil = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(pil)
    for method, args, kwargs in shapes:
        getattr(draw, method)(*args, **kwargs)
    for t in texts:
        extra = {"stroke_width": max(1, t.size // 7), "stroke_fill": t.halo} if t.halo is not None else {}
        draw.text(tuple(float(v) for v in t.xy), t.text, font=font(t.size), fill=tuple(t.color), anchor=t.anchor, **extra)
    img[...] = np.asarray(pil)


def draw_text(img: np.ndarray, text: str, xy, size: int = 14, color=TEXT_COLOR, anchor: str = "la") -> None:
    """Draw one line of text into ``img`` in place (see :func:`draw_texts`)."""
    draw_texts(img, [Text(text, tuple(xy), size, tuple(color), anchor)])
