"""The ``rollover`` command line: one module per subcommand (CLI.md).

Exit codes: 0 success, 2 bad usage or bad input (one line on stderr naming the
file, key or frame at fault), 1 internal failure. ``--json`` prints exactly one
JSON object on stdout; logs go to stderr. ``--config FILE.toml`` supplies any
option of the subcommand (keys spelled as the long option, with - or _);
command-line values win.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service import __version__
from service.config import load_toml
from service.errors import ConfigError, RolloverError
from service.jsonsafe import json_safe

from . import (
    analyze_cmd,
    bench_cmd,
    demo_cmd,
    eval_cmd,
    params_cmd,
    run_cmd,
    scenarios_cmd,
    sim_cmd,
)

COMMANDS = {
    "demo": demo_cmd,
    "run": run_cmd,
    "params": params_cmd,
    "scenarios": scenarios_cmd,
    "sim": sim_cmd,
    "eval": eval_cmd,
    "bench": bench_cmd,
    "analyze": analyze_cmd,
}

log = logging.getLogger("rollover")


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (not the whole usage) on a bad option."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The top-level parser and each subcommand's parser."""
    parser = _Parser(prog="rollover", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"rollover {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="debug log output")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    subs = {}
    for name, module in COMMANDS.items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        p.add_argument("--config", type=Path, help="TOML file with option values")
        module.add_arguments(p)
        subs[name] = p
    return parser, subs


def _config_value(action: argparse.Action, key: str, value: Any, path: Path) -> Any:
    """A TOML value checked as the command line checks it: the option's own type and
    choices on its string form; switches take only TOML booleans. ConfigError names
    the file and the key."""
    where = f"{path}: option '{key}'"
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if isinstance(value, bool | list | dict):
        raise ConfigError(f"{where} must be a number or a string, got {value!r}")
    if action.type in (None, str, Path) and not isinstance(value, str):
        raise ConfigError(f"{where} must be a string (a name or a path), got {value!r}")
    text = str(value)
    converted: Any = text
    if action.type is not None:
        try:
            converted = action.type(text)  # type: ignore[operator]
        except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if action.choices is not None and converted not in action.choices:
        known = ", ".join(map(str, action.choices))
        raise ConfigError(f"{where} must be one of {known}, got {value!r}")
    return converted


def _apply_config(p: argparse.ArgumentParser, path: Path) -> None:
    """Set the defaults of ``p`` from a TOML file (read by the vehicle file's rules:
    :func:`service.config.load_toml`); unknown keys and bad values are errors
    (ConfigError naming the file and the key)."""
    data = load_toml(path, "config file")
    actions = {a.dest: a for a in p._actions}
    values = {}
    for key, value in data.items():
        dest = key.replace("-", "_")
        if dest not in actions or dest in ("help", "config"):
            raise ConfigError(f"{path}: unknown option '{key}' for 'rollover {p.prog.split()[-1]}'")
        values[dest] = _config_value(actions[dest], key, value, path)
    p.set_defaults(**values)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rollover`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subs = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        if args.config is not None:
            _apply_config(subs[args.command], args.config)
            args = parser.parse_args(argv)
        result = COMMANDS[args.command].run(args)
    except RolloverError as exc:
        sys.stderr.write(f"rollover {args.command}: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception:
        log.exception("internal failure")
        return 1
    if getattr(args, "json", False) and result is not None:
        sys.stdout.write(json.dumps(json_safe(result), allow_nan=False) + "\n")
    return 0
