"""The ``hil`` command line: lazy verbs, nearest-match hints, no heavy import before a verb runs."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from hil.cli import build_parser, main
from hil.commands import COMMANDS

HEAVY = ("numpy", "zenoh", "scipy", "matplotlib", "osqp", "cryptography", "yaml")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"{code}\nimport sys; print(' '.join(sys.modules))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return {m.split(".")[0] for m in out}


@pytest.mark.parametrize("verb", [None, *COMMANDS])
def test_help_imports_nothing_heavy(verb: str | None) -> None:
    argv = [] if verb is None else [verb]
    loaded = _modules_after(f"from hil.cli import build_parser; build_parser({argv!r})")
    assert not loaded & set(HEAVY), f"`hil {verb or ''} --help` imports {loaded & set(HEAVY)}"


def test_every_verb_module_registers_its_own_parser() -> None:
    for verb, help_text in COMMANDS.items():
        parser = build_parser([verb])
        sub = next(a for a in parser._actions if a.dest == "command")
        verb_parser = sub.choices[verb]
        mod = importlib.import_module(f"hil.commands.{verb}")
        assert verb_parser.get_default("func") is mod.run, verb
        assert verb_parser.description, f"hil {verb} --help has no description"
        assert sub._choices_actions[list(COMMANDS).index(verb)].help == help_text


def test_misspelled_verb_names_the_nearest(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["runn"])
    assert exc.value.code == 2
    assert "did you mean 'run'" in capsys.readouterr().err


def test_misspelled_flag_names_the_nearest(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", "nominal", "--controler", "pd"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: hil run" in err
    assert "did you mean --controller for --controler" in err


def test_misspelled_choice_names_the_nearest(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["check", "acquistion"])
    assert "did you mean 'acquisition'" in capsys.readouterr().err


def test_unrelated_flag_gets_no_false_hint(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "nominal", "--bogus"])
    err = capsys.readouterr().err
    assert "unrecognized arguments: --bogus" in err
    assert "did you mean" not in err


def test_no_verb_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    out = capsys.readouterr().out
    for verb in COMMANDS:
        assert verb in out


def test_option_types_of_the_verbs_import_nothing_heavy() -> None:
    """The port, seed and folder checks (hil/commands/common.py) run at parse time: parsing
    a full `hil run` command line loads none of the run's machinery."""
    loaded = _modules_after(
        "from hil.cli import build_parser; build_parser(['run']).parse_args("
        "['run', 'nominal', '--view', '0', '--seed', '7', '--out', 'x', '--group', 'all'])"
    )
    assert not loaded & set(HEAVY), loaded & set(HEAVY)
