"""A campaign watched while it runs (``hil campaign run --connect/--serve``).

A recording of the campaign itself goes to the viewer (hil.records.live's stream: the
campaign never waits for it): cases done and failed, each run case's tracking RMSE per
step and controller, its detection delays and the missed breakdowns and false alarms per
observer (cumulative), a table per step that fills in as cases finish, and one log line
per case. With ``cases``, each finished case's own recording follows it to the same
viewer, from its run.rrd, as a recording of its own (the viewer lists it by the case id),
with the run's layout rebuilt from its metrics (``case_blueprint``), on a thread of its own that drops what it cannot send in time. Decision: not by default,
because rerun's viewer makes each recording that arrives the one it shows (seen in the
web viewer: the campaign's own view gave way to every new case); the campaign's tables
name each case's folder, and ``hil view CAMPAIGN --web`` serves them all.

Timelines: ``case`` (the order cases finished in) and ``elapsed`` (campaign wall time).
"""
from __future__ import annotations

import queue
import sys
import threading
import time
import uuid


#: the campaign recording's application (a viewer keeps one blueprint per application:
#: the runs' own is "piezo-hil")
APP_ID = "piezo-hil-campaign"


def blueprint(steps: list[str]):
    import rerun.blueprint as rrb
    tables = [rrb.TextDocumentView(origin=f"/tables/{s}", name=f"step {s}") for s in steps]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/progress", name="Cases finished (done, failed, verdict FAIL)"),
                rrb.TimeSeriesView(origin="/rmse", name="Tracking RMSE per case (µm)"),
                rrb.TimeSeriesView(origin="/delay", name="Detection delay per breakdown (ms)"),
                rrb.TimeSeriesView(origin="/diagnosis", name="Missed breakdowns and false alarms (cumulative)"),
            ),
            rrb.Vertical(rrb.Tabs(*tables) if len(tables) > 1 else tables[0],
                         rrb.TextLogView(origin="/cases", name="Cases"), row_shares=[3, 1]),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="case", play_state="following", expanded=False),
        collapse_panels=True)


CONTROLLER_COLORS = {"pid": (31, 119, 180), "mpc": (214, 39, 40), "fffb": (44, 160, 44), "open-loop": (127, 127, 127)}
OBSERVER_COLORS = {"fdesmo": (148, 103, 189), "smo": (255, 127, 14), "scheduled": (23, 190, 207),
                   "none": (127, 127, 127)}


def case_blueprint(m: dict):
    """A forwarded case's blueprint, rebuilt from its metrics.json: the run's own layout
    (hil.records.recording.blueprint) with its y ranges from the reference's peak and the
    temperature, as the run set them. Decision: without the run's zoom views of short fast
    segments (their times are not in the metrics; the run's own file has them, and rerun's
    SDK cannot send a file's blueprint store as a blueprint). None for a case that is not a
    run (the viewer's own layout)."""
    from hil.records.recording import blueprint
    from hil.run.describe import view_ranges
    run = m.get("run") or {}
    if not run:
        return None
    closed = run.get("controller") != "open-loop"
    peak = (m.get("tracking") or {}).get("reference_peak_um") if closed else None
    temp = run.get("temperature_c")
    ranges = view_ranges(peak if peak else 8.0, temp if temp is not None else 23.0)
    return blueprint(closed, closed and run.get("observer") not in (None, "none"), ranges,
                     run.get("clock") == "realtime", None)


def _lighter(c, k=0.55):
    return tuple(int(x + (255 - x) * k) for x in c)


def _f(v, scale=1.0, spec="{:.3f}"):
    return "-" if v is None else spec.format(v * scale)


class CampaignLive:
    """The campaign's live recording (see module doc); ``case(res)`` with each result."""

    def __init__(self, url: str, camp, total: int, say=None, cases: bool = False):
        import rerun as rr
        from hil.records.live import LiveStream
        self.rr, self.url, self.total = rr, url, total
        self.say = say or (lambda s: print(f"campaign: {s}", file=sys.stderr, flush=True))
        steps = [name for name, _k, _c in camp.steps]
        self.stream = LiveStream(url, run_id=uuid.uuid4().hex, blueprint=blueprint(steps), say=self.say,
                                 app_id=APP_ID)
        self.stream.put(("send_recording_name", (f"campaign {camp.name}",), {}))
        self.t0 = time.monotonic()
        self.n = self.failed = 0
        self.rows: dict[str, list] = {s: [] for s in steps}
        self.styled: set[str] = set()
        self._style("progress/done", rr.SeriesLines(names=["done"], colors=[(44, 160, 44)], widths=[2.0]))
        self._style("progress/failed", rr.SeriesLines(names=["failed"], colors=[(214, 39, 40)], widths=[2.0]))
        self._style("progress/verdict_failed", rr.SeriesLines(names=["verdict FAIL"], colors=[(255, 127, 14)],
                                                              widths=[2.0]))
        self.verdict_failed = 0
        self.counts: dict[str, dict] = {}
        self.forward: queue.Queue = queue.Queue(64)
        self.forward_lost: str | None = None if cases else "not asked for"
        self.forwarded = self.forward_dropped = 0
        self._forward_wait_s = 10.0
        self._t = threading.Thread(target=self._forward, name="hil-live-cases", daemon=True)
        self._t.start()
        self._put("flush")           # the name and styles now: the live stream sends at each flush

    def _put(self, name, *args, **kw):
        self.stream.put((name, args, kw))

    def _style(self, path: str, style) -> None:
        """A series' name, colour and kind, once, when it first appears (entities per
        step, controller and observer: known only as the cases come)."""
        if path not in self.styled:
            self.styled.add(path)
            self._put("log", path, style, static=True)

    def case(self, res: dict) -> None:
        rr = self.rr
        self.n += 1
        self.failed += res["status"] != "completed"
        self._put("set_time", "case", sequence=self.n)
        self._put("set_time", "elapsed", duration=time.monotonic() - self.t0)
        self._put("log", "progress/done", rr.Scalars(self.n))
        self._put("log", "progress/failed", rr.Scalars(self.failed))
        m = res.get("metrics") or {}
        self.verdict_failed += res["status"] == "completed" and not (m.get("verdict") or {}).get("passed", True)
        self._put("log", "progress/verdict_failed", rr.Scalars(self.verdict_failed))
        p = res.get("params") or {}
        row = [res["id"], res["status"]]
        if res["kind"] in ("run", "montecarlo") and m.get("tracking") is not None:
            obs = p.get("observer", "fdesmo")
            rmse = (m.get("tracking") or {}).get("rmse_um")
            ctrl = p.get("controller", "mpc")
            ocol = OBSERVER_COLORS.get(obs, (127, 127, 127))
            if rmse is not None:
                path = f"rmse/{res['step']}/{ctrl}"
                self._style(path, rr.SeriesPoints(names=[f"{res['step']}: {ctrl}"], markers=["circle"],
                                                  marker_sizes=[3.0], colors=[CONTROLLER_COLORS.get(ctrl, ocol)]))
                self._put("log", path, rr.Scalars(rmse))
            delays = [f["detection_delay_s"] for f in m.get("faults") or [] if f.get("detection_delay_s") is not None]
            if delays:
                self._style(f"delay/{obs}", rr.SeriesPoints(names=[obs], markers=["cross"], marker_sizes=[4.0],
                                                            colors=[ocol]))
            for d in delays:
                self._put("log", f"delay/{obs}", rr.Scalars(1e3 * d))
            c = self.counts.setdefault(obs, {"missed": 0, "false_alarms": 0})
            dg = m.get("diagnosis") or {}
            c["missed"] += dg.get("missed") or 0
            c["false_alarms"] += dg.get("false_alarms") or 0
            self._style(f"diagnosis/{obs}/missed", rr.SeriesLines(names=[f"{obs}: missed"], colors=[ocol],
                                                                  widths=[2.5]))
            self._style(f"diagnosis/{obs}/false_alarms", rr.SeriesLines(names=[f"{obs}: false alarms"],
                                                                        colors=[_lighter(ocol)], widths=[1.5]))
            self._put("log", f"diagnosis/{obs}/missed", rr.Scalars(c["missed"]))
            self._put("log", f"diagnosis/{obs}/false_alarms", rr.Scalars(c["false_alarms"]))
            row += [_f(rmse), ", ".join(f"{1e3 * d:.1f}" for d in delays) or "-", str(dg.get("missed", "-")),
                    str(dg.get("false_alarms", "-"))]
        else:
            row += ["-", "-", "-", "-"]
        rows = self.rows.setdefault(res["step"], [])
        rows.append(row)
        head = "| case | status | RMSE µm | delays ms | missed | false alarms |\n|---|---|---|---|---|---|\n"
        text = f"**{len(rows)} case(s) finished in step {res['step']}**\n\n" + head + "".join(
            "| " + " | ".join(r) + " |\n" for r in reversed(rows))
        self._put("log", f"tables/{res['step']}", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
        level = "INFO" if res["status"] == "completed" else "ERROR"
        self._put("log", "cases", rr.TextLog(f"[{self.n}/{self.total}] {res['id']} {res['status']}"
                                             + (f": {res['error']}" if res.get("error") else ""), level=level))
        self._put("flush")
        rrd = (m.get("records") or {}).get("rrd")
        if rrd and res.get("dir") and self.forward_lost is None:
            from pathlib import Path
            path = Path(res["dir"]) / rrd
            if path.is_file():
                try:
                    self.forward.put_nowait((path, (m.get("run") or {}).get("run_id") or uuid.uuid4().hex,
                                             case_blueprint(m)))
                except queue.Full:
                    self.forward_dropped += 1

    def _forward(self) -> None:
        """Each finished case's recording, sent to the viewer as a recording of its own,
        by a relay process (hil.records.relay: no gRPC client in the campaign's process)."""
        from hil.records.live import Relay
        relay = None
        while True:
            item = self.forward.get()
            if item is None:
                break
            path, run_id, bp = item
            if self.forward_lost is not None:
                continue
            try:
                if relay is None:
                    relay = Relay(self.url, app_id="piezo-hil", recording_id=None, blueprint=None)   # runs' app
                relay.send(("rrd", str(path), run_id, bp))
                self.forwarded += 1
            except Exception as e:           # the viewer gone: the cases stay on disk, the campaign goes on
                self.forward_lost = f"{type(e).__name__}: {e}"
        if relay is not None:
            last = relay.end(self._forward_wait_s)
            if last.startswith("done "):
                self.forwarded = int(last.split()[2])
            elif self.forward_lost is None:
                self.forward_lost = last[5:] if last.startswith("lost ") else "the relay did not finish in time"
        if self.forward_lost is not None and self.forward_lost != "not asked for":
            self.say(f"live view: the case recordings no longer go to {self.url} ({self.forward_lost})")

    def close(self, wait_s: float = 10.0) -> dict:
        self._forward_wait_s = wait_s
        try:
            self.forward.put(None, timeout=wait_s)
        except queue.Full:
            pass
        self._t.join(wait_s)
        out = self.stream.close()
        if self.forward_dropped:
            self.say(f"live view: {self.forward_dropped} case recording(s) not sent (the viewer fell behind); they "
                     f"are in the campaign's folder")
        return {**out, "cases_forwarded": self.forwarded, "cases_dropped": self.forward_dropped,
                "cases_lost": self.forward_lost}
