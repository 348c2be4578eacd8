"""Regenerate every leaderboard record (the same as ``fblin-gym leaderboard --rerun``).

Usage::

    python -m baselines.run_all [--quick] [--only SUBSTRING] [--results DIR] [--list]

The entries are ``leaderboards/entries.json`` (data, not code: documented in
:mod:`fblin_gym.benchmark.entries`); every entry is evaluated with the thesis protocol
(``--quick``: the quick one) through :func:`fblin_gym.benchmark.entries.run_entries`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fblin_gym.benchmark.entries import load_entries, run_entries, skip_reason

__all__ = ["ENTRIES_FILE", "REPO", "RESULTS_DIR", "main"]

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "leaderboards" / "results"
ENTRIES_FILE = REPO / "leaderboards" / "entries.json"


def main(argv: list[str] | None = None) -> int:
    """Command line of ``python -m baselines.run_all``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="quick protocol (…__quick.json)")
    p.add_argument("--only", metavar="SUBSTRING",
                   help="only entries whose env id, agent or label contains SUBSTRING")
    p.add_argument("--results", default=str(RESULTS_DIR), help="records folder")
    p.add_argument("--entries", default=str(ENTRIES_FILE), help="entries file")
    p.add_argument("--seed", type=int, default=0, help="protocol base seed")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--list", action="store_true", help="list the entries and exit")
    args = p.parse_args(argv)
    try:
        entries = load_entries(args.entries)
        if args.list:
            for e in entries:
                print(f"{e.env_id:28s} {e.label:32s} {skip_reason(e, REPO) or 'ready'}")
            return 0
        run_entries(entries, args.results, quick=args.quick, only=args.only, seed=args.seed,
                    progress=args.progress, root=REPO,
                    command=["python", "-m", "baselines.run_all", *(argv or sys.argv[1:])])
    except ValueError as e:
        print(f"run_all: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
