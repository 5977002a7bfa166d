"""Optional dependencies of the file formats: one line saying which ``pip install`` a format needs."""

from __future__ import annotations

import importlib

from ..errors import InputError

#: module -> (extra, PyPI distribution) of the formats that need one.
EXTRAS = {"pxr": ("usd", "usd-core"), "alembic3d": ("alembic", "alembic3d")}


def need(module: str, path, what: str):
    """Import ``module`` or raise InputError(path, ...) naming the ``pip install`` that brings it.

    Parameters
    ----------
    module : {"pxr", "alembic3d"}
    path : str or os.PathLike
        The file being read or written (the one line names it).
    what : str
        e.g. ``"writing .usd"``.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        extra, dist = EXTRAS[module]
        raise InputError(path, f"{what} needs {dist}: pip install 'nearrigid[{extra}]' "
                               f"(or 'nearrigid[formats]')") from None
