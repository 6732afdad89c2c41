"""The `hil` command: run, compare and inspect emulations of the AUV tracking system.

Only the verb being run is imported (``hil/commands/<verb>.py``), and it imports the harness
when it runs, so ``hil --help``, ``hil VERB --help`` and argument errors answer without loading
numpy or Zenoh. A misspelled verb or option is answered with the nearest valid one.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import re
import sys
from collections.abc import Iterator, Sequence
from typing import NoReturn

from hil.commands import COMMANDS

DESCRIPTION = (
    "Hardware-in-the-loop emulator of an AUV that tracks a surface ship by acoustic "
    "angle of arrival and keeps it inside the optical link's connectivity cone. "
    "Every piece runs as its own process over Eclipse Zenoh. "
    "`hil VERB --help` explains each verb."
)

_UNRECOGNIZED = re.compile(r"unrecognized arguments: (.*)")
_INVALID_CHOICE = re.compile(r"argument (\S+): invalid choice: '([^']*)'")


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors name the closest valid verb, option or choice."""

    def error(self, message: str) -> NoReturn:
        hint = self._suggest(message)
        super().error(f"{message}{hint}")

    def _suggest(self, message: str) -> str:
        m = _INVALID_CHOICE.search(message)
        if m:
            choices = [str(c) for c in self._choices_of(m.group(1))]
            close = difflib.get_close_matches(m.group(2), choices, n=1, cutoff=0.5)
            return f" (did you mean {close[0]!r}?)" if close else ""
        m = _UNRECOGNIZED.search(message)
        if m:
            options = sorted({o for p in self._all_parsers() for o in p._option_string_actions})
            hints = []
            for word in m.group(1).split():
                if word.startswith("-"):
                    flag = word.split("=", 1)[0]
                    close = difflib.get_close_matches(flag, options, n=1, cutoff=0.75)
                    if close and close[0] == flag:  # right name, wrong place: no "did you mean"
                        return f" ({flag} is an option of another part of this command: see --help)"
                    if close:
                        hints.append(f"{close[0]} for {flag}")
            return f" (did you mean {', '.join(hints)}?)" if hints else ""
        return ""

    def _all_parsers(self) -> Iterator[argparse.ArgumentParser]:
        yield self
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    if isinstance(sub, Parser):
                        yield from sub._all_parsers()

    def _choices_of(self, dest: str) -> list[object]:
        for p in self._all_parsers():
            for action in p._actions:
                names = {action.dest, action.metavar, *action.option_strings}
                if dest in names and action.choices is not None:
                    return list(action.choices)
        return []


def _verb_in(argv: Sequence[str]) -> str | None:
    """The first word that is not an option: the verb, if the user gave one."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The top-level parser, with the full parser of the verb named in ``argv`` (if any).

    Every other verb gets a stub that only carries its one-line help, so that nothing but the
    named verb's module is imported.
    """
    p = Parser(prog="hil", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    wanted = _verb_in(argv)
    for name, help_text in COMMANDS.items():
        if name == wanted:
            importlib.import_module(f"hil.commands.{name}").add_parser(sub)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return p


def _subparser(parser: argparse.ArgumentParser, name: str | None) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:
            sub: argparse.ArgumentParser = action.choices[name]
            return sub
    return None


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(args_in)
    args, extra = parser.parse_known_args(args_in)
    if extra:  # reported by the verb's own parser, so its usage line is the one shown
        verb_parser = _subparser(parser, getattr(args, "command", None)) or parser
        verb_parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
