"""The process that talks to a live viewer (``python -m hil.records.relay``): the only
process of a run that holds a gRPC connection to it (hil.records.live starts it).

Why a process: rerun 0.41's gRPC client waits for its viewer without a time limit in
three places that no call of ours can bound (measured with ``rerun --save`` stopped by
SIGSTOP mid-stream): ``disconnect()``, replacing the sink (``set_sinks``,
``memory_recording``), and the interpreter's exit (rerun's atexit shutdown and the
streams' finalisers; rerun issue 12620). A run in whose process such a client lived did
not end while its viewer hung. Here the client lives in this process, which the run
ends (``os._exit``, or a kill after ``close``'s wait) whatever the viewer does.

Protocol: stdin carries frames of a 4-byte big-endian length and a pickle. The first is
``(url, app_id, recording_id, blueprint)``; then ``(name, args, kw)`` recording calls
(``log``, ``send_columns``, ``set_time``, ``send_recording_name``, and ``flush``), or
``("rrd", path, recording_id, blueprint)``: a finished recording's file sent as a
recording of its own (a campaign's cases; a head whose recording_id is None opens no
stream of its own). ``("end", wait_s)`` or the end of input (``--wait`` s): what is held
is sent for up to that long, then the process ends. Stdout says what happened, one line each:
``ready`` (rerun imported and the stream open: what the run's set-up waits for,
live.LiveStream.wait_ready), ``lost <reason>`` (the relay ends right after it), ``done
<calls sent> <rrd files sent>``.

Decisions:
- before its first byte to the viewer, the relay checks that something answers HTTP/2
  at the viewer's address (client preface and an empty SETTINGS frame; a gRPC server
  answers with its SETTINGS at once): a peer that accepts and never answers is found in
  ``PROBE_S`` instead of at the end of the run, and nothing is encoded for it;
- the calls go on without waiting, and a watchdog thread waits for the viewer to take
  everything sent so far, for at most ``STALL_S`` each time: at each ``flush`` frame (the
  recording's, with each chunk: the wait starts the flush), and ``WATCH_S`` after its
  last wait where no flush frame came (a campaign between its cases). A viewer that
  takes nothing for that long (hung, stopped, a dead link) ends the live stream, found
  ``STALL_S`` to ``WATCH_S + STALL_S`` after it stopped (a relay blocked on a stopped
  viewer reads no more flush frames). The
  watchdog used to wait again every 0.5 s besides the relay's own flush at each frame:
  each time it woke the relay's and rerun's idle-class threads at moments of their own
  (docs/performance.md, "Fewer wake-ups at each chunk"). Not a blocking flush per
  chunk: that would hold every chunk for the viewer's round trip (a laptop over an SSH
  tunnel) and a slow proxy's answer (``--serve``'s runs at SCHED_IDLE). Ten seconds, so
  that a loaded machine's slow answers do not end a live view; meanwhile the relay
  blocks in rerun's bounded channel and the live queue drops what it cannot hold, at no
  cost to the run;
- rerun's own log lines (a client failing to flush, once per call) do not reach the
  run's terminal; the run says one line with the reason.
"""
from __future__ import annotations

import os
import pickle
import socket
import struct
import sys
import threading
import urllib.parse

PROBE_S = 2.0
STALL_S = 10.0
#: the watchdog's wait at the latest this long after its last, without a flush frame
WATCH_S = 5.0
PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def probe(url: str, timeout_s: float = PROBE_S) -> str | None:
    """Why nothing at ``url`` takes a gRPC stream (None: a server answered HTTP/2). URLs
    over TLS (rerun+https) are not probed."""
    u = urllib.parse.urlsplit(url)
    if u.scheme != "rerun+http":
        return None
    host, port = u.hostname or "127.0.0.1", u.port or 9876
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as c:
            c.settimeout(timeout_s)
            c.sendall(PREFACE)
            got = b""
            while len(got) < 9:
                part = c.recv(64)
                if not part:
                    return f"{host}:{port} closed the connection without answering HTTP/2 (not a rerun viewer?)"
                got += part
    except socket.timeout:
        return f"{host}:{port} accepted the connection and did not answer in {timeout_s:g} s (a hung viewer?)"
    except OSError as e:
        return f"nothing takes a connection at {host}:{port} ({e.strerror or e})"
    if got[3] != 0x04:                   # a SETTINGS frame comes first from an HTTP/2 server
        return f"{host}:{port} does not speak HTTP/2 (not a rerun viewer?)"
    return None


def frame(obj) -> bytes:
    body = pickle.dumps(obj, protocol=5)
    return struct.pack(">I", len(body)) + body


def read_frame(f):
    head = f.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack(">I", head)
    body = f.read(n)
    if len(body) < n:
        return None
    return pickle.loads(body)


def picklable_descriptors() -> None:
    """rerun's ComponentDescriptor (in every column list) pickled by its three fields."""
    import copyreg

    from rerun_bindings import ComponentDescriptor
    copyreg.pickle(ComponentDescriptor, lambda d: (ComponentDescriptor, (d.component, d.archetype, d.component_type)))


_said = threading.Lock()


def _say(line: str) -> None:
    with _said:
        sys.stdout.write(line.replace("\n", " ") + "\n")
        sys.stdout.flush()


def _lost(e: Exception) -> None:
    msg = f"{type(e).__name__}: {e}"
    if "timed out" in msg.lower():
        msg = f"the viewer took nothing for {STALL_S:g} s (hung, stopped, or a link too slow)"
    _say(f"lost {msg}")
    os._exit(0)


def _watch(rec, done: threading.Event, kick: threading.Event) -> None:
    """Ends the relay once its viewer takes nothing for STALL_S (module doc): waits for all
    sent so far at each ``flush`` frame (``kick``: the recording's, with each chunk) or,
    without one, ``WATCH_S`` after the last wait."""
    while True:
        kick.wait(WATCH_S)
        kick.clear()
        if done.is_set():
            return
        try:
            rec.flush(timeout_sec=STALL_S)
        except Exception as e:
            if not done.is_set():
                _lost(e)
            return


def _priority(idle: bool) -> None:
    """``idle``: SCHED_IDLE, until the process that started the relay lifts it
    (live.Relay.lift: a call overdue, or the recording's close); else SCHED_OTHER, at the niceness of the
    process that started the relay (the run's on the lock-step clock), for every thread to
    come. Not the policy a child keeps from the thread that started it (the real-time
    writer's, SCHED_IDLE or not as its backlog goes): a relay that kept SCHED_IDLE to the
    end fell behind on a loaded machine, was killed at the run's end holding its last
    chunks, and the viewer got nothing (seen under the test suite); nor a niceness of its
    own: at +10 beside a lock-step run on a loaded machine it fell so far behind that a
    viewer connecting late to ``--serve`` got the run's first seconds, not its newest."""
    try:
        policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
        if os.sched_getscheduler(0) != policy:
            os.sched_setscheduler(0, policy, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m hil.records.relay", description=__doc__.splitlines()[0])
    ap.add_argument("--wait", type=float, default=3.0, help="seconds to send what is held at the end")
    ap.add_argument("--idle", action="store_true", help="start at SCHED_IDLE (the parent lifts it)")
    a = ap.parse_args(argv)
    os.environ.setdefault("RUST_LOG", "off")
    _priority(a.idle)
    inp = sys.stdin.buffer
    head = read_frame(inp)
    if head is None:
        os._exit(0)
    url, app_id, recording_id, blueprint = head
    why = probe(url)
    if why:
        _say(f"lost {why}")
        os._exit(0)
    import rerun as rr
    from rerun.chunk import RrdReader

    from hil.records import streams
    streams.streaming()          # no sweeps here: rerun's waits for a viewer without a limit
    rec = None
    done = threading.Event()
    kick = threading.Event()
    calls = files = 0
    wait = a.wait
    try:
        if recording_id is not None:      # None: only finished recordings ("rrd") go through
            rec = rr.RecordingStream(app_id, recording_id=recording_id)
            streams.set_sinks(rec, [rr.GrpcSink(url)], blueprint, app_id)
            threading.Thread(target=_watch, args=(rec, done, kick), daemon=True).start()
        _say("ready")
        while True:
            call = read_frame(inp)
            if call is None:
                break
            name = call[0]
            if name == "end":
                wait = call[1]
                break
            if name == "flush":
                kick.set()               # the watchdog's flush: it starts now (module doc)
            elif name == "rrd":
                _, path, rid, bp = call
                one = rr.RecordingStream(app_id, recording_id=rid)
                streams.set_sinks(one, [rr.GrpcSink(url)], bp, app_id)
                one.send_chunks(RrdReader(str(path)).stream())
                try:
                    one.flush(timeout_sec=STALL_S)
                except Exception:
                    _say(f"lost the viewer did not take {'/'.join(str(path).split(os.sep)[-2:])} (a finished recording) "
                         f"within {STALL_S:g} s (hung, stopped, or a link too slow)")
                    os._exit(0)
                one.disconnect()         # all taken: ends at once
                files += 1
            else:
                getattr(rec, name)(*call[1], **call[2])
                calls += 1
        if rec is not None:
            done.set()
            kick.set()
            try:
                rec.flush(timeout_sec=wait)
            except Exception:
                _say(f"lost still sending after {wait:g} s at the end of the run")
                os._exit(0)
            # and the stream ended, as rerun ends it, before os._exit: a viewer of a
            # real-time run under the test suite lacked the run's last chunks, the relay
            # having said "done" (the flush's return is not the socket's last byte: a
            # guess, not shown). Bounded here (rerun's disconnect waits for a hung viewer
            # without a limit), and by the run's kill after its wait.
            ender = threading.Thread(target=rec.disconnect, daemon=True)
            ender.start()
            ender.join(wait)
    except Exception as e:
        _lost(e)
    _say(f"done {calls} {files}")
    os._exit(0)                  # never rerun's exit, which waits for the viewer without a limit


if __name__ == "__main__":
    main()
