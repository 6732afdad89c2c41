"""Hostile or broken configuration files and command-line values: a clear error naming the
file or the option, no traceback, and no hang (issue 12). Scenario validation reports every
error of a file (issue 15)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.harness.scenario import load_scenario
from shared.config import ConfigError, load_yaml
from shared.safe_yaml import MAX_BYTES

REPO = Path(__file__).resolve().parent.parent


def alias_bomb() -> str:
    """485 bytes (the issue's had 494) whose aliases expand to 9^9 (387 million) strings."""
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        refs = ",".join([f"*a{i - 1}"] * 9)
        lines.append(f"  a{i}: &a{i} [{refs}]")
    body = "\n".join("  " + line if i == 0 else line for i, line in enumerate(lines))
    return f"name: bomb\ndescription:\n{body}\n  all: *a8\n"


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def refused(path: Path, match: str) -> ConfigError:
    with pytest.raises(ConfigError, match=match) as exc:
        load_scenario(str(path))
    assert str(path) in str(exc.value)
    return exc.value


def test_alias_bomb_is_refused_at_once(tmp_path: Path) -> None:
    text = alias_bomb()
    assert 400 < len(text.encode()) < 600
    t0 = time.process_time()
    refused(write(tmp_path, "bomb.yaml", text), "aliases")
    assert time.process_time() - t0 < 2.0  # CPU time, not wall time: it is not expanded


def test_expansion_is_bounded_under_the_alias_limit(tmp_path: Path) -> None:
    lines = ["description:", "  a: &a [x,x,x,x,x,x,x]"]
    for prev, name in zip("abcdefg", "bcdefgh", strict=True):
        lines.append(f"  {name}: &{name} [" + ",".join([f"*{prev}"] * 7) + "]")
    refused(write(tmp_path, "b.yaml", "\n".join(lines) + "\n"), "values once its aliases")


def test_deep_nesting_is_refused(tmp_path: Path) -> None:
    refused(write(tmp_path, "deep.yaml", "a: " + "[" * 100_000 + "]" * 100_000), "deeper")
    refused(write(tmp_path, "deep.json", '{"a": ' + "[" * 100_000 + "]" * 100_000 + "}"), "deeper")


@pytest.mark.parametrize("text", ["1: x\n", "null: x\n", "? [a, b]\n: x\n", "true: 1\n"])
def test_keys_must_be_strings(tmp_path: Path, text: str) -> None:
    refused(write(tmp_path, "k.yaml", text), "is not a string")


def test_too_big_a_file_is_refused_before_it_is_read(tmp_path: Path) -> None:
    refused(write(tmp_path, "big.yaml", "# " + "x" * MAX_BYTES + "\n"), "larger than")


def test_numbers_as_yaml_1_2_reads_them(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "n.yaml",
        "a: 1e6\nb: -2.5E-3\nc: 0x10\nd: 0o17\ne: 1:30\nf: yes\ng: .inf\nh: 007\ni: ~\n",
    )
    d = dict(load_yaml(p))
    assert d["a"] == 1e6 and isinstance(d["a"], float)
    assert d["b"] == -2.5e-3 and d["c"] == 16 and d["d"] == 15 and d["h"] == 7
    assert d["e"] == "1:30" and d["f"] == "yes"  # YAML 1.1 read 90 and True
    assert d["g"] == float("inf") and d["i"] is None
    sc = load_scenario(str(write(tmp_path, "s.yaml", "duration_s: 1e1\n")))
    assert sc.duration_s == 10.0


def test_every_error_of_a_scenario_is_reported(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "many.yaml",
        "duration_s: -1\nseed: -3\nbogus: 1\nship: {bar: 2}\nstall_timeout_s: 0\nclock: fast\n",
    )
    err = refused(p, "errors")
    keys = " ".join(f"{e.key}: {e.reason}" for e in err.errors)
    for part in ("bogus", "ship.bar", "clock", "duration_s", "seed", "stall_timeout_s"):
        assert part in keys, (part, keys)
    assert len(err.errors) >= 6  # duration_s -1 also fails the one-period check
    assert "<root>" not in str(err)


def test_huge_values_are_not_printed_whole(tmp_path: Path) -> None:
    p = write(tmp_path, "v.yaml", "name: [" + ",".join(["x"] * 5000) + "]\n")
    err = refused(p, "must be a string")
    assert len(str(err)) < 400


def hil(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_hil_run_refuses_the_alias_bomb_within_seconds(tmp_path: Path) -> None:
    p = write(tmp_path, "bomb.yaml", alias_bomb())
    proc = hil("run", str(p), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert proc.returncode == 2
    assert str(p) in proc.stderr and "aliases" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was started


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--out", "/proc/x"], "--out /proc/x: cannot write there"),
        (["--listen", "garbage"], "--listen 'garbage': not a locator"),
        (["--listen", "tcp/127.0.0.1:99999"], "port must be"),
        (["--duration", "0.001"], "duration"),
        (["--duration", "-5"], "--duration -5"),
        (["--wait", "-1"], "--wait -1"),
        (["--record", "/proc/x/r.mcap"], "--record /proc/x/r.mcap: cannot write there"),
    ],
)
def test_bad_command_line_values_get_a_message_not_a_traceback(
    tmp_path: Path, args: list[str], match: str
) -> None:
    proc = hil("run", "nominal", *args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert match in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_listen_address_in_use_gets_a_message(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = hil(
            "run", "nominal", "--duration", "1", "--quiet", "--out", str(tmp_path / "o"),
            "--listen", f"tcp/127.0.0.1:{port}", cwd=tmp_path,
        )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "cannot open the run's router" in proc.stderr and "Address already in use" in proc.stderr
    assert "Traceback" not in proc.stderr
