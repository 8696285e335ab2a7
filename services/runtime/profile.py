"""One deployment file: `--profile FILE` (TOML, or JSON5) holds what the flags hold; a flag given on
the command line overrides it.

Keys are the options' names, with `_` or `-` (`n_objects`, `train-schedule`, `services`), at the top
level or in tables, which only group them (`[trainer]`, `[recorder]`: the section names are not read).
Values are written as on the command line, or as the file format's own numbers, booleans and lists
(a list of services is `services = ["nlu", "grounding"]`). A key no command takes is refused, with the
file and the closest option names. A command uses the keys it takes and ignores the others, so one
file serves `opal up`, `opal chat`, `opal web` and the experiments alike.
"""
from __future__ import annotations

import argparse
import difflib
import tomllib
from pathlib import Path

import json5


class ProfileError(ValueError):
    """A profile that cannot be read or names an unknown option; the message names the file."""


def read_profile(path: str | Path) -> dict[str, object]:
    """The file's settings, flattened: option name (with `_`) -> value."""
    path = Path(path).expanduser()
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"--profile {path}: cannot read it: {exc}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json5.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        kind = "TOML" if path.suffix == ".toml" else "JSON5"
        raise ProfileError(f"--profile {path}: not {kind}: {exc}") from None
    if not isinstance(data, dict):
        raise ProfileError(f"--profile {path}: expected a table of settings, got {type(data).__name__}")
    values: dict[str, object] = {}
    for key, value in data.items():
        for name, item in (value.items() if isinstance(value, dict) else [(key, value)]):
            if isinstance(item, dict):
                raise ProfileError(f"--profile {path}: {key}.{name}: tables group settings one level deep only")
            values[str(name).replace("-", "_")] = item
    return values


def parsers_of(parser: argparse.ArgumentParser):
    """This parser and every subcommand's, depth first."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                yield from parsers_of(child)


def command_parser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The (sub)parser that argv's command words lead to, e.g. `experiment oal-policy`'s."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for i, word in enumerate(argv):
                if word in action.choices:
                    return command_parser(action.choices[word], argv[i + 1:])
    return parser


def option_value(action: argparse.Action, value: object) -> object:
    """A file value as argparse takes a default: a string, which it converts and checks like a flag's
    (`type=` applies to string defaults); a list as the option's several values (`nargs`), or joined
    by commas (`services = ["nlu", "grounding"]`); booleans as they are."""
    if isinstance(value, bool):
        return value
    if isinstance(value, list):
        if action.nargs not in (None, "?"):
            return [action.type(str(v)) if action.type else v for v in value]
        return ",".join(str(v) for v in value)
    return str(value)


def apply_profile(parser: argparse.ArgumentParser, argv: list[str], path: str) -> None:
    """Make the file's settings the defaults of the command argv names: its flags still win."""
    values = read_profile(path)
    known = {a.dest for p in parsers_of(parser) for a in p._actions if a.dest not in ("help", "profile")}
    for name in values:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ProfileError(f"--profile {path}: no option {name!r}{hint}")
    target = command_parser(parser, argv)
    actions = {a.dest: a for a in target._actions}
    target.set_defaults(**{name: option_value(actions[name], value) for name, value in values.items()
                           if name in actions})


def profile_in(argv: list[str]) -> str | None:
    """The FILE of `--profile FILE` or `--profile=FILE` in argv, if any."""
    for i, word in enumerate(argv):
        if word == "--profile" and i + 1 < len(argv):
            return argv[i + 1]
        if word.startswith("--profile="):
            return word.split("=", 1)[1]
    return None


def add_profile_option(parser: argparse.ArgumentParser) -> None:
    """`--profile FILE` on every command (it is read before the command line is parsed)."""
    for each in parsers_of(parser):
        if not any(isinstance(a, argparse._SubParsersAction) for a in each._actions):
            each.add_argument("--profile", metavar="FILE", default=None,
                              help="a deployment file (TOML or JSON5) of these options; flags override it")
