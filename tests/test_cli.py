"""The ``hil`` command line: lazy verbs, nearest-match hints, no heavy import before a verb runs."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import build_parser, main
from hil.commands import COMMANDS

HEAVY = (
    "numpy", "zenoh", "scipy", "matplotlib", "osqp", "cryptography", "yaml", "rclpy", "rosbags",
)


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


NUMERICS = ("scipy", "osqp", "filterpy", "matplotlib")
"""The numerics stack: no verb that only moves or shows messages may load it."""

DECODES_ARRAYS = {"echo", "pub", "monitor"}
"""Verbs that decode messages with array fields (AcqBuffer samples, tracks): numpy is theirs."""

ZENOH_VIA_BUS = {"router", "fault", "keys"}
"""Verbs whose numpy comes only with the protocol's topic table: shared.bus and shared.security
import shared.protocol, whose message classes are numpy arrays (nothing of it is decoded by the
verb); hil fault's impairment table (shared.faults) is numpy's too. None loads scipy."""


def _modules_of_call(argv: list[str], tmp: str) -> tuple[set[str], str]:
    """Top-level modules loaded by `hil ARGV` run to its end (output discarded), and its
    ``-X importtime`` report (what a user would run to see the same)."""
    code = (
        "import contextlib, io, sys\n"
        "from hil.cli import main\n"
        "out, err = io.StringIO(), io.StringIO()\n"
        "with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):\n"
        "    try:\n"
        f"        main({argv!r})\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(' '.join(sys.modules))\n"
    )
    res = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", code],
        capture_output=True, text=True, check=True, cwd=tmp,
    )  # fmt: skip
    return {m.split(".")[0] for m in res.stdout.split()}, res.stderr


@pytest.mark.parametrize(
    ("verb", "argv"),
    [
        ("echo", ["echo", "fix", "--recording", "{tmp}/r.mcap"]),
        ("pub", ["pub", "thrust", "--connect", "tcp/127.0.0.1:9"]),
        ("monitor", ["monitor", "--connect", "tcp/127.0.0.1:9", "--once", "0.1"]),
        ("router", ["router", "--listen", "tcp/lab-pc.invalid:0"]),  # refused, never bound
        ("scenarios", ["scenarios"]),
        ("keys", ["keys", "policy"]),
        ("fault", ["fault", "--connect", "tcp/127.0.0.1:9", "list"]),
    ],
)  # fmt: skip
def test_verbs_that_do_not_compute_load_no_numerics(
    verb: str, argv: list[str], tmp_path: Path
) -> None:
    if verb == "echo":
        from hil.observe.mcap import write_messages
        from shared.protocol import TOPICS, Fix

        key = TOPICS["fix"].key("hil", "auv1")
        write_messages(tmp_path / "r.mcap", [(key, Fix(seq=1, t_s=0.05).encode(), 9)], {})
    argv = [a.format(tmp=tmp_path) for a in argv]
    loaded, importtime = _modules_of_call(argv, str(tmp_path))
    assert "import time:" in importtime
    assert not loaded & set(NUMERICS), f"hil {verb}: {sorted(loaded & set(NUMERICS))}"
    if verb not in DECODES_ARRAYS | ZENOH_VIA_BUS:
        assert "numpy" not in loaded, f"hil {verb} loads numpy"
    # --help of the same verbs, under -X importtime as the issue asks: nothing heavy at all
    loaded_help, _ = _modules_of_call([verb, "--help"], str(tmp_path))
    assert not loaded_help & set(HEAVY), f"hil {verb} --help: {loaded_help & set(HEAVY)}"
