"""One convention for every command of the project.

Each command is a `main(argv=None) -> int` that declares its arguments once with `Parser` (argparse
with a help string required for each argument, numeric types from here so that a range is checked
where the flag is parsed) and is started by `raise SystemExit(run(main))`; a command with a console
entry point (pyproject.toml) also has `cli()`, which does the same. A CleanRL-style training script
keeps its `Args` dataclass as the one declaration (`arg` fields, `parser_from_dataclass`).

A user's mistake is one line on stderr naming the flag or field and what is allowed, with exit code
2 (argparse's own convention): a usage error of the parser, a UsageError, an OSError (a missing
file, a folder we may not write), or a ValueError raised by the project's own checks (mg_env, agents,
dataset_tools name the field and the allowed values). `about(flag)` puts the flag's name in front of
such an error.
A bug still shows its traceback: any other exception, and a ValueError raised inside a library we
call (numpy, torch, json ...). `MG_ENV_DEBUG=1` shows the traceback of a user error too.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import sys
import types
import typing
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

# What a user's mistake raises: our own checks raise ValueError naming the field and the allowed range
# (mg_env.envs, mg_env.physics, mg_env.grasp), and a wrong path or a folder we may not write is an OSError.
USER_ERRORS = (ValueError, OSError)
# Packages whose ValueErrors are checks of what the user gave ("__main__": a script run by path).
OWN_PACKAGES = frozenset({"mg_env", "agents", "dataset_tools", "bench", "examples", "__main__"})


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


def float_in(lo: float, hi: float = math.inf, *, open_lo: bool = False,
             open_hi: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in [lo, hi] (open_lo / open_hi leave that end out)."""
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
        if not math.isfinite(v) or v < lo or v > hi or (open_lo and v == lo) or (open_hi and v == hi):
            if hi == math.inf:
                allowed = f"a number {'>' if open_lo else '>='} {lo:g}"
            else:
                allowed = f"in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {s}")
        return v

    parse.__name__ = "number"
    return parse


positive_float = float_in(0.0, open_lo=True)


def prog_name() -> str:
    """How the user started the command, for its messages: `mg-evaluate`, `python -m agents.evaluate`
    or `demo.py`."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return "python -m " + spec.name.removesuffix(".__main__")
    return os.path.basename(sys.argv[0]) or "python"


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written, and a flag's default after its help when it has one to show."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        d = action.default
        if action.required or d is None or d is False or (not isinstance(d, (int, float)) and not d):
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """argparse with the project's rules: a help string for every argument (checked when parsing, so
    a command's test finds a missing one), the docstring as written, and a usage error in one line."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("prog", prog_name())
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):  # noqa: D102 - argparse's own
        bare = ["/".join(a.option_strings) or a.dest for a in self._actions if a.help is None]
        if bare:
            raise TypeError(f"{self.prog}: argument(s) {bare} have no help string")
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def arg(default: Any = dataclasses.MISSING, help: str | None = None, **argparse_kwargs: Any) -> Any:
    """A dataclass field that is also a flag: its default, its help (what it is and why this value),
    and argparse options such as type=int_at_least(1), choices=..., required=True."""
    meta = {"help": help, "argparse": argparse_kwargs}
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: copy.copy(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def parser_from_dataclass(cls: type, **parser_kwargs: Any) -> Parser:
    """A Parser with one flag per field of the dataclass `cls` (field `max_steps` -> `--max-steps`),
    typed by its annotation unless its `arg` says otherwise, so the dataclass stays the one
    declaration of a CleanRL-style script's arguments. `cls(**vars(parser.parse_args(argv)))`."""
    p = Parser(**parser_kwargs)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kw = dict(f.metadata.get("argparse", {}))
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default, kw["required"] = None, True
        hint = hints[f.name]
        if typing.get_origin(hint) in (typing.Union, types.UnionType):  # `int | None`: an int, or left out
            hint = next(t for t in typing.get_args(hint) if t is not type(None))
        if hint is bool:
            kw.setdefault("action", argparse.BooleanOptionalAction if default else "store_true")
        elif typing.get_origin(hint) in (list, tuple):
            kw.setdefault("nargs", "+")
            kw.setdefault("type", typing.get_args(hint)[0])
        else:
            kw.setdefault("type", hint)
        p.add_argument("--" + f.name.replace("_", "-"), default=default, help=f.metadata.get("help"), **kw)
    return p


def _raised_by_us(e: BaseException) -> bool:
    """Whether the innermost frame of e's traceback is the project's own code (one of its checks)."""
    tb = e.__traceback__
    if tb is None:
        return True
    while tb.tb_next is not None:
        tb = tb.tb_next
    return tb.tb_frame.f_globals.get("__name__", "").partition(".")[0] in OWN_PACKAGES


def is_user_error(e: BaseException) -> bool:
    """A user's mistake (printed in one line) rather than a bug (shown with its traceback)."""
    return isinstance(e, (OSError, UsageError)) or (isinstance(e, ValueError) and _raised_by_us(e))


def message(e: BaseException) -> str:
    """The first line of a user error, an OSError as `PATH: what went wrong`."""
    if isinstance(e, OSError) and e.strerror:
        where = e.filename if e.filename is not None else ""
        return f"{where}: {e.strerror.lower()}" if where else e.strerror.lower()
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


@contextmanager
def about(flag: str) -> Iterator[None]:
    """Name `flag` in a user error raised inside: `with about("--dataset"): ds = load_dataset(a.dataset)`
    turns "X has no manifest.json" into "--dataset: X has no manifest.json" (a UsageError)."""
    try:
        yield
    except USER_ERRORS as e:
        if not is_user_error(e):
            raise
        raise UsageError(f"{flag}: {message(e)}") from e


def make_folder(path: str | Path, flag: str = "--out") -> Path:
    """Create the output folder `path` before the work starts: a path that cannot be one (a file, a
    read-only place, /proc/x) is a one-line error naming `flag` now rather than a failure at the end."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a folder")
    with about(flag):
        path.mkdir(parents=True, exist_ok=True)
    return path


def run(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run a command's main: its return code, or 2 with one line on stderr for a user error."""
    prog = prog or prog_name()
    try:
        return int(main(argv) or 0)
    except SystemExit as e:  # argparse: --help (0) or a usage error it has printed in one line (2)
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
            return 1
        return e.code or 0
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        if os.environ.get("MG_ENV_DEBUG") or not is_user_error(e):
            raise
        print(f"{prog}: error: {message(e)}", file=sys.stderr)
        return 2


def machine() -> str:
    """The machine as results name it: CPU model and core count (e.g. "AMD EPYC, 2 cores")."""
    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    import platform

    return f"{model or platform.processor() or platform.machine()}, {os.cpu_count()} cores"
