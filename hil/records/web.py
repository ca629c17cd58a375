"""Recordings served to rerun's web viewer, for a bench without a display.

A lab bench is a headless machine reached over SSH; its recordings are looked at from
a laptop's browser. ``serve`` starts rerun's own web server (``rerun --serve-web``):
the viewer's page on an HTTP port, and the recordings on a gRPC port next to it (rerun's
proxy), or a catalog server's URL (a campaign's dataset) that the page opens itself.

Decisions:
- loopback by default, as the simulation channel: a recording is the lab's data, and a
  server on every interface serves it to anyone who can reach the machine; listening
  elsewhere is an explicit ``bind``. From a laptop: ``ssh -L`` both ports (printed).
- the page's URL names the host the browser must reach: the bind address, or for a
  wildcard bind (``0.0.0.0``, ``::``) this machine's name (rerun's own line says
  ``localhost``, which is the laptop's own loopback when the page is opened there).
- ports are checked before anything starts: a taken port is one line naming the option.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

WEB_PORT = 9090           # rerun's own default web viewer port
WILDCARD = ("0.0.0.0", "::", "")


class ServeError(Exception):
    """A port taken or out of range, or rerun's server that did not start: one line."""


def local_host(bind: str) -> str:
    """The host this machine names to reach its own server bound to ``bind``."""
    return "127.0.0.1" if bind in WILDCARD else bind


def page_host(bind: str) -> str:
    """The host a browser names to reach a server bound to ``bind``."""
    return socket.getfqdn() if bind in WILDCARD else bind


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def server_url(bind: str, port: int) -> str:
    """A rerun server's URL on ``port`` as a browser or viewer elsewhere names it."""
    return f"rerun+http://{_url_host(page_host(bind))}:{port}"


def port_free(bind: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind or "0.0.0.0", port))
        except OSError:
            return False
    return True


def check_port(bind: str, port: int, option: str) -> None:
    if not 1 <= port <= 65535:
        raise ServeError(f"{option}: {port} is not a TCP port (expected 1-65535)")
    if not port_free(bind, port):
        raise ServeError(f"{option}: port {port} on {bind} is taken (another viewer or server?); "
                         f"pick another with {option}")


def page_url(bind: str, web_port: int, sources: list[str]) -> str:
    """The viewer page on ``web_port`` opening every one of ``sources`` (rerun+http URLs)."""
    query = "&".join("url=" + urllib.parse.quote(s, safe="") for s in sources)
    return f"http://{_url_host(page_host(bind))}:{web_port}/?{query}"


def rerun_executable() -> str:
    """The rerun CLI of this Python's rerun-sdk (the viewer the recordings were written for)."""
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return str(Path(sys.executable).with_name("rerun"))


@dataclass
class Served:
    """rerun's web server, running: the page to open, and how to stop it."""
    url: str
    web_port: int
    grpc_port: int | None
    proc: subprocess.Popen
    log: Path
    other_ports: list[int] = field(default_factory=list)     # servers the page also reaches (a catalog)

    bind: str = "127.0.0.1"

    @property
    def stream_url(self) -> str:
        """The gRPC proxy's URL as another machine names it."""
        return f"{server_url(self.bind, self.grpc_port)}/proxy"

    @property
    def local_stream_url(self) -> str:
        """The same as this machine names it (what a run streams into)."""
        return f"rerun+http://{_url_host(local_host(self.bind))}:{self.grpc_port}/proxy"

    def tunnel(self) -> str:
        """The ssh line that brings every port the page reaches to a laptop's loopback."""
        ports = [self.web_port] + [p for p in (self.grpc_port, *self.other_ports) if p]
        return "ssh " + " ".join(f"-L {p}:127.0.0.1:{p}" for p in ports) + " USER@BENCH"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        from firmware_model.rt import stop_process
        stop_process(self.proc)


def _die_with_parent() -> None:
    """Runs in the child before exec: no server outlives the hil command that started it."""
    from firmware_model.rt import die_with_parent
    die_with_parent()


def _die_with_parent_idle() -> None:
    """The same, and the server takes only CPU time nothing else wants (SCHED_IDLE): beside
    a real-time run, serving a viewer must not take the loop's CPU. (Not beside a lock-step
    run: there it would starve, the run taking a CPU whole and not needing one left.)"""
    _die_with_parent()
    idle_priority()


def idle_priority() -> None:
    """This process at SCHED_IDLE where Linux has it (else the lowest nice)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        try:
            os.nice(19)
        except OSError:
            pass


def serve(files: list[Path], *, urls: list[str] = (), other_ports: list[int] = (), bind: str = "127.0.0.1",
          web_port: int = WEB_PORT, grpc_port: int | None = None, memory_limit: str | None = None, log: Path,
          live: bool = False, idle: bool = False, option: str = "--port", start_timeout_s: float = 20.0) -> Served:
    """Start ``rerun --serve-web``: ``files`` loaded into its gRPC proxy on ``grpc_port``
    (default the port after ``web_port``), or with ``live`` the proxy empty, for a run to
    stream into; ``urls`` (servers of their own) opened by the page as they are. Returns
    once the page answers; ``ServeError`` if it does not (``option`` names the port's).
    ``idle``: the server at SCHED_IDLE (beside a real-time run)."""
    check_port(bind, web_port, option)
    cmd = [rerun_executable(), "--serve-web", "--bind", bind or "0.0.0.0", "--web-viewer-port", str(web_port)]
    sources = list(urls)
    if files or live:
        grpc_port = grpc_port or web_port + 1
        check_port(bind, grpc_port, f"{option} (its gRPC port is the next one)")
        cmd += ["--port", str(grpc_port)]
        if memory_limit:
            cmd += ["--server-memory-limit", memory_limit]
        cmd += [str(f) for f in files]
        sources.insert(0, f"{server_url(bind, grpc_port)}/proxy")
    else:
        grpc_port = None
        cmd += sources
    env = dict(os.environ, RERUN_ANALYTICS="0")
    env.setdefault("RUST_LOG", "warn")
    logf = open(log, "wb")
    try:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                preexec_fn=(_die_with_parent_idle if idle else _die_with_parent)
                                if sys.platform.startswith("linux") else None)
    except OSError as e:
        raise ServeError(f"could not start rerun's web server ({cmd[0]}: {e})") from None
    finally:
        logf.close()
    served = Served(page_url(bind, web_port, sources), web_port, grpc_port, proc, log, list(other_ports), bind)
    deadline = time.monotonic() + start_timeout_s
    probe = "127.0.0.1" if bind in WILDCARD else bind
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-3:]
            raise ServeError(f"rerun's web server exited with code {proc.returncode}: " + " / ".join(tail))
        try:
            with socket.create_connection((probe, web_port), timeout=0.5):
                return served
        except OSError:
            time.sleep(0.1)          # polling the port rerun is opening: no event to wait on
    served.stop()
    raise ServeError(f"rerun's web server did not answer on port {web_port} within {start_timeout_s:.0f} s "
                     f"(its log: {log})")
