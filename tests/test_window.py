"""``nmpreview --window`` in a real X server (Xvfb) driven by real input (xdotool).

The window test starts ``Xvfb`` on a free display, runs nmpreview there,
orbits with a left drag, switches shading with a key, zooms with the wheel
and takes screenshots with P, then measures the PNGs against each other and
against the headless render of the same camera. Xvfb and xdotool come from
``make setup`` (DEB_PACKAGES): when missing, the test fails and says so; it
skips only where Xvfb is absent AND NMCOMPILE_ALLOW_NO_XVFB=1.

The turntable, the options and the CLI's refusals are tested without a display.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
MODEL = "filleted_part.step"  # the smallest closed sample: ~12 s to compile, 640 triangles at 640x480
SIZE = (640, 480)
READY_TIMEOUT_S = 120  # scene load + first LOD frame on a loaded 2-core machine
OVERLAY = (slice(0, 110), slice(0, 300))  # rows, columns the overlay box may cover at 640x480


# -- the X server and the app ------------------------------------------------

def _require_tools():
    missing = [t for t in ("Xvfb", "xdotool") if shutil.which(t) is None]
    if missing:
        if shutil.which("Xvfb") is None and os.environ.get("NMCOMPILE_ALLOW_NO_XVFB") == "1":
            pytest.skip("Xvfb is not installed and NMCOMPILE_ALLOW_NO_XVFB=1")
        pytest.fail(f"{' and '.join(missing)} not installed: run make setup (it installs the Debian packages "
                    "xvfb and xdotool of the window test)")
    try:
        import glfw  # noqa: F401
    except ImportError as exc:
        pytest.fail(f"the glfw package does not import ({exc}): run make setup")


def _xdo(display, *args, timeout=30):
    env = dict(os.environ, DISPLAY=display)
    return subprocess.run(["xdotool", *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def display():
    """A fresh Xvfb on a free display number; killed when the module is done."""
    _require_tools()
    tried = []
    for n in random.sample(range(100, 1000), 12):
        if Path(f"/tmp/.X11-unix/X{n}").exists() or Path(f"/tmp/.X{n}-lock").exists():
            continue
        log = open(Path(f"/tmp/nmcompile-xvfb-{os.getpid()}-{n}.log"), "w+")
        proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                                stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        ready = False
        while time.monotonic() < deadline and proc.poll() is None:
            if Path(f"/tmp/.X11-unix/X{n}").exists() and _xdo(f":{n}", "getdisplaygeometry").returncode == 0:
                ready = True
                break
            time.sleep(0.1)
        if ready:
            try:
                yield f":{n}"
            finally:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                log.close()
                Path(log.name).unlink(missing_ok=True)
            return
        proc.kill()
        proc.wait()
        log.seek(0)
        tried.append(f":{n}: {' '.join(log.read().split())[-200:]}")
        log.close()
        Path(log.name).unlink(missing_ok=True)
    pytest.fail("Xvfb did not start on any free display: " + "; ".join(tried))


class App:
    """nmpreview --window as a subprocess, its stderr lines collected by a thread."""

    def __init__(self, display, *args):
        env = dict(os.environ, DISPLAY=display)
        env.pop("WAYLAND_DISPLAY", None)  # GLFW would prefer a Wayland compositor to the Xvfb
        self.proc = subprocess.Popen(NMPREVIEW + [str(a) for a in args], env=env, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
        self.display = display
        self.lines: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def log(self) -> str:
        return "\n".join(self.lines)

    def wait_line(self, pattern, timeout=60, start=0) -> re.Match:
        """The first stderr line from ``start`` on matching ``pattern``."""
        deadline = time.monotonic() + timeout
        while True:
            for line in self.lines[start:]:
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None and not self.reader.is_alive():
                pytest.fail(f"nmpreview exited ({self.proc.returncode}) before {pattern!r}:\n{self.log()}")
            if time.monotonic() > deadline:
                pytest.fail(f"no {pattern!r} within {timeout} s:\n{self.log()}")
            time.sleep(0.05)

    def window(self) -> str:
        """The X window id of this process (GLFW sets _NET_WM_PID)."""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            r = _xdo(self.display, "search", "--pid", self.proc.pid)
            ids = r.stdout.split()
            if ids:
                return ids[-1]
            time.sleep(0.2)
        pytest.fail(f"no window of pid {self.proc.pid} on {self.display}:\n{self.log()}")

    def xdo(self, *args):
        r = _xdo(self.display, *args)
        assert r.returncode == 0, f"xdotool {' '.join(map(str, args))}: {r.stderr}"

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.reader.join(5)


@pytest.fixture()
def app(display):
    started = []

    def start(*args):
        a = App(display, *args)
        started.append(a)
        return a

    yield start
    for a in started:
        a.close()


def _wait_file(path: Path, app: App, timeout=60) -> np.ndarray:
    from PIL import Image

    deadline = time.monotonic() + timeout
    while not path.exists():  # written atomically: there means whole
        if app.proc.poll() is not None and not path.exists():
            pytest.fail(f"nmpreview exited ({app.proc.returncode}) without writing {path.name}:\n{app.log()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {path.name} within {timeout} s:\n{app.log()}")
        time.sleep(0.05)
    return np.asarray(Image.open(path).convert("RGB")).astype(np.int16)


def _model_mask(img, bg):
    # the background is one exact colour; the model's unlit sides may be within a few levels of it
    return np.abs(img - bg).max(-1) > 3


def _outside_overlay(shape):
    m = np.ones(shape[:2], bool)
    m[OVERLAY] = False
    return m


def _extreme(img, mask):
    """Fraction of the masked pixels that are near black or near white."""
    return float(((img.max(-1) < 40) | (img.min(-1) > 215))[mask].mean())


@pytest.fixture(scope="module")
def pack(compiled):
    return compiled(MODEL)


@pytest.fixture(scope="module")
def camera_args(pack):
    """An explicit camera that holds the whole model with a margin (the auto
    framing is free to change): --eye and --target for both renders."""
    from nmcompile.preview.scene import load_scene

    centre, radius = load_scene(pack).bounds
    d = np.array([1.0, -1.6, 0.9]) / np.linalg.norm([1.0, -1.6, 0.9])
    fmt = lambda v: ",".join(f"{float(x):.9g}" for x in v)  # noqa: E731
    return ["--eye", fmt(np.asarray(centre) + d * 3.6 * radius), "--target", fmt(centre), "--fov", "35"]


def test_window_real_input(pack, camera_args, app, tmp_path):
    """Orbit (left drag), shading key 5, pan (shift + left drag), wheel zoom
    and the - key in a real window, each followed by a P screenshot; Escape
    closes it. The first screenshot is checked against the headless PNG."""
    from PIL import Image

    from nmcompile.preview.window import WindowOptions

    t_start = time.monotonic()
    size = "%dx%d" % SIZE
    a = app(pack, "--window", "--size", size, *camera_args, "--pixel-error", "0.67",
            "--screenshot", tmp_path / "shot%02d.png", "-v")
    headless = tmp_path / "headless.png"  # the same camera without a window, meanwhile
    ref = subprocess.Popen(NMPREVIEW + [str(pack), "-o", str(headless), "--size", size, *camera_args,
                                        "--pixel-error", "0.67"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        a.wait_line(r"window: ready", READY_TIMEOUT_S)
        t_ready = time.monotonic() - t_start
        win = a.window()
        W, H = SIZE
        a.xdo("windowfocus", win)  # no window manager: focus by hand (and the pointer stays over it)
        a.xdo("mousemove", "--window", win, W // 2, H // 2, "key", "p")
        s1 = _wait_file(tmp_path / "shot01.png", a)
        # left drag: 120 px right and 42 px down, in steps as a hand would
        steps = ["mousemove", "--window", win, 260, 260, "mousedown", "1"]
        for k in range(1, 7):
            steps += ["mousemove", "--window", win, 260 + 20 * k, 260 + 7 * k, "sleep", "0.03"]
        a.xdo(*steps, "mouseup", "1", "key", "p")
        s2 = _wait_file(tmp_path / "shot02.png", a)
        a.xdo("key", "5", "key", "p")  # isophotes, same camera
        s3 = _wait_file(tmp_path / "shot03.png", a)
        a.wait_line(r"window: shading isophotes")
        # shift + left drag: pan 60 px right, 30 px down (the first step counts too)
        a.xdo("mousemove", "--window", win, 300, 300, "keydown", "shift", "mousedown", "1",
              "mousemove", "--window", win, 330, 315, "sleep", "0.03", "mousemove", "--window", win, 360, 330,
              "mouseup", "1", "keyup", "shift", "key", "p")
        s4 = _wait_file(tmp_path / "shot04.png", a)
        a.xdo("mousemove", "--window", win, W // 2, H // 2, "click", "4", "click", "4", "click", "4", "key", "p")
        s5 = _wait_file(tmp_path / "shot05.png", a)
        mark = len(a.lines)
        a.xdo("key", "minus")
        a.wait_line(r"window: pixel tolerance 0\.335 px", start=mark)
        a.xdo("key", "Escape")
        try:
            rc = a.proc.wait(60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"Escape did not close the window:\n{a.log()}")
        a.reader.join(5)
        assert rc == 0, a.log()
        assert ref.wait(120) == 0, ref.stderr.read()
    finally:
        if ref.poll() is None:
            ref.kill()
            ref.wait()
    h = np.asarray(Image.open(headless)).astype(np.int16)
    log = a.log()
    assert "window: closed" in log
    for s in (s1, s2, s3, s4, s5):
        assert s.shape == (H, W, 3)

    bg = s1[-1, -1]
    expect = np.round(np.asarray(WindowOptions().background) * 255)
    assert np.abs(bg - expect).max() <= 1, (bg, expect)
    out = _outside_overlay(s1.shape)
    m1, m2, m3, m4, m5 = (_model_mask(s, bg) & out for s in (s1, s2, s3, s4, s5))
    cover = [float(m.sum() / out.sum()) for m in (m1, m2, m3, m4, m5)]
    assert 0.05 < cover[0] < 0.8, cover

    # the window shows the renderer's frame: the headless PNG of the same camera, pixel for pixel
    solid = (h[..., 3] == 255) & out
    assert float(np.abs(s1 - h[..., :3])[solid].mean()) < 2.0
    assert float((m1 == (h[..., 3] > 0))[out].mean()) > 0.995

    # the overlay: bright text top left, where the headless frame has none
    bright = lambda img: img.min(-1) > 200  # noqa: E731
    text = bright(s1)[OVERLAY] & ~bright(h[..., :3])[OVERLAY]
    assert text.sum() > 300, text.sum()

    # the drag orbited: the silhouette moved and the pixels changed
    moved = float((m1 ^ m2).sum() / (m1 | m2).sum())
    assert moved > 0.1, moved
    assert float(np.abs(s1 - s2)[m1 | m2].mean()) > 15

    # key 5: isophotes, bands of near black and near white, on the same camera
    same = m2 & m3
    assert float((m2 == m3)[out].mean()) > 0.99  # the key changed the shading, not the view
    assert _extreme(s3, same) > 0.5 and _extreme(s3, same) > 5 * _extreme(s2, same), \
        (_extreme(s2, same), _extreme(s3, same))

    # the pan: the same silhouette, moved with the pointer (exactly so at the target's depth;
    # perspective moves nearer parts more, farther ones less)
    (y3, x3), (y4, x4) = (np.argwhere(m).mean(0) for m in (m3, m4))
    assert 0.75 < (x4 - x3) / 60 < 1.25 and 0.75 < (y4 - y3) / 30 < 1.25, (x4 - x3, y4 - y3)
    assert abs(cover[3] / cover[2] - 1) < 0.1, cover

    # three wheel clicks up: closer, so the model covers more of the frame
    assert cover[4] > 1.3 * cover[3], cover

    # the - key halved the tolerance: the next frame has more triangles
    tol = log.index("pixel tolerance 0.335")
    frame = r"window: frame \d+: .*?, (\d+) triangles"
    before, after = ([int(m.group(1)) for m in re.finditer(frame, part)] for part in (log[:tol], log[tol:]))
    assert before and after, log
    assert after[0] > 1.3 * before[-1], (before[-1], after[0])
    print(f"window test: ready after {t_ready:.1f} s, whole test {time.monotonic() - t_start:.1f} s")


def test_window_resize_and_exit_after_screenshot(pack, camera_args, app, tmp_path):
    """The camera follows a resized window; F12 writes the screenshot and
    --exit-after-screenshot closes the window by itself."""
    shot = tmp_path / "resized.png"
    a = app(pack, "--window", "--size", "320x240", *camera_args, "--shading", "vertex", "--screenshot", shot,
            "--exit-after-screenshot")
    a.wait_line(r"window: ready", READY_TIMEOUT_S)
    win = a.window()
    a.xdo("windowsize", win, 500, 300)
    a.xdo("windowfocus", win)
    a.xdo("mousemove", "--window", win, 250, 150)
    deadline = time.monotonic() + 30
    while True:  # the resize reaches the app as an event; wait until X reports the new size
        g = _xdo(a.display, "getwindowgeometry", win).stdout
        if "500x300" in g or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    a.xdo("key", "F12")
    img = _wait_file(shot, a)
    try:
        rc = a.proc.wait(60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"--exit-after-screenshot did not close the window:\n{a.log()}")
    assert rc == 0, a.log()
    assert img.shape == (300, 500, 3)
    bg = img[-1, -1]
    m = _model_mask(img, bg)
    m[:100, :300] = False
    rows, cols = np.nonzero(m)
    # the whole frame is drawn at the new size: the model is centred in it, not in the old 320x240 corner
    assert abs((cols.min() + cols.max()) / 2 - 250) < 40 and abs((rows.min() + rows.max()) / 2 - 150) < 40, \
        (cols.min(), cols.max(), rows.min(), rows.max())


# -- without a display -------------------------------------------------------

def _fake_pack(tmp_path):
    p = tmp_path / "m.nmpack"  # never read: the display is checked first
    p.write_bytes(b"not a pack")
    return p


def test_no_display_exits_70(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run(NMPREVIEW + [str(_fake_pack(tmp_path)), "--window"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 70, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "--window needs a display" in lines[0] and "-o" in lines[0] and "xvfb-run" in lines[0]


def test_unreachable_display_exits_70(tmp_path):
    n = next(n for n in range(5000, 6000) if not Path(f"/tmp/.X11-unix/X{n}").exists())
    env = dict(os.environ, DISPLAY=f":{n}")
    env.pop("WAYLAND_DISPLAY", None)
    r = subprocess.run(NMPREVIEW + [str(_fake_pack(tmp_path)), "--window"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 70, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "xvfb-run" in lines[0], r.stderr


@pytest.mark.parametrize("args, clash", [
    (["-o", "x.png"], "-o"), (["--path", "p.json"], "--path"), (["--compare"], "--compare"),
    (["--mesh-out", "m.ply"], "--mesh-out"), (["--patch-errors", "e.json"], "--patch-errors"),
    (["--stats", "s.csv"], "--stats"), (["--json"], "--json")])
def test_window_refuses_clashes(tmp_path, capsys, args, clash):
    from nmcompile.preview.cli import main

    with pytest.raises(SystemExit) as exc:
        main([str(_fake_pack(tmp_path)), "--window", *args])
    assert exc.value.code == 64
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"does not combine with {clash}" in err[0], err


@pytest.mark.parametrize("args, text", [
    (["-o", "x.png", "--screenshot", "s.png"], "need --window"),
    (["-o", "x.png", "--exit-after-screenshot"], "need --window"),
    (["--window", "--screenshot", "s%d%d.png"], "needs one %d"),
    (["--window", "--pixel-error", "0"], "--pixel-error")])
def test_window_option_errors(tmp_path, capsys, args, text):
    from nmcompile.preview.cli import main

    with pytest.raises(SystemExit) as exc:
        main([str(_fake_pack(tmp_path)), *args])
    assert exc.value.code == 64
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0], err


def test_turntable():
    """Orbit, pan, dolly and reset of the window's camera, without a window."""
    from nmcompile.preview.view import Camera
    from nmcompile.preview.window import MAX_ELEVATION_DEG, Turntable

    bounds = (np.array([1.0, 2.0, 3.0]), 10.0)
    home = Camera((31.0, 2.0, 13.0), (1.0, 2.0, 3.0), (0, 0, 2.0), 35.0, 640, 480).with_depth_range(*bounds)
    t = Turntable(home, bounds)
    same = lambda a, b: all(np.allclose(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)  # noqa: E731
    assert same(t.camera(), home)
    d0 = np.linalg.norm(np.subtract(home.eye, home.target))
    t.orbit(90, 0)  # dragging right: the camera goes left, about the up vector
    c = t.camera()
    r0 = home.basis()[0]
    assert np.allclose(np.subtract(c.eye, c.target) / d0, np.array([-r0[0], -r0[1], 0]) * np.cos(np.radians(
        t.elevation)) + np.array([0, 0, np.sin(np.radians(t.elevation))]))
    t.orbit(0, 1000)  # dragging down: higher, never over the pole
    assert t.elevation == MAX_ELEVATION_DEG
    t.camera().validate()
    t.orbit(0, -5000)
    assert t.elevation == -MAX_ELEVATION_DEG
    t.reset()
    t.dolly(2, 1.25)  # scroll up: closer, multiplicatively
    assert np.isclose(t.distance, d0 / 1.25 ** 2)
    t.dolly(-2, 1.25)
    assert np.isclose(t.distance, d0)
    t.dolly(1e6, 1.25)
    assert np.isclose(t.distance, 10.0 * 1e-3)  # the nearest: a thousandth of the radius
    t.reset()
    r = t.camera().basis()[0]
    t.pan(48, 0, 480)  # the pointer moves right: the target moves left, at the target's depth
    moved = t.target - np.asarray(home.target)
    assert np.allclose(moved / np.linalg.norm(moved), -r)
    assert np.isclose(np.linalg.norm(moved), 0.1 * 2 * d0 * np.tan(np.radians(35) / 2))
    t.reset()
    assert same(t.camera(), home)


def test_window_options_and_screenshot_paths(tmp_path):
    from nmcompile.errors import OptionsError
    from nmcompile.preview.window import WindowOptions, screenshot_path

    WindowOptions().validate()
    for bad in (dict(shading="wire"), dict(pixel_error=1e-5), dict(msaa=65), dict(zoom_step=1.0),
                dict(budget_new=-1), dict(screenshot="a%d%d.png"), dict(background=(2, 0, 0))):
        with pytest.raises(OptionsError, match="^preview: "):
            WindowOptions(**bad).validate()
    assert screenshot_path("s%03d.png", 7) == Path("s007.png")
    assert screenshot_path("s.png", 7) == Path("s.png")
    (tmp_path / "nmpreview-0001.png").write_bytes(b"")
    assert screenshot_path(None, 1, tmp_path) == tmp_path / "nmpreview-0002.png"
