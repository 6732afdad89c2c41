"""The documents agree with the command line: every `hil VERB --option` that README.md and
docs/*.md show (in code blocks and inline code) is an option of that verb's parser, so the
documents cannot drift from the CLI again (issue 22: README put `--shadow` on `hil check`)."""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil.cli import build_parser
from hil.commands import COMMANDS

REPO = Path(__file__).resolve().parent.parent
DOCS = sorted([REPO / "README.md", *(REPO / "docs").glob("*.md"), *(REPO / "docs").glob("*/*.md")])

_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
_INLINE = re.compile(r"`([^`\n]+)`")
_CALL = re.compile(r"(?:^|[\s($])hil\s+([a-z_]+)\b")
_END = re.compile(r"&&|\|\||[|;#]|\)")
"""Where a command ends inside a snippet: a shell operator, a comment or a closing bracket."""


def _snippets(text: str) -> Iterator[str]:
    """Each line of every fenced code block, and every inline code span outside them."""
    for block in _FENCE.findall(text):
        yield from block.splitlines()
    yield from _INLINE.findall(_FENCE.sub("", text))


def doc_calls(text: str) -> Iterator[tuple[str, list[str]]]:
    """``(verb, options)`` of each `hil VERB ...` in ``text``'s code (``verb`` as written:
    it may name no verb)."""
    for snippet in _snippets(text):
        for m in _CALL.finditer(snippet):
            verb = m.group(1)
            rest = _END.split(snippet[m.end() :], maxsplit=1)[0]
            rest = re.split(r"\bhil\s+[a-z_]+\b", rest, maxsplit=1)[0]  # the next call's own
            options = [w.split("=", 1)[0] for w in rest.split() if re.match(r"--[a-z]", w)]
            yield verb, options


def _options(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and of its sub-commands (`hil keys init --host`)."""
    out = set(parser._option_string_actions)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _options(sub)
    return out


def verb_options(verb: str) -> set[str]:
    sub = next(a for a in build_parser([verb])._actions if a.dest == "command")
    assert isinstance(sub, argparse._SubParsersAction)
    return _options(sub.choices[verb])


def test_the_extractor_sees_calls_in_blocks_and_inline_code() -> None:
    text = (
        "Run `hil check NAME --recording F` or:\n\n```\n"
        "hil run nominal --record run.mcap && hil report run.mcap --out rep/   # --bogus\n"
        "hil echo fix --run OUT --count=3\n```\n"
    )
    assert list(doc_calls(text)) == [
        ("run", ["--record"]),
        ("report", ["--out"]),
        ("echo", ["--run", "--count"]),
        ("check", ["--recording"]),
    ]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_documented_option_exists(doc: Path) -> None:
    known: dict[str, set[str]] = {}
    wrong = []
    for verb, options in doc_calls(doc.read_text(encoding="utf-8")):
        if verb not in COMMANDS:
            wrong.append(f"hil {verb} (no such verb)")
            continue
        have = known.setdefault(verb, verb_options(verb))
        wrong += [f"hil {verb} {o}" for o in options if o not in have]
    assert not wrong, f"{doc.name} shows options the CLI does not have: {sorted(set(wrong))}"
