"""Opening and closing `mujoco.Renderer`s without damaging the renderers that outlive them."""

from __future__ import annotations

import atexit
import weakref

# Renderers made by open_renderer and not yet closed. A process that exits with one open (every rollout
# worker does) closes them at exit, while the modules are intact: left to __del__ during interpreter
# teardown, close_renderer and mujoco's own GL cleanup find their module globals already None and print
# "Exception ignored ... 'NoneType' object is not callable".
_OPEN: weakref.WeakSet = weakref.WeakSet()


def open_renderer(model, height: int, width: int):
    """A `mujoco.Renderer` for `model`, closed by close_renderer at process exit if still open then."""
    import mujoco

    renderer = mujoco.Renderer(model, height, width)
    _OPEN.add(renderer)
    return renderer


def renderer_is_open(renderer) -> bool:
    """Whether close_renderer (or mujoco's close) has not yet run on it."""
    return getattr(renderer, "_gl_context", None) is not None or getattr(renderer, "_mjr_context", None) is not None


@atexit.register
def _close_open_renderers() -> None:
    for renderer in list(_OPEN):
        close_renderer(renderer)


def close_renderer(renderer) -> None:
    """Free a `mujoco.Renderer`'s MuJoCo render context in its own GL context, then the GL context.

    `mujoco.Renderer.close()` (also what its `__del__` runs) frees the MjrContext's textures and
    framebuffers in whichever GL context is current. Under OSMesa that is the newest renderer's when
    an older one is closed or garbage-collected after a newer one was made; the newer renderer then
    loses its objects and every frame it renders is garbage (measured: mean pixel 25 instead of 215,
    and a segmentation render with ids out of range). Idempotent.
    """
    gl, mjr = getattr(renderer, "_gl_context", None), getattr(renderer, "_mjr_context", None)
    if gl is not None and mjr is not None:
        gl.make_current()
        mjr.free()
        renderer._mjr_context = None
    renderer.close()
    _OPEN.discard(renderer)
