"""rerun's web viewer, opened in a real browser (tests/browser.py): ``hil view --web`` of
a run and of a campaign, checked by what the page shows."""
from __future__ import annotations

import random
import socket
import time

import pytest

from browser import (ERROR_RED, SENSOR_BLUE, Browser, colour_pixels, needs_browser, screenshot, series_pixels, start_hil,
                     wait_for)
from hil.cli import main as cli_main
from hil.run import RunConfig, run


def free_ports(n: int = 3) -> int:
    """A port p with p..p+n-1 free on loopback (the page, the gRPC proxy, a catalog)."""
    from hil.records.web import port_free
    rng = random.Random()
    for _ in range(200):
        p = rng.randrange(20000, 40000)
        if all(port_free("127.0.0.1", p + i) for i in range(n)):
            return p
    raise AssertionError("no free ports")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("web") / "run"
    run(RunConfig(duration_s=1.0, out=str(out), progress=False))
    return out


@pytest.fixture(scope="module")
def browser():
    b = Browser()
    yield b
    b.close()


def test_hil_view_web_refuses_a_taken_port_with_one_line(short_run, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert cli_main(["view", str(short_run), "--web", "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"hil view: --port: port {port} on 127.0.0.1 is taken (another viewer or server?); pick another " \
                  f"with --port"
    assert cli_main(["view", str(short_run), "--web", "--port", "70000"]) == 2
    assert "--port: 70000 is not a TCP port (expected 1-65535)" in capsys.readouterr().err


@needs_browser
def test_hil_view_web_shows_a_run_in_the_browser(short_run, browser):
    # issue 27: a headless bench serves a finished run to a laptop's browser. The page
    # opens the run in its own layout: the displacement in the sensor's blue and the
    # tracking error in red, neither of which the viewer's page shows without it.
    port = free_ports()
    proc, url, printed = start_hil(["view", str(short_run), "--web", "--port", str(port)])
    try:
        assert url == f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port + 1}%2Fproxy"
        empty = browser.page(f"http://127.0.0.1:{port}/")              # the same viewer, no recording
        bare = wait_for(empty, lambda p: False, timeout_s=3)
        empty.close()
        page = browser.page(url)
        png = wait_for(page, lambda p: colour_pixels(p, SENSOR_BLUE) > 1000 and colour_pixels(p, ERROR_RED) > 300)
        (short_run / "web-view.png").write_bytes(png)
        assert colour_pixels(png, SENSOR_BLUE) > 1000 and colour_pixels(png, ERROR_RED) > 300, \
            f"the page did not show the run (screenshot: {short_run / 'web-view.png'})"
        assert colour_pixels(bare, SENSOR_BLUE) < 50 and colour_pixels(bare, ERROR_RED) < 50
    finally:
        proc.terminate()
        text = "".join(printed) + proc.communicate(timeout=20)[0]
    assert proc.returncode == 0, text                # SIGTERM ends serving like Ctrl-C
    assert f"ssh -L {port}:127.0.0.1:{port} -L {port + 1}:127.0.0.1:{port + 1} USER@BENCH" in text
    assert f"a native viewer instead: rerun rerun+http://127.0.0.1:{port + 1}/proxy" in text
    assert not any(_listening(port + i) for i in range(2))   # the web server went with it


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@needs_browser
def test_the_campaign_view_opens_a_case_in_the_browser(tmp_path, browser):
    # issue 25: the campaign view opened in rerun's viewer itself. The page opens the
    # campaign's catalog; its dataset's table lists the cases; a double click on a row
    # opens that case's recording (in the viewer's own layout: the catalog carries no
    # blueprint), whose plots show the series' colours the table has none of.
    # The positions are those of rerun 0.41's layout at 1600x1000 (pinned in pyproject).
    from test_campaign import SMALL, write

    from hil.campaign import run_campaign
    out = tmp_path / "camp"
    run_campaign(write(tmp_path, SMALL), out, progress=False)
    port = free_ports()
    proc, url, printed = start_hil(["view", str(out), "--web", "--port", str(port)])
    try:
        assert url == f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port + 2}"
        page = browser.page(url)
        selected = (24, 106, 221)                         # the viewer's selection, behind the dataset's name
        row = (10, 114, 90, 131)                          # the sources panel's third row: the dataset's
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:                # the panel lists it once the page has loaded
            page.mouse.click(50, 122)
            table = screenshot(page)
            if colour_pixels(table, selected, tol=6, box=row) > 600:
                break
            time.sleep(1)                                 # a canvas gives no event to wait on: look again
        assert colour_pixels(table, selected, tol=6, box=row) > 600, "the catalog's dataset never showed"
        time.sleep(2)         # the dataset's table drawn after its selection (no event either): then no plot in it
        table = screenshot(page)
        assert series_pixels(table) < 100                     # a table, no plot yet
        page.mouse.dblclick(330, 245)                          # the first case's row
        png = wait_for(page, lambda p: series_pixels(p) > 1000)
        (out / "web-case.png").write_bytes(png)
        assert series_pixels(png) > 1000, f"no case opened (screenshot: {out / 'web-case.png'})"
    finally:
        proc.terminate()
        proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert not any(_listening(port + i) for i in (0, 2))
