"""`hil-sim`: the plant-side loop runner (run, serve, scenarios)."""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil-sim", description="Virtual CAN HIL loop: firmware core + elastic-joint arm plant.")
    sub = ap.add_subparsers(dest="verb", metavar="VERB")
    sub.add_parser("run", help="lockstep, deterministic run of a scenario")
    sub.add_parser("serve", help="wall-clock loop on a bus shared with other processes")
    sub.add_parser("scenarios", help="list the shipped scenarios")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args, _rest = ap.parse_known_args(argv)
    if args.verb is None:
        ap.print_help()
        return 2
    print(f"hil-sim {args.verb}: not implemented yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
