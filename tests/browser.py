"""A real browser for the tests of rerun's web viewer: Debian's chromium, headless, with
software WebGL (SwiftShader), driven by playwright (which downloads no browser here: it
is pointed at the system's chromium). Tests that need it skip, with the reason, where
either is missing; CI installs both (.ci/run).

What "the page shows the recording" means here: the viewer draws into one canvas, so
the test reads pixels. The bench's recording gives every series its own colour
(hil/records/recording.py), so a plot that shows the displacement has pixels of the
sensor's blue; the viewer's own chrome has none (checked on a page with no recording).
"""
from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

SENSOR_BLUE = (31, 119, 180)         # tracking/sensor in hil/records/recording.py
ERROR_RED = (214, 39, 40)            # error/tracking
SERIES = [SENSOR_BLUE, ERROR_RED, (255, 127, 14), (44, 160, 44), (148, 103, 189)]    # the styles' colours
VIEWPORT = {"width": 1600, "height": 1000}


def chromium() -> str | None:
    exe = os.environ.get("HIL_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    return exe if exe and os.path.exists(exe) else None


def skip_reason() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    if chromium() is None:
        return "no chromium here (Debian: apt-get install chromium; or set HIL_CHROMIUM)"
    return None


if skip_reason() and os.environ.get("HIL_REQUIRE_BROWSER"):
    raise RuntimeError(f"HIL_REQUIRE_BROWSER is set, but {skip_reason()}")     # CI: a browser test never skips
needs_browser = pytest.mark.skipif(skip_reason() is not None, reason=skip_reason() or "")


def colour_pixels(png: bytes, colour, tol: int = 12, box=None) -> int:
    """How many pixels of a screenshot lie within ``tol`` of ``colour`` in every channel
    (within ``box`` = (x0, y0, x1, y1) if given)."""
    from PIL import Image
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    if box is not None:
        x0, y0, x1, y1 = box
        a = a[y0:y1, x0:x1]
    return int((np.abs(a - np.asarray(colour, np.int16)) <= tol).all(axis=2).sum())


def series_pixels(png: bytes) -> int:
    """Pixels of the bench's series colours and its channels' (any layout shows some);
    not ch8's grey, which is also the viewer's text."""
    from hil.records.recording import CHANNEL_COLORS
    return sum(colour_pixels(png, c) for c in {*SERIES, *map(tuple, CHANNEL_COLORS)} if len(set(c)) > 1)


class Browser:
    def __init__(self):
        from playwright.sync_api import sync_playwright
        self._pw = sync_playwright().start()
        self._b = self._pw.chromium.launch(
            executable_path=chromium(),
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])

    def page(self, url: str):
        page = self._b.new_page(viewport=VIEWPORT)
        page.goto(url)
        return page

    def close(self):
        self._b.close()
        self._pw.stop()


def wait_for(page, predicate, timeout_s: float = 90.0, every_s: float = 1.0) -> bytes:
    """Screenshots of ``page`` until ``predicate(png)`` holds; the last one either way.

    The viewer loads its wasm and then the recording at the speed of a software
    renderer on a shared machine (8-30 s here): polling the picture is the only signal
    a canvas gives."""
    deadline = time.monotonic() + timeout_s
    while True:
        png = screenshot(page)
        if predicate(png) or time.monotonic() > deadline:
            return png
        time.sleep(every_s)


def screenshot(page, tries: int = 5) -> bytes:
    """A PNG of the page. Chromium refuses a capture now and then while the software
    renderer is busy with a frame ("Unable to capture screenshot"): ask again."""
    from playwright.sync_api import Error
    for i in range(tries):
        try:
            return page.screenshot()
        except Error:
            if i == tries - 1:
                raise
            time.sleep(1)


def start_hil(args: list[str], timeout_s: float = 60.0, nice: int = 0):
    """``hil ARGS`` as a process of its own; returns it, the first URL it prints, and the
    list its output keeps filling (a thread reads it: a pipe nobody reads would block it).
    ``nice``: its scheduling niceness (a lock-step run streaming to a browser on the same
    two cores, niced, leaves the software renderer the CPU it needs to draw)."""
    import queue
    import threading
    proc = subprocess.Popen([sys.executable, "-m", "hil", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=dict(os.environ, CI="1"), preexec_fn=(lambda: os.nice(nice)) if nice else None)
    seen: list[str] = []
    lines: queue.Queue = queue.Queue()

    def read():
        for line in proc.stdout:
            seen.append(line)
            lines.put(line)
        lines.put(None)
    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        if line.strip().startswith("http://"):
            return proc, line.strip(), seen
    proc.kill()
    proc.wait()
    raise AssertionError("hil printed no URL:\n" + "".join(seen))
