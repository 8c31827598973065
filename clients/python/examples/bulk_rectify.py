#!/usr/bin/env python3
"""Rectifies every capture given on a flyscan server and downloads each one's results into
DIR/<capture folder name>/, printing one line per capture; exits 1 if any failed or was
cancelled (2 for bad arguments).

    python bulk_rectify.py --server http://127.0.0.1:8080 --token $TOKEN --out results \\
        flights/north flights/east.zip

Safe to interrupt and run again with the same arguments: uploads resume where they stopped,
jobs already created are not created again, finished downloads are kept (the resume state
lives in DIR/.flyscan-state unless --state says otherwise).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from flyscan_client import BulkProgress, Client, FlyscanError, RectifyParams


def main(argv: "list[str] | None" = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default=os.environ.get("FLYSCAN_SERVER"), help="base URL")
    parser.add_argument("--token", default=os.environ.get("FLYSCAN_TOKEN"), help="API token (uploader)")
    parser.add_argument("--out", required=True, type=Path, help="folder for the results")
    parser.add_argument("--concurrency", type=int, default=2, help="captures in progress at once")
    parser.add_argument("--state", type=Path, help="resume state folder (default OUT/.flyscan-state)")
    parser.add_argument("--baselines", action="store_true", help="also save the baselines' trajectories")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("captures", nargs="+", type=Path, help="capture folders or .zip/.tar archives")
    args = parser.parse_args(argv)
    if not args.server or not args.token:
        parser.error("--server and --token are required (or FLYSCAN_SERVER / FLYSCAN_TOKEN)")
    missing = [str(c) for c in args.captures if not c.exists()]
    if missing:
        parser.error(f"no such capture: {', '.join(missing)}")

    shown: "dict[Path, tuple]" = {}

    def progress(event: BulkProgress) -> None:
        """A line on stderr when a capture's phase, job state or stage changes, or a
        transfer passes a quarter."""
        if args.quiet or event.phase == "done":
            return
        if event.phase == "job" and event.job is not None:
            step = (event.phase, str(event.job.state), event.job.stage)
            detail = " ".join(filter(None, [str(event.job.state), event.job.stage, f"{event.done:.0%}"]))
        else:
            fraction = event.done / event.total if event.total else 1.0
            step = (event.phase, int(fraction * 4))
            detail = f"{fraction:.0%} of {event.total / 1e6:.1f} MB"
        if shown.get(event.path) != step:
            shown[event.path] = step
            print(f"  {event.path.name}: {event.phase} {detail}", file=sys.stderr, flush=True)

    try:
        with Client(args.server, args.token) as client:
            results = client.submit_many(
                args.captures,
                kind="rectify",
                params=RectifyParams(baselines=True) if args.baselines else None,
                concurrency=args.concurrency,
                state=args.state or args.out / ".flyscan-state",
                download_to=args.out,
                on_progress=progress,
            )
    except FlyscanError as error:
        print(f"bulk_rectify: {error}", file=sys.stderr)
        return 1
    for result in results:
        print(result.summary(), flush=True)
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
