"""`jointctl`: host CLI for a running HIL loop or a real controller."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="jointctl", description="Host CLI: commands, parameters, status, monitor, replay.")
    ap.add_argument("verb", nargs="?", help="status, enable, disable, move, stop, strategy, ack, reset, param, monitor, send, dump, replay")
    args, _rest = ap.parse_known_args(argv)
    if args.verb is None:
        ap.print_help()
        return 2
    print(f"jointctl {args.verb}: not implemented yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
