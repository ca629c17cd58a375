"""``hil campaign run FILE --out DIR``: a whole campaign, resumable."""
from __future__ import annotations

import sys


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="run a campaign file (resumable); writes results.jsonl and report.md")
    csub = p.add_subparsers(dest="campaign_command", metavar="ACTION")
    r = csub.add_parser("run", help="run (or resume) a campaign")
    r.add_argument("file", help="campaign TOML file, e.g. campaigns/paper.toml")
    r.add_argument("--out", required=True, help="campaign folder (resume: the same folder)")
    r.add_argument("--jobs", type=int, default=1, help="parallel cases on local processes (default 1)")
    from hil.campaign.executors import EXECUTOR_HELP
    r.add_argument("--executor", default=None, metavar="ADDRESS", help="run the cases on " + EXECUTOR_HELP)
    r.add_argument("--worker-timeout", type=float, default=600.0, metavar="S",
                   help="with --executor: how long to wait for a first Dask worker before giving up (default 600 s)")
    r.add_argument("--retry-failed", action="store_true", help="run failed cases again")
    r.add_argument("--limit", action="append", default=None, metavar="EXPR",
                   help="a limit checked into every run case's verdict (repeatable; as hil run --limit, added to "
                        "the file's limits). A case that fails one: exit 3")
    r.add_argument("--junit", default=None, metavar="FILE",
                   help="write the cases' verdicts as JUnit XML (one test case per case) for CI servers")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    from hil.commands.run import add_live_options
    add_live_options(r, "campaign")
    r.add_argument("--live-cases", action="store_true",
                   help="with --connect/--serve: each finished case's recording to the viewer too (the viewer then "
                        "shows each as it arrives)")
    r.set_defaults(func=main)
    c = csub.add_parser("check", help="validate a campaign file, every case as its run would, and count its cases "
                                      "per step")
    c.add_argument("file")
    c.set_defaults(func=check)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def main(args) -> int:
    from hil.campaign import run_campaign
    if args.jobs < 1:
        print("hil campaign: --jobs: expected >= 1", file=sys.stderr)
        return 2
    if not 0 < args.worker_timeout < 1e7:
        print(f"hil campaign: --worker-timeout: expected seconds > 0, got {args.worker_timeout:g}", file=sys.stderr)
        return 2
    from hil.commands.run import live_url, serve_live
    from hil.errors import ConfigError
    live = live_url(args)
    from hil.records.live import url_problem
    if live is not None and url_problem(live):
        raise ConfigError(url_problem(live))
    served = None
    if args.serve:
        served = serve_live(args, idle=False, who="hil campaign")
        if served is None:
            return 2
        live = served.local_stream_url
    try:
        summary = run_campaign(args.file, args.out, jobs=args.jobs, executor=args.executor, progress=not args.quiet,
                               retry_failed=args.retry_failed, limits=args.limit, live=live,
                               live_cases=args.live_cases, worker_timeout_s=args.worker_timeout)
    finally:
        if served is not None:
            served.stop()
            print(f"hil campaign: live view: the server stopped with the campaign; `hil view {args.out} --web` "
                  f"serves its cases", file=sys.stderr)
    print(f"report: {args.out}/report.md   tables: {args.out}/tables.json   results: {args.out}/results.jsonl")
    if args.junit:
        from pathlib import Path

        from hil.campaign import load
        from hil.campaign.results import Results
        from hil.scoring.junit import campaign_junit
        camp = load(args.file, args.limit)
        done = Results(Path(args.out) / "results.jsonl").done
        try:
            campaign_junit(args.junit, camp.name, [done[c.id] for c in camp.cases if c.id in done])
        except OSError as e:
            print(f"hil campaign: error: --junit {args.junit}: {e.strerror or e}", file=sys.stderr)
            return 1
    failed = summary.get("failed_cases") or []
    if failed:
        print(f"hil campaign: {len(failed)} of {summary['cases']} case(s) failed (e.g. {failed[0]}); see "
              f"{args.out}/results.jsonl; --retry-failed runs them again", file=sys.stderr)
        return 1
    verdicts = summary.get("verdict_failed") or []
    if verdicts:
        print(f"hil campaign: {len(verdicts)} of {summary['cases']} case(s) failed their verdict (e.g. "
              f"{verdicts[0]}); see the Verdicts table in {args.out}/report.md", file=sys.stderr)
        return 3
    return 0


def check(args) -> int:
    from hil.campaign import load
    camp = load(args.file)
    print(f"campaign {camp.name}: {len(camp.cases)} cases")
    for name, kind, cases in camp.steps:
        print(f"  {name} ({kind}): {len(cases)} cases")
    return 0
