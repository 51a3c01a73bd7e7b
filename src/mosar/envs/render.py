"""Offscreen GL backend selection for MuJoCo: EGL first, then OSMesa, with a clear error when none
works. Must run before ``mujoco`` is imported anywhere in the process."""

from __future__ import annotations

import os

_BACKENDS = ("egl", "osmesa")
_DEBIAN = "libegl1 libgl1-mesa-dri libosmesa6"


def configure_gl() -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) to a backend that can work here; return it.

    A user's explicit ``MUJOCO_GL`` is respected. Otherwise EGL is chosen when its library loads,
    else OSMesa; with neither, a RuntimeError names the Debian packages to install.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
        return chosen
    import ctypes.util

    for backend, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    raise RuntimeError(
        f"no offscreen GL backend found for MuJoCo rendering (tried {', '.join(_BACKENDS)}); "
        f"install Debian's {_DEBIAN} (scripts/setup.sh does this as root) or set MUJOCO_GL"
    )


def make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer``; a GL failure becomes a RuntimeError naming backend and packages."""
    import mujoco

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # pragma: no cover - depends on the machine's GL stack
        raise RuntimeError(
            f"MuJoCo could not create an offscreen renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {err}. "
            f"Install {_DEBIAN} or try MUJOCO_GL=osmesa; if mujoco was imported before mosar.envs, set MUJOCO_GL=egl in the "
            f"environment or import mosar.envs first."
        ) from err
