"""One convention for every command of the project.

Each command is a `main(argv=None) -> int` that declares its arguments once with argparse (a help
string each, numeric types from here so that a range is checked where the flag is parsed) and is
started by `run(main)`. A user's mistake is one line on stderr naming the flag or field and what
is allowed, with exit code 2 (argparse's own convention); a bug still shows its traceback.
`MG_ENV_DEBUG=1` shows the traceback of a user error too.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Callable

# What a user's mistake raises: our own checks raise ValueError naming the field and the allowed range
# (mg_env.envs, mg_env.physics, mg_env.grasp), and a wrong path or a folder we may not write is an OSError.
USER_ERRORS = (ValueError, OSError)


class UsageError(ValueError):
    """A user's mistake found after parsing (a flag that contradicts another, a folder that is not ours)."""


def int_at_least(lo: int) -> Callable[[str], int]:
    """argparse type: an integer >= lo."""
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    parse.__name__ = f"integer >= {lo}"
    return parse


def float_in(lo: float, hi: float = math.inf, *, open_lo: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in [lo, hi] (or (lo, hi] with open_lo)."""
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
        if not math.isfinite(v) or v < lo or v > hi or (open_lo and v == lo):
            left = "(" if open_lo else "["
            raise argparse.ArgumentTypeError(f"must be in {left}{lo:g}, {hi:g}], got {s}")
        return v

    parse.__name__ = "number"
    return parse


positive_float = float_in(0.0, open_lo=True)


def run(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run a command's main: its return code, or 2 with one line for a user error."""
    prog = prog or os.path.basename(sys.argv[0])
    try:
        return int(main(argv) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        if os.environ.get("MG_ENV_DEBUG"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
