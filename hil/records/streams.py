"""rerun recording streams that end when their run ends.

rerun 0.41 keeps a Python recording stream's two threads (its batcher and its sink's)
after the stream is disconnected and dropped, until ``rr.init`` sweeps such orphans
(rerun issue 2116); and the in-memory stream it builds for a sink's default blueprint
(``save(path, default_blueprint=...)``, ``set_sinks(..., default_blueprint=...)``) is
never swept at all. One process that runs many runs (a campaign's host, a Dask worker)
kept 4 threads a run. Measured (benchmarks/soak_host.py): 300 cases in one process left
1210 threads, 914 MB resident (251 after the first), 15 % of a CPU spent by the idle
process and the reference MPC loop 1.15x a fresh process's; with
this, 600 cases: 6 threads throughout, 264 MB, no idle CPU, 1.04x
(tests/test_bench.py has the regression test).

Here a sink gets its blueprint from a blueprint stream built the way rerun builds it
(``rerun.blueprint.api.create_in_memory_blueprint``), which is ended once the sink has
taken it; ``sweep()``, after a stream is dropped, ends the threads of every dropped one.
These use rerun's bindings beneath its public calls (pinned to rerun 0.41 in
pyproject.toml); where they are missing (another rerun), the public calls are used as
they are, threads and all.

Decision: a process that streams to a viewer does not sweep. rerun's sweep flushes every
dropped stream and waits for it without a timeout: a run's close waited forever once a
live stream whose viewer had stopped reading was among them. Since the live stream went
to a relay process (hil.records.relay), the only such process is the relay, which says
``streaming()`` first; the runs' and the campaigns' processes hold no gRPC client and
sweep as any other.
"""
from __future__ import annotations

from pathlib import Path

APP_ID = "piezo-hil"


def _blueprint_stream(blueprint, app_id: str):
    """A blueprint stream holding ``blueprint`` in memory (rerun's own construction), or
    None where rerun's bindings do not have what that takes."""
    try:
        import rerun_bindings as bindings
        from rerun.recording_stream import RecordingStream
        stream = RecordingStream._from_native(bindings.new_blueprint(application_id=app_id, make_default=False,
                                                                     make_thread_default=False, default_enabled=True))
        stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(stream)
        return stream
    except (ImportError, AttributeError, TypeError):
        return None


def _with_blueprint(blueprint, app_id: str, attach, public) -> None:
    stream = _blueprint_stream(blueprint, app_id) if blueprint is not None else None
    if stream is None:
        public()
        return
    try:
        attach(stream.memory_recording().storage)
    finally:
        stream.disconnect()
        del stream
        sweep()


def save(rec, path: str | Path, blueprint, app_id: str = APP_ID) -> None:
    """``rec.save(path, default_blueprint=blueprint)``, the blueprint's stream ended after."""
    import rerun_bindings as bindings
    _with_blueprint(blueprint, app_id,
                    lambda storage: bindings.save(path=str(path), default_blueprint=storage, recording=rec.to_native()),
                    lambda: rec.save(str(path), default_blueprint=blueprint))


def set_sinks(rec, sinks: list, blueprint, app_id: str = APP_ID) -> None:
    """``rec.set_sinks(*sinks, default_blueprint=blueprint)``, the blueprint's stream ended after."""
    import rerun_bindings as bindings
    _with_blueprint(blueprint, app_id,
                    lambda storage: bindings.set_sinks(list(sinks), default_blueprint=storage,
                                                       recording=rec.to_native()),
                    lambda: rec.set_sinks(*sinks, default_blueprint=blueprint))


_streamed = False


def streaming() -> None:
    """Say that this process streams to a viewer: from now on ``sweep`` does nothing
    (module doc)."""
    global _streamed
    _streamed = True


def sweep() -> None:
    """End the threads of every recording stream of this process that nothing refers to
    any more (what ``rr.init`` does first); nothing once the process has streamed to a
    viewer (module doc)."""
    if _streamed:
        return
    try:
        import rerun_bindings as bindings
        bindings.flush_and_cleanup_orphaned_recordings()
    except (ImportError, AttributeError):
        pass
