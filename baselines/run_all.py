"""Re-evaluate every leaderboard entry (the records of ``fblin-gym leaderboard --rerun``).

Usage::

    python -m baselines.run_all [--quick] [--only SUBSTRING] [--results DIR | --update]
                                [--list] [--ray [--address ADDR] [--max-parallel N]]

The records go to ``runs/leaderboard/results/`` (``--results DIR`` elsewhere); ``--update``
writes them into ``leaderboards/results/``, replacing the committed records.

The entries are ``leaderboards/entries.json`` (data, not code: documented in
:mod:`fblin_gym.benchmark.entries`); every entry is evaluated with the thesis protocol
(``--quick``: the quick one) through :func:`fblin_gym.benchmark.entries.run_entries`:
one after another by default, or as Ray tasks with ``--ray`` (``pip install -e ".[scale]"``;
``--address`` joins a running cluster, ``--max-parallel`` caps the entries in flight).
"""

from __future__ import annotations

import sys
from pathlib import Path

from fblin_gym.benchmark.entries import load_entries, run_entries, skip_reason

from .cli import ArgumentParser, check_address, one_line

__all__ = ["ENTRIES_FILE", "REPO", "RERUN_DIR", "RESULTS_DIR", "main"]

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "leaderboards" / "results"
RERUN_DIR = REPO / "runs" / "leaderboard" / "results"
ENTRIES_FILE = REPO / "leaderboards" / "entries.json"


def main(argv: list[str] | None = None) -> int:
    """Command line of ``python -m baselines.run_all``."""
    p = ArgumentParser(prog="python -m baselines.run_all", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="quick protocol (…__quick.json)")
    p.add_argument("--only", metavar="SUBSTRING",
                   help="only entries whose env id, agent or label contains SUBSTRING")
    p.add_argument("--results", help=f"records folder (default: {RERUN_DIR.relative_to(REPO)})")
    p.add_argument("--update", action="store_true",
                   help=f"write into {RESULTS_DIR.relative_to(REPO)}, replacing the committed "
                        "records")
    p.add_argument("--entries", default=str(ENTRIES_FILE), help="entries file")
    p.add_argument("--seed", type=int, default=0, help="protocol base seed")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--list", action="store_true", help="list the entries and exit")
    p.add_argument("--ray", action="store_true",
                   help="run the entries as Ray tasks (local Ray with all cores, or --address)")
    p.add_argument("--address", metavar="ADDR",
                   help="with --ray: join this Ray cluster ('auto' or HOST:PORT)")
    p.add_argument("--max-parallel", type=int, metavar="N",
                   help="with --ray: at most N entries at once")
    args = p.parse_args(argv)
    if (args.address or args.max_parallel is not None) and not args.ray:
        p.error("--address and --max-parallel need --ray")
    if args.update and args.results:
        p.error("--update writes into the committed records' folder; it takes no --results")
    results = RESULTS_DIR if args.update else Path(args.results or RERUN_DIR)
    try:
        check_address(args.address)
        entries = load_entries(args.entries)
        if args.list:
            for e in entries:
                print(f"{e.env_id:28s} {e.label:32s} {skip_reason(e, REPO) or 'ready'}")
            return 0
        if args.ray:
            from fblin_gym.benchmark.executor import RAY_INSTALL_HINT, ray_available

            if not ray_available():
                raise ValueError(f"--ray needs Ray: {RAY_INSTALL_HINT}")
        run_entries(entries, results, quick=args.quick, only=args.only, seed=args.seed,
                    progress=args.progress, root=REPO,
                    command=["python", "-m", "baselines.run_all", *(argv or sys.argv[1:])],
                    parallel=args.ray, address=args.address, max_parallel=args.max_parallel)
    except (ValueError, TypeError, FileNotFoundError) as e:  # (bad input, before any work)
        print(f"run_all: error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
