"""What the command line refuses, accepts and survives (issue 21, item 6): options after
`hil fault`'s operation, port and seed ranges, an empty --out or --group entry, and a
`hil run` started with SIGINT ignored that Ctrl-C still stops."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.cli import build_parser, main
from hil.commands.common import SEED_MAX
from tests.bringup_util import REPO, hil_cmd


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `hil ARGV` in process; it must stop with status 2; its stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


# -- hil fault: options before or after the operation --------------------------------------------


def test_fault_options_are_taken_after_the_operation_too() -> None:
    p = build_parser(["fault"])
    a = p.parse_args(["fault", "list", "--run", "X", "--timeout", "3", "--identity", "harness",
                      "--json"])  # fmt: skip
    assert (a.fault_op, a.run, a.timeout, a.identity, a.json) == ("list", Path("X"), 3.0,
                                                                   "harness", True)  # fmt: skip
    # Given before the operation, a value is kept (the operation's own default would not
    # replace it) ...
    b = p.parse_args(["fault", "--run", "X", "--timeout", "4", "list"])
    assert (b.run, b.timeout, b.identity, b.json) == (Path("X"), 4.0, None, False)
    # ... and the operation's own arguments still work beside them.
    c = p.parse_args(["fault", "--keys", "k", "set", "fix", "drop_p=0.1", "--add", "--run", "Y"])
    assert (c.keys, c.run, c.topic, c.fields, c.add) == (Path("k"), Path("Y"), "fix",
                                                          ["drop_p=0.1"], True)  # fmt: skip
    d = p.parse_args(["fault", "clear", "--connect", "tcp/127.0.0.1:7447"])
    assert d.connect == "tcp/127.0.0.1:7447" and d.topic is None and d.run is None


def test_fault_list_with_run_after_it_reaches_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["fault", "list", "--run", str(tmp_path / "X")]) == 2
    err = capsys.readouterr().err
    assert "run.json does not exist" in err and "unrecognized" not in err


def test_an_option_of_another_sub_command_gets_no_self_suggestion(
    capsys: pytest.CaptureFixture[str],
) -> None:
    err = _refused(["keys", "init", "d", "--keys", "x"], capsys)  # --keys belongs to `add`
    assert "did you mean --keys for --keys" not in err
    assert "--keys is an option of another part of this command" in err


# -- ports, folders, groups, seeds ---------------------------------------------------------------


@pytest.mark.parametrize("port", ["99999", "65536", "-1", "eighty"])
def test_view_port_out_of_range_is_refused_clearly(
    port: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(["run", "nominal", "--view", port], capsys)
    assert "argument --view" in err and "too large to fit" not in err
    assert "1..65535, or 0 for a free port" in err or "is not a port number" in err
    err = _refused(["view", "--run", "X", "--port", port], capsys)
    assert "argument --port" in err


def test_view_port_zero_and_the_default_are_accepted() -> None:
    p = build_parser(["run"])
    assert p.parse_args(["run", "nominal", "--view", "0"]).view == 0
    assert p.parse_args(["run", "nominal", "--view"]).view == 8765
    assert p.parse_args(["run", "nominal", "--view", "65535"]).view == 65535


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "nominal", "--out", ""],
        ["run", "nominal", "--out", "  "],
        ["run", "nominal", "--record", ""],
        ["compare", "nominal", "--out", ""],
        ["sweep", "nominal", "--set", "seed=1", "--out", ""],
        ["report", "x.mcap", "--out", ""],
        ["replay", "x.mcap", "--replace", "plant", "--out", ""],
        ["bench", "--out", ""],
    ],
)
def test_an_empty_out_is_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(argv, capsys)
    assert "must not be empty" in err and "current folder" in err


def test_out_dot_still_means_the_current_folder() -> None:
    assert build_parser(["run"]).parse_args(["run", "nominal", "--out", "."]).out == Path(".")


@pytest.mark.parametrize("group", [",", "plant,", ",plant,controller", "plant,,controller"])
def test_a_group_with_an_empty_name_is_refused(
    group: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "nominal", "--group", group]) == 2
    err = capsys.readouterr().err
    assert "--group" in err and "empty service name" in err and "ship" in err


def test_a_group_with_an_unknown_name_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "nominal", "--group", "plant,plnat"]) == 2
    assert "unknown service plnat" in capsys.readouterr().err


@pytest.mark.parametrize("external", [",", "acquisition,", ""])
def test_an_external_list_with_an_empty_name_is_refused(
    external: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "nominal", "--external", external]) == 2
    assert "empty service name" in capsys.readouterr().err


@pytest.mark.parametrize("seed", [str(SEED_MAX + 1), "99999999999999999999", "-1", "1.5"])
def test_a_seed_beyond_the_wire_is_refused(seed: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(["run", "nominal", "--seed", seed], capsys)
    assert "argument --seed" in err
    assert f"0..{SEED_MAX}" in err or "is not an integer" in err
    err = _refused(["compare", "nominal", "--seed", seed], capsys)
    assert "argument --seed" in err


def test_the_largest_seed_is_accepted_and_fits_the_protocol() -> None:
    from hil.harness.scenario import apply_cli, load_scenario
    from shared.protocol import TransferInfo, decode

    assert SEED_MAX == 2**64 - 1
    args = build_parser(["run"]).parse_args(["run", "nominal", "--seed", str(SEED_MAX)])
    assert apply_cli(load_scenario("nominal"), None, None, args.seed, None).seed == SEED_MAX
    # The run's seed travels in the offload's transfer manifest (u64): the limit is real.
    msg = TransferInfo(seq=0, t_s=0.0, seed=SEED_MAX)
    assert decode(msg.encode(), TransferInfo).seed == SEED_MAX
    with pytest.raises(struct.error):
        TransferInfo(seq=0, t_s=0.0, seed=SEED_MAX + 1).encode()


def test_sweep_refuses_seeds_that_run_past_the_largest(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["sweep", "nominal", "--set", "seed=1", "--seed0", str(SEED_MAX), "--seeds", "2"]
    assert main(argv) == 2
    assert "beyond the largest seed" in capsys.readouterr().err


# -- Ctrl-C reaches a run started with SIGINT ignored --------------------------------------------


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # what `cmd &` does in a non-interactive sh


def test_sigint_ignored_at_start_is_what_python_inherits() -> None:
    """The setting of the test below: the child starts with SIGINT ignored, as under `&`."""
    out = subprocess.run(
        [sys.executable, "-c", "import signal as s; print(s.getsignal(s.SIGINT) is s.SIG_IGN)"],
        preexec_fn=_ignore_sigint, capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    assert out.strip() == "True"


@pytest.mark.multiproc
def test_a_run_started_with_sigint_ignored_still_stops_on_sigint(
    tmp_path: Path, no_orphans: None
) -> None:
    out, log = tmp_path / "run", tmp_path / "run.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            hil_cmd("run", "nominal", "--duration", "600", "--out", str(out)),
            cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=_ignore_sigint,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        # Up: every service started and the run's folder has their logs.
        while time.monotonic() < deadline and proc.poll() is None:
            if "started" in log.read_text(errors="replace") and (out / "run.json").exists():
                break
            time.sleep(0.1)
        assert proc.poll() is None, log.read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 130, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert "interrupted; every service has been stopped" in text and "Traceback" not in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and "interrupted" in metrics["reason"]
    info = json.loads((out / "run.json").read_text())
    assert info["finished"] is True and info["complete"] is False
