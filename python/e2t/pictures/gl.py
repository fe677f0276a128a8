"""The GL context MuJoCo renders into, chosen by e2t: ``MUJOCO_GL=osmesa`` (and
``PYOPENGL_PLATFORM=osmesa``) when the user has not set them and OSMesa loads, set before
MuJoCo is imported here; the context of that backend made by e2t itself, so it works even
when MuJoCo was imported earlier in the process with another default; every context
freed once, before the interpreter's exit tears OpenGL down."""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import sys
import weakref

import numpy as np

from e2t.errors import E2TError, RenderError


def _osmesa_loadable() -> bool:
    import ctypes
    import ctypes.util

    for name in (ctypes.util.find_library("OSMesa"), "libOSMesa.so.8", "libOSMesa.so"):
        if name:
            try:
                ctypes.CDLL(name)
                return True
            except OSError:
                pass
    return False


def _triton_before_osmesa() -> None:
    """Import triton (PyTorch's compiler, which Lightning imports), where it is installed,
    before OSMesa is loaded: OSMesa brings the system's libLLVM, and triton, which carries
    an LLVM of its own, crashes the process (a segmentation fault in its import) when it
    is loaded after it. Loaded first, both work. About 0.1 s, once, and only where
    PyTorch's stack is installed."""
    import importlib
    import importlib.util

    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        with contextlib.suppress(Exception):  # a broken triton is PyTorch's to report, when it is used
            importlib.import_module("triton")


def _gl_defaults() -> None:
    """MUJOCO_GL=osmesa (and PYOPENGL_PLATFORM=osmesa) unless the user chose, but only
    when the OSMesa library loads: with MUJOCO_GL=osmesa and no library, `import mujoco`
    itself fails (in this process and in every child that inherits the variable)."""
    if os.environ.get("MUJOCO_GL", "").strip().lower() in ("", "osmesa"):
        _triton_before_osmesa()
    if not os.environ.get("MUJOCO_GL", "").strip() and _osmesa_loadable():
        os.environ["MUJOCO_GL"] = "osmesa"
    if os.environ.get("MUJOCO_GL", "").strip().lower() == "osmesa" and not os.environ.get("PYOPENGL_PLATFORM"):
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"


_gl_defaults()

try:
    import mujoco  # after the GL defaults, on purpose
except ImportError:
    raise
except Exception as _e:  # MuJoCo imports the MUJOCO_GL backend, and PyOpenGL fails with AttributeError when its library is missing
    raise E2TError(
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}: importing MuJoCo failed ({type(_e).__name__}: {_e}); install Debian's libosmesa6 "
        "(`make setup` does) or set MUJOCO_GL to a backend this machine has (egl, glfw)"
    ) from None



# ---------------------------------------------------------------------------
# the GL context


def gl_backend() -> str:
    """The backend e2t renders with: ``MUJOCO_GL``, or ``osmesa`` when it is not set."""
    return os.environ.get("MUJOCO_GL", "osmesa").strip().lower() or "osmesa"


def install_hint(backend: str) -> str:
    if backend == "osmesa":
        return "install Debian's OSMesa (`make setup` does: apt-get install -y libosmesa6), or set MUJOCO_GL=egl"
    if backend == "egl":
        return "install an EGL driver (Debian: libegl1 and libgl1-mesa-dri), or set MUJOCO_GL=osmesa"
    return "set MUJOCO_GL=osmesa (software, needs Debian's libosmesa6) or MUJOCO_GL=egl"


def context_class():
    backend = gl_backend()
    try:
        if backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "glfw":
            from mujoco.glfw import GLContext
        else:
            raise RenderError(f"MUJOCO_GL={backend}", "not a backend e2t render can use (osmesa, egl or glfw)")
    except RenderError:
        raise
    except Exception as e:  # PyOpenGL raises several kinds when the library is missing
        raise RenderError(f"MUJOCO_GL={backend}", f"cannot load the OpenGL library ({type(e).__name__}: {e}); {install_hint(backend)}") from None
    return _freed_once(GLContext)


@functools.cache
def _freed_once(base: type) -> type:
    """MuJoCo's GL context class with a `free` that does nothing the second time and a
    `__del__` that never raises. MuJoCo's own `__del__` frees again, also after an
    explicit `free`, and at interpreter exit, when the OpenGL module it calls is already
    torn down, that prints a traceback ('NoneType' object has no attribute
    'OSMesaDestroyContext'); e2t frees its contexts itself (`Offscreen.close`, at exit
    `_close_all`)."""

    class Context(base):  # type: ignore[misc, valid-type]
        def free(self) -> None:
            if getattr(self, "_context", None) is None:  # freed already, or never made
                return
            super().free()

        def __del__(self) -> None:
            try:  # plain try: at interpreter exit even contextlib may be gone
                self.free()
            except Exception:  # nothing to report to; the process frees it
                pass

    Context.__name__ = Context.__qualname__ = f"{base.__module__}.{base.__name__} (freed once)"
    return Context


_OPEN: weakref.WeakSet = weakref.WeakSet()  # render targets not closed yet


@atexit.register
def _close_all() -> None:
    """Close the render targets still open at interpreter exit, while the GL modules
    are still there."""
    for off in list(_OPEN):
        with contextlib.suppress(Exception):
            off.close()


_AVAILABLE: tuple[bool, str] | None = None


def gl_available() -> tuple[bool, str]:
    """Whether an offscreen GL context of the backend in force can be made here:
    ``(True, backend)`` or ``(False, the reason)``. Tried once per process."""
    global _AVAILABLE
    if _AVAILABLE is None:
        try:
            ctx = context_class()(8, 8)
            ctx.make_current()
            ctx.free()
            _AVAILABLE = (True, gl_backend())
        except Exception as e:
            _AVAILABLE = (False, str(e))
    return _AVAILABLE


class Offscreen:
    """An offscreen MuJoCo render target of one size (GL context, mjrContext, buffers)."""

    def __init__(self, model, width: int, height: int):
        try:
            self.gl = context_class()(width, height)
            self.gl.make_current()
        except RenderError:
            raise
        except Exception as e:
            backend = gl_backend()
            raise RenderError(f"MUJOCO_GL={backend}", f"cannot create an offscreen GL context ({type(e).__name__}: {e}); {install_hint(backend)}") from None
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb = np.empty((height, width, 3), dtype=np.uint8)
        _OPEN.add(self)

    def render(self, scene) -> np.ndarray:
        self.gl.make_current()
        mujoco.mjr_render(self.rect, scene, self.con)
        mujoco.mjr_readPixels(self.rgb, None, self.rect, self.con)
        return np.flipud(self.rgb).copy()  # GL's rows go bottom-up

    def close(self) -> None:
        """Free the mjrContext, then the GL context (idempotent; also done at exit)."""
        _OPEN.discard(self)
        if getattr(self, "con", None) is not None:
            self.gl.make_current()
            self.con.free()
            self.con = None
        if getattr(self, "gl", None) is not None:
            self.gl.free()
            self.gl = None
