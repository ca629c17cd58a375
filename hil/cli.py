"""The ``hil`` command. One module per subcommand under hil/commands, each adding its
own parser; a subcommand whose optional dependency is missing is disabled alone.

Configuration precedence: command-line arguments > environment (HIL_BUS) > defaults.

BLAS threads (decision): every matrix here is small (a 2-3 state model, a 10-step MPC,
least squares of ~10 columns), where a multi-threaded BLAS only spins: with OpenBLAS'
default of one thread per core, identification takes 5x longer on 2 cores than with
one thread (benchmarks/bench_identify.py), and the bench loop gains nothing. The
command therefore asks for one BLAS thread per process, before numpy loads, unless the
user set a count; ``--jobs N`` then gives N busy processes on N cores, not N x cores
threads. Code that imports the packages directly keeps its own setting.

rerun's file sink (decision, issue 25): its own log lines ("Failed to write log stream
to run.rrd: No space left on device") came before the bench's and said less; the command
turns the file sink's and the recording stream's logging off and keeps the rest of
rerun's at warnings (``RUST_LOG=warn,re_log_encoding=off,re_sdk::recording_stream=off``
unless the user set RUST_LOG), and the bench says in one line what was kept and what
was lost (the bench checks its records itself, and a test runs rerun in strict mode).
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding=off,re_sdk::recording_stream=off")

import argparse  # noqa: E402
import importlib  # noqa: E402
import sys  # noqa: E402

from hil.errors import ConfigError, HilError  # noqa: E402

SUBCOMMANDS = ("run", "node", "view", "campaign", "identify", "export", "compare", "salvage")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="piezo-hil: HIL bench for fault-tolerant control of "
                                     "distributed piezoelectric stack actuators")
    from hil import versions
    v = versions()
    parser.add_argument("--version", action="version", version=f"hil {v['hil']} (protocol: DBC {v['dbc']})")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"hil.commands.{name}")
        except ImportError as e:  # a missing optional dependency disables this subcommand only
            p = sub.add_parser(name, help=f"(unavailable: {e})")
            p.set_defaults(func=lambda args, e=e, n=name: _unavailable(n, e))
            continue
        mod.add_parser(sub)
    return parser


def _unrecognized(parser: argparse.ArgumentParser, args, extra: list[str]) -> None:
    """Exit 2 with the subcommand's own usage, naming what it did not recognise and the
    closest options it has (``hil run --controler``: did you mean --controller?)."""
    import difflib
    sub = parser
    if getattr(args, "command", None):
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub = action.choices[args.command]
        for a in sub._actions:         # hil campaign run: the action's own parser
            if isinstance(a, argparse._SubParsersAction) and getattr(args, a.dest, None) in a.choices:
                sub = a.choices[getattr(args, a.dest)]
    options = [o for a in sub._actions for o in a.option_strings]
    hints = []
    for x in extra:
        if x.startswith("-"):
            close = difflib.get_close_matches(x.split("=", 1)[0], options, n=1, cutoff=0.6)
            if close:
                hints.append(f"{x.split('=', 1)[0]}: did you mean {close[0]}?")
    sub.error(f"unrecognized arguments: {' '.join(extra)}" + (f" ({'; '.join(hints)})" if hints else ""))


def _unavailable(name: str, e: Exception) -> int:
    print(f"hil {name}: unavailable here: {e}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        _unrecognized(parser, args, extra)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:      # a usage error: a bad option, file or key (exit 2, as argparse)
        print(f"hil {args.command}: error: {e}", file=sys.stderr)
        return 2
    except HilError as e:
        print(f"hil {args.command}: error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `hil run | head`: the reader went away. The records are already on disk (the
        # summary is printed after they close); leave quietly, as a piped Unix tool does,
        # instead of a traceback, and keep Python's exit-time flush from failing again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:          # the machine refused (disk full, read-only): one line, not a traceback
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(f"hil {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``hil`` command (and ``python -m hil``): ``main()``, then out without the
    interpreter's teardown. Every command has closed its files and stopped its processes
    when it returns; what the teardown still does is free the objects of numba, rerun,
    scipy and the rest, a measurable part of a short command (docs/performance.md,
    "Start-up of hil run"). The output streams and logging are flushed first. A crash (an exception main() does not turn into an exit code) still
    leaves through Python's normal path, with its traceback."""
    rc = main()
    try:
        if "logging" in sys.modules:
            sys.modules["logging"].shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, OSError, ValueError):
        pass
    os._exit(rc)


if __name__ == "__main__":
    entry()
