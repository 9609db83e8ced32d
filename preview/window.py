"""``nmpreview MODEL.nmpack --window``: the view-dependent LOD in a real window.

A GLFW window with an OpenGL 3.3 core context; moderngl draws into it
through the same ``Renderer`` as the headless PNGs (``Renderer(ctx=...)``),
so a frame in the window is the frame ``-o`` would write, plus an overlay.

Controls:

- left drag: orbit (turntable about the up vector, elevation kept off the poles);
- right or middle drag, or shift + left drag: pan;
- scroll wheel: dolly towards the target (multiplicative);
- 1..6: shading ``render.SHADINGS`` (vertex, normalmap, lut, envmap,
  isophotes, reflection-lines);
- + / - (keypad too): pixel tolerance times / divided by 2;
- R: reset the camera; P or F12: screenshot PNG; Esc or Q: close.

The overlay (top left) shows the frame time (LOD + draw) and the rate it
would sustain, triangles, visible patches, the largest visible error and the
tolerance, in pixels, and the shading; the title holds a shorter summary.
Screenshots are the window's contents, overlay included.

Example::

    scene = load_scene("wheel_rim.nmpack")
    require_display()
    cam = auto_camera(scene.bounds, (1024, 768), 35)
    run_window(scene, cam, WindowOptions(shading="isophotes", screenshot="shots/%02d.png"))

Contributor notes:

* Toolkit: GLFW (the ``glfw`` wheel ships libglfw for X11 and Wayland, so
  no Debian package is needed beyond GL itself). pyglet carries its own GL
  bindings next to moderngl's; Qt (PySide6) is ~200 MB for one window;
  SDL2 needs a system library. GLFW only makes the context current and
  moderngl takes it over with ``create_context()``.
* Frames are drawn on demand: ``glfw.wait_events_timeout`` sleeps until
  input arrives, so an idle window costs nothing. It wakes every
  ``idle_wait_s`` even so: a plain ``wait_events`` blocks inside C, where
  Ctrl+C is not seen until the next event. A frame whose LOD deferred work
  to later frames (``stats["deferred"]``) asks for the next one at once, so
  the view converges without input.
* The overlay is text drawn by PIL into an RGBA texture, re-uploaded only
  when the text changes, and alpha-blended on a quad over the frame after
  the blit. A glyph atlas would be faster to change, but the text changes
  once per frame at most and a 300x80 texture uploads in microseconds.
* A tolerance change or a change between vertex and normal-mapped shading
  builds a new ``Lod`` (``LodOptions`` is frozen): the next frame
  re-tessellates every visible patch, as the first frame of ``-o`` does,
  rather than editing the options of a live LOD state under its cache.
* Screenshots read the window's back buffer after the overlay and before
  the swap: what is on screen, not the renderer's framebuffer.
* Input callbacks only update state; the loop does the work (LOD, GL,
  files), so an error there surfaces in one place with its exit code.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nmcompile.errors import OptionsError
from nmcompile.files import atomic_write

from .lod import MAX_PIXEL_ERROR, MIN_PIXEL_ERROR, Lod, LodOptions
from .render import SHADINGS, Renderer, RenderError
from .view import Camera

log = logging.getLogger("nmcompile.preview")

NO_DISPLAY_HINT = "use -o FILE.png for headless PNGs, or run under xvfb-run"
MAX_ELEVATION_DEG = 89.0  # the up vector may not be parallel to the view (Camera.validate)


@dataclass(frozen=True)
class WindowOptions:
    """Options of the interactive window.

    shading: the first shading mode, one of ``render.SHADINGS``.
    pixel_error: the first pixel tolerance; +/- double / halve it within
        [MIN_PIXEL_ERROR, MAX_PIXEL_ERROR] of ``lod``.
    msaa: multisamples of the shading modes (0: off), as ``Renderer``'s.
    budget_new / budget_updated: LOD triangles per frame for patches entering
        the view / re-tessellated ones (the paper's 1,000 and 10,000): a
        drag stays interactive and later frames catch up.
    screenshot: PNG path of P / F12; with a printf pattern (``shots/%02d.png``)
        the screenshots are numbered from 1, a plain path is rewritten by
        each; None: ``nmpreview-NNNN.png`` in the working folder, the first
        number not yet taken.
    exit_after_screenshot: close once the first screenshot is written
        (scripts, tests).
    title: the window title's prefix (the model's name, say).
    background: RGB in [0, 1] behind the model: mid grey-blue, apart from both
        the unlit sides (ambient 0.18) and the white isophote bands.
    orbit_deg_per_px: turntable degrees per pixel of a left drag.
    zoom_step: distance factor per scroll-wheel click (> 1).
    idle_wait_s: the longest sleep of an idle window between checks (Ctrl+C).
    """

    shading: str = "normalmap"
    pixel_error: float = 0.67
    msaa: int = 4
    lookup: str = "p2-parallax"  # the normal-map lookup, as ``Renderer``'s
    budget_new: int | None = 1000
    budget_updated: int | None = 10000
    screenshot: str | os.PathLike | None = None
    exit_after_screenshot: bool = False
    title: str = "nmpreview"
    background: tuple = (0.30, 0.32, 0.36)
    orbit_deg_per_px: float = 0.4
    zoom_step: float = 1.15
    idle_wait_s: float = 0.25

    def validate(self) -> None:
        if self.shading not in SHADINGS:
            raise OptionsError(f"preview: --shading {self.shading!r} is not one of {', '.join(SHADINGS)}")
        LodOptions(pixel_error=self.pixel_error, budget_new=self.budget_new,
                   budget_updated=self.budget_updated).validate()
        if not (isinstance(self.msaa, int) and 0 <= self.msaa <= 64):
            raise OptionsError(f"preview: --msaa must be a sample count 0..64, got {self.msaa!r}")
        if self.screenshot is not None and "%" in str(self.screenshot):
            try:
                str(self.screenshot) % 1
            except (TypeError, ValueError):
                raise OptionsError(f"preview: --screenshot {self.screenshot!r}: a numbered path needs one %d") \
                    from None
        if len(self.background) != 3 or not all(0.0 <= float(c) <= 1.0 for c in self.background):
            raise OptionsError("preview: the window background must be three numbers in [0, 1]")
        if not (0 < self.orbit_deg_per_px <= 10):
            raise OptionsError("preview: orbit_deg_per_px must be in (0, 10] degrees")
        if not (1 < self.zoom_step <= 4):
            raise OptionsError("preview: zoom_step must be in (1, 4]")
        if not (0 < self.idle_wait_s <= 5):
            raise OptionsError("preview: idle_wait_s must be in (0, 5] seconds")


def screenshot_path(pattern, k: int, folder: Path = Path(".")) -> Path:
    """The k-th screenshot's path (k from 1): see ``WindowOptions.screenshot``."""
    if pattern is None:
        n = k
        while (folder / f"nmpreview-{n:04d}.png").exists():  # never over an earlier session's shots
            n += 1
        return folder / f"nmpreview-{n:04d}.png"
    pattern = str(pattern)
    return Path(pattern % k) if "%" in pattern else Path(pattern)


class Turntable:
    """The window's camera: target, distance, azimuth about the up vector and
    elevation above the plane normal to it, starting from ``camera``.

    Azimuth 0 is the starting view, so any camera (``--eye``) round-trips;
    elevation is clamped to +-MAX_ELEVATION_DEG, so the up vector never lies
    along the view. ``bounds`` (centre, radius) set the depth range and the
    distance limits (1e-3 to 1e3 radii)."""

    def __init__(self, camera: Camera, bounds):
        self.home = camera
        self.centre, self.radius = np.asarray(bounds[0], float), float(bounds[1])
        self.reset()

    def reset(self) -> None:
        c = self.home
        self.up = np.asarray(c.up, float) / np.linalg.norm(c.up)
        self.target = np.asarray(c.target, float)
        d = np.asarray(c.eye, float) - self.target
        self.distance = float(np.linalg.norm(d))
        side = d - (d @ self.up) * self.up  # Camera.validate: never zero
        self.e1 = side / np.linalg.norm(side)
        self.e2 = np.cross(self.up, self.e1)
        self.azimuth = 0.0
        self.elevation = math.degrees(math.asin(float(np.clip(d @ self.up / self.distance, -1, 1))))
        self.elevation = float(np.clip(self.elevation, -MAX_ELEVATION_DEG, MAX_ELEVATION_DEG))
        self.size = (c.width, c.height)

    def _offset(self) -> np.ndarray:
        a, e = math.radians(self.azimuth), math.radians(self.elevation)
        return self.distance * (math.cos(e) * (math.cos(a) * self.e1 + math.sin(a) * self.e2) + math.sin(e) * self.up)

    def camera(self) -> Camera:
        c = self.home
        eye = self.target + self._offset()
        return Camera(tuple(map(float, eye)), tuple(map(float, self.target)), c.up, c.fov_deg, int(self.size[0]),
                      int(self.size[1])).with_depth_range(self.centre, self.radius)

    def orbit(self, dx_deg: float, dy_deg: float) -> None:
        """Dragging right turns the model right; dragging down looks from higher up."""
        self.azimuth = (self.azimuth - dx_deg) % 360.0
        self.elevation = float(np.clip(self.elevation + dy_deg, -MAX_ELEVATION_DEG, MAX_ELEVATION_DEG))

    def pan(self, dx_px: float, dy_px: float, view_height_px: float) -> None:
        """The point at the target's depth follows the pointer."""
        r, u, _ = self.camera().basis()
        mm_per_px = 2 * self.distance * math.tan(math.radians(self.home.fov_deg) / 2) / max(view_height_px, 1.0)
        self.target = self.target + (-dx_px * r + dy_px * u) * mm_per_px

    def dolly(self, clicks: float, step: float) -> None:
        """Scroll up (positive clicks) moves towards the target."""
        log_factor = float(np.clip(clicks * math.log(step), -50.0, 50.0))  # a wild wheel must not overflow
        self.distance = float(np.clip(self.distance * math.exp(-log_factor), self.radius * 1e-3, self.radius * 1e3))


def require_display() -> None:
    """Fail now (RenderError, exit 70) when no window can be opened: no
    display named, the glfw library missing, or GLFW not initializing."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RenderError(f"preview: --window needs a display (DISPLAY and WAYLAND_DISPLAY are unset): "
                          f"{NO_DISPLAY_HINT}")
    glfw = _glfw()
    if not glfw.init():
        raise RenderError(f"preview: --window: no display ({_last_glfw_error() or 'GLFW did not initialize'}): "
                          f"{NO_DISPLAY_HINT}")


_glfw_errors: list = []


def _on_glfw_error(code, description):
    text = description.decode("utf-8", "replace") if isinstance(description, bytes) else str(description)
    _glfw_errors.append(text)
    log.debug("window: GLFW error 0x%x: %s", code, text)


def _last_glfw_error() -> str:
    return _glfw_errors[-1] if _glfw_errors else ""


def _glfw():
    try:
        import glfw
    except ImportError as exc:  # the wheel ships libglfw; a bare import failure means neither is there
        raise RenderError(f"preview: --window needs the glfw package ({exc}): pip install 'glfw>=2.7,<3'; "
                          f"{NO_DISPLAY_HINT}") from None
    glfw.set_error_callback(_on_glfw_error)  # our one-line messages instead of Python warnings
    return glfw


_OVERLAY_VS = """
#version 330
in vec2 in_pos; in vec2 in_uv; out vec2 v_uv;
void main() { gl_Position = vec4(in_pos, 0.0, 1.0); v_uv = in_uv; }
"""
_OVERLAY_FS = """
#version 330
uniform sampler2D u_text; in vec2 v_uv; out vec4 f_color;
void main() { f_color = texture(u_text, v_uv); }
"""


class Overlay:
    """Lines of text in a dark box, top left, alpha-blended over the frame."""

    def __init__(self, ctx, scale: float = 1.0):
        from PIL import ImageFont

        self.ctx = ctx
        self.prog = ctx.program(vertex_shader=_OVERLAY_VS, fragment_shader=_OVERLAY_FS)
        self.vbo = ctx.buffer(reserve=4 * 4 * 4)
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "2f 2f", "in_pos", "in_uv")])
        size = max(10, round(14 * scale))
        try:
            self.font = ImageFont.load_default(size=size)  # FreeType (Pillow >= 10.1)
        except TypeError:
            self.font = ImageFont.load_default()  # the fixed bitmap font
        self.margin = round(8 * scale)
        self.text = None
        self.texture = None

    def set_text(self, text: str) -> None:
        if text == self.text:
            return
        from PIL import Image, ImageDraw

        pad = self.margin // 2 + 2
        probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
        _, _, x1, y1 = probe.multiline_textbbox((0, 0), text, font=self.font, spacing=3)
        image = Image.new("RGBA", (int(x1) + 2 * pad, int(y1) + 2 * pad), (0, 0, 0, 0))
        draw = ImageDraw.Draw(image)
        draw.rounded_rectangle((0, 0, image.width - 1, image.height - 1), radius=pad, fill=(0, 0, 0, 170))
        draw.multiline_text((pad, pad), text, font=self.font, fill=(255, 255, 255, 255), spacing=3)
        if self.texture is None or self.texture.size != image.size:
            if self.texture is not None:
                self.texture.release()
            self.texture = self.ctx.texture(image.size, 4)
        self.texture.write(image.tobytes())
        self.text = text

    def draw(self, width: int, height: int) -> None:
        """Into the bound framebuffer of ``width`` x ``height`` pixels."""
        if self.texture is None:
            return
        ctx = self.ctx
        tw, th = self.texture.size
        x0, y1 = -1 + 2 * self.margin / width, 1 - 2 * self.margin / height
        x1, y0 = x0 + 2 * tw / width, y1 - 2 * th / height
        # the image's first row (v = 0) at the top: PIL rows go downwards
        self.vbo.write(np.array([x0, y0, 0, 1, x1, y0, 1, 1, x0, y1, 0, 0, x1, y1, 1, 0], np.float32).tobytes())
        ctx.viewport = (0, 0, width, height)
        ctx.disable(ctx.DEPTH_TEST)
        ctx.enable(ctx.BLEND)
        ctx.blend_func = ctx.SRC_ALPHA, ctx.ONE_MINUS_SRC_ALPHA
        self.texture.use(0)
        self.prog["u_text"].value = 0
        self.vao.render(mode=ctx.TRIANGLE_STRIP)
        ctx.disable(ctx.BLEND)  # the renderer draws opaque and does not reset blending

    def release(self) -> None:
        for x in (self.vao, self.vbo, self.prog, self.texture):
            if x is not None:
                x.release()


@dataclass
class _Input:
    """What the callbacks saw since the last frame; the loop acts on it."""

    dirty: bool = True
    drag: str | None = None  # "orbit" or "pan" while a button is held
    drag_button: int | None = None  # the button that started the drag; others wait for it
    last: tuple | None = None  # the pointer at the last motion event
    shading: str | None = None
    tolerance_factor: float = 1.0
    reset: bool = False
    screenshot: bool = False
    resized: tuple | None = None


def run_window(scene, camera: Camera, options: WindowOptions = WindowOptions(), environment=None) -> dict:
    """Show ``scene`` from ``camera`` until closed; returns a summary
    (frames drawn, screenshots written, the last frame's statistics).

    RenderError (exit 70) when no window or GL 3.3 context can be made."""
    options.validate()
    camera.validate()
    glfw = _glfw()
    require_display()
    glfw.default_window_hints()
    glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
    glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
    glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
    glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)  # macOS wants it for a core profile
    glfw.window_hint(glfw.SAMPLES, 0)  # the renderer multisamples off screen; the window only receives blits
    glfw.window_hint(glfw.DEPTH_BITS, 0)
    glfw.window_hint(glfw.STENCIL_BITS, 0)
    window = glfw.create_window(camera.width, camera.height, options.title, None, None)
    if not window:
        error = _last_glfw_error() or "no reason given"
        glfw.terminate()
        raise RenderError(f"preview: --window: could not open a window with OpenGL 3.3 core ({error}): "
                          f"{NO_DISPLAY_HINT}")
    viewer = None
    try:
        viewer = _Viewer(glfw, window, scene, camera, options, environment)
        return viewer.run()
    finally:
        if viewer is not None:
            viewer.close()
        glfw.destroy_window(window)  # and with it the context
        glfw.terminate()


class _Viewer:
    def __init__(self, glfw, window, scene, camera, options, environment):
        import moderngl

        self.glfw, self.window, self.scene, self.o = glfw, window, scene, options
        glfw.make_context_current(window)
        glfw.swap_interval(1)
        try:
            self.ctx = moderngl.create_context(require=330)
        except Exception as exc:
            raise RenderError(f"preview: --window: no OpenGL 3.3 context on the window ({exc}): "
                              f"{NO_DISPLAY_HINT}") from None
        self.renderer = Renderer(scene, environment, ctx=self.ctx, samples=options.msaa, lookup=options.lookup)
        self.overlay = Overlay(self.ctx, max(glfw.get_window_content_scale(window)[1], 1.0))
        self.view = Turntable(camera, scene.bounds)
        self.view.size = glfw.get_framebuffer_size(window)  # a window manager may not grant the size asked
        self.shading = options.shading
        self.pixel_error = float(options.pixel_error)
        self.lod = self._new_lod()
        self.input = _Input()
        self.frames = 0
        self.shots: list[Path] = []
        self.stats: dict = {}
        self.title = None
        glfw.set_mouse_button_callback(window, self._on_button)
        glfw.set_cursor_pos_callback(window, self._on_cursor)
        glfw.set_scroll_callback(window, self._on_scroll)
        glfw.set_key_callback(window, self._on_key)
        glfw.set_framebuffer_size_callback(window, self._on_resize)
        glfw.set_window_refresh_callback(window, lambda w: self._touch())  # exposed after being covered

    def close(self) -> None:
        self.overlay.release()
        self.renderer.release()

    def _new_lod(self) -> Lod:
        return Lod(self.scene, LodOptions(pixel_error=self.pixel_error, normal_mapped=self.shading != "vertex",
                                          budget_new=self.o.budget_new, budget_updated=self.o.budget_updated))

    # -- callbacks: record, the loop acts ------------------------------------
    def _touch(self):
        self.input.dirty = True

    def _on_button(self, window, button, action, mods):
        g = self.glfw
        if action == g.PRESS and self.input.drag is None:
            if button == g.MOUSE_BUTTON_LEFT:
                self.input.drag = "pan" if mods & g.MOD_SHIFT else "orbit"
            elif button in (g.MOUSE_BUTTON_RIGHT, g.MOUSE_BUTTON_MIDDLE):
                self.input.drag = "pan"
            else:
                return
            self.input.drag_button = button
            if self.input.last is None:
                # no motion seen yet; asked later, the server would answer with where the
                # pointer is by now, past motion events still queued (a lost first delta)
                self.input.last = g.get_cursor_pos(window)
        elif action == g.RELEASE and button == self.input.drag_button:
            self.input.drag = self.input.drag_button = None

    def _on_cursor(self, window, x, y):
        i = self.input
        last, i.last = i.last, (x, y)
        if i.drag is None or last is None:
            return
        dx, dy = x - last[0], y - last[1]
        if i.drag == "orbit":
            self.view.orbit(dx * self.o.orbit_deg_per_px, dy * self.o.orbit_deg_per_px)
        else:
            # cursor positions are in window units, which HiDPI screens scale
            self.view.pan(dx, dy, self.glfw.get_window_size(window)[1])
        i.dirty = True

    def _on_scroll(self, window, xoffset, yoffset):
        if yoffset:
            self.view.dolly(yoffset, self.o.zoom_step)
            self.input.dirty = True

    def _on_key(self, window, key, scancode, action, mods):
        g = self.glfw
        if action != g.PRESS:
            return
        # printable keys by the character of the user's layout (a German "+"
        # is not on the US "=" key); the rest by key code
        name = (g.get_key_name(key, scancode) or "").lower()
        keypad = {g.KEY_KP_ADD: "+", g.KEY_KP_SUBTRACT: "-"} | {
            getattr(g, f"KEY_KP_{n}"): str(n) for n in range(1, 7)}
        name = keypad.get(key, name)
        i = self.input
        if key == g.KEY_ESCAPE or name == "q":
            g.set_window_should_close(window, True)
        elif name in ("1", "2", "3", "4", "5", "6"):
            i.shading = SHADINGS[int(name) - 1]
        elif name in ("+", "="):  # "=" is the unshifted "+" of US keyboards
            i.tolerance_factor *= 2.0
        elif name == "-":
            i.tolerance_factor /= 2.0
        elif name == "r":
            i.reset = True
        elif name == "p" or key == g.KEY_F12:
            i.screenshot = True
        else:
            return
        i.dirty = True

    def _on_resize(self, window, width, height):
        self.input.resized = (width, height)
        self.input.dirty = True

    # -- the loop ------------------------------------------------------------
    def run(self) -> dict:
        g = self.glfw
        while not g.window_should_close(self.window):
            if self.input.dirty:
                self._apply_input()
                self._frame()
                if self.frames == 1:
                    log.info("window: ready: first frame on screen (%dx%d, %.0f ms, %d triangles)",
                             *self.view.size, self.stats["ms_frame"], self.stats["triangles"])
                g.poll_events()
            else:
                g.wait_events_timeout(self.o.idle_wait_s)
        log.info("window: closed after %d frames", self.frames)
        return dict(frames=self.frames, screenshots=[str(p) for p in self.shots], last_frame=self.stats)

    def _apply_input(self):
        i = self.input
        if i.resized is not None:
            if tuple(i.resized) != tuple(self.view.size):
                # the renderer keeps a framebuffer per size it has drawn; a drag-resize
                # would pile them up (release() drops them, the renderer stays usable)
                self.renderer.release()
            self.view.size = i.resized
            i.resized = None
        if i.reset:
            size = self.view.size
            self.view.reset()
            self.view.size = size  # the window keeps its size
            i.reset = False
        if i.shading is not None and i.shading != self.shading:
            mapped_before = self.shading != "vertex"
            self.shading = i.shading
            log.info("window: shading %s", self.shading)
            if mapped_before != (self.shading != "vertex"):  # the visible error changes with sin(alpha)
                self.lod = self._new_lod()
        i.shading = None
        if i.tolerance_factor != 1.0:
            tol = float(np.clip(self.pixel_error * i.tolerance_factor, MIN_PIXEL_ERROR, MAX_PIXEL_ERROR))
            i.tolerance_factor = 1.0
            if tol != self.pixel_error:
                self.pixel_error = tol
                self.lod = self._new_lod()
                log.info("window: pixel tolerance %.4g px", tol)

    def _frame(self):
        g, ctx = self.glfw, self.ctx
        self.input.dirty = False
        w, h = self.view.size
        if w < 8 or h < 8:  # minimized, or smaller than a camera may be
            return
        t0 = time.perf_counter()
        cam = self.view.camera()
        meshes, stats = self.lod.frame(cam)
        t1 = time.perf_counter()
        fbo = self.renderer.draw(meshes, cam, self.shading, background=(*self.o.background, 1.0))
        ctx.copy_framebuffer(ctx.screen, fbo)
        t2 = time.perf_counter()
        stats.update(ms_lod=(t1 - t0) * 1e3, ms_draw=(t2 - t1) * 1e3, ms_frame=(t2 - t0) * 1e3)
        self.stats = stats
        self.frames += 1
        ctx.screen.use()
        self.overlay.set_text(self._overlay_text(stats))
        self.overlay.draw(w, h)
        if self.input.screenshot:
            self.input.screenshot = False
            self._screenshot(w, h)
        g.swap_buffers(self.window)
        if stats["deferred"]:
            self.input.dirty = True  # the LOD has work left: converge without waiting for input
        title = (f"{self.o.title} - {self.shading} - {stats['ms_frame']:.0f} ms - {stats['triangles']:,} triangles"
                 f" - {self.pixel_error:.3g} px")
        if title != self.title:
            g.set_window_title(self.window, title)
            self.title = title
        log.debug("window: frame %d: %.1f ms (lod %.1f, draw %.1f), %d triangles, %d visible, max error %.2f px, "
                  "deferred %d", self.frames, stats["ms_frame"], stats["ms_lod"], stats["ms_draw"],
                  stats["triangles"], stats["visible"], stats["max_error_px"], stats["deferred"])

    def _overlay_text(self, s) -> str:
        ms = s["ms_frame"]
        lines = [f"{ms:.1f} ms  ({1e3 / max(ms, 1e-3):.0f} fps)   lod {s['ms_lod']:.1f}  draw {s['ms_draw']:.1f}",
                 f"{s['triangles']:,} triangles   {s['visible']} patches visible",
                 f"max error {s['max_error_px']:.2f} px   tolerance {self.pixel_error:.3g} px",
                 f"shading {SHADINGS.index(self.shading) + 1} {self.shading}"
                 + (f"   converging ({s['deferred']} deferred)" if s["deferred"] else "")]
        return "\n".join(lines)

    def _screenshot(self, w, h):
        from PIL import Image

        # the back buffer after the overlay and before the swap: the window's contents
        data = self.ctx.screen.read(viewport=(0, 0, w, h), components=3, alignment=1)
        image = Image.frombytes("RGB", (w, h), data).transpose(Image.Transpose.FLIP_TOP_BOTTOM)
        path = screenshot_path(self.o.screenshot, len(self.shots) + 1)
        try:
            atomic_write(path, lambda tmp: image.save(tmp, format="PNG", optimize=False))
        except OSError as exc:
            if self.o.exit_after_screenshot:
                raise  # the script asked for this file: exit 74
            log.error("window: screenshot %s not written: %s", path, exc.strerror or exc)
            return
        self.shots.append(path)
        log.info("window: screenshot %s", path)
        if self.o.exit_after_screenshot:
            self.glfw.set_window_should_close(self.window, True)
