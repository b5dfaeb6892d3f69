"""Import open3d, first loading the ``libusb-1.0`` that its wheel links against.

open3d 0.20's wheel needs ``libusb-1.0.so.0``, which a fresh Debian machine lacks; PyPI's
``libusb-package`` ships the library, and loading it globally first satisfies the link.
Call :func:`open3d` where open3d is needed (never at import time of an mvs module).
"""

from __future__ import annotations

import ctypes
import functools
import types


@functools.cache
def open3d() -> types.ModuleType:
    try:
        import libusb_package

        path = libusb_package.get_library_path()
        if path is not None:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError):
        pass  # a system libusb may still be there
    import open3d as o3d

    return o3d
