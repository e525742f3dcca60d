"""Closing a `mujoco.Renderer` without damaging the renderers that outlive it."""

from __future__ import annotations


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
