"""A secure run's keys are kept apart from its results (issue 21, item 4).

An ephemeral set lives in a 0700 folder of its own outside ``OUT`` with 0600 keys (whatever
the umask), has no CA key and no clock master's key, and is removed when the run ends, also
when it is cut short. The tools join as their own identities and say so; acting as a service
takes ``--identity``. A certificate that does not go with its key is named as such. Keys are
made at test time; the runs are real `hil run` processes over Zenoh on loopback.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil.harness.options import RunError
from hil.harness.router import Router
from hil.trust.keys import KeysError, init_keys, pair_problem, private_folder
from hil.trust.secure import prepare, service_specs
from shared.bus import BusConfig
from shared.security import SecurityConfig
from tests.bringup_util import REPO, hil_cmd, stop, wait_run_json

P, V = "hil", "auv1"


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def runtime_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private $XDG_RUNTIME_DIR, so that what a run leaves in it can be seen."""
    d = tmp_path / "xdg"
    d.mkdir(mode=0o700)
    os.chmod(d, 0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(d))
    return d


@pytest.fixture
def open_umask() -> Iterator[None]:
    """umask 0: every mode a file or folder gets is the one the code sets."""
    old = os.umask(0)
    try:
        yield
    finally:
        os.umask(old)


# -- the key folders, in process ---------------------------------------------------------------


def test_ephemeral_set_is_private_apart_and_removed(
    tmp_path: Path, runtime_dir: Path, open_umask: None
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    s = prepare(out, service_specs(), P, V)
    try:
        assert s.ephemeral and s.keys_dir.parent == runtime_dir
        assert out not in s.keys_dir.parents
        assert _mode(s.keys_dir) == 0o700
        keys = sorted(s.keys_dir.glob("*.key"))
        assert keys and all(_mode(k) == 0o600 for k in keys)
        names = {k.stem for k in keys}
        assert "ca" not in names and "clock" not in names  # no CA key, no clock master
        assert {"harness", "plant", "controller", "monitor", "pub", "fault"} <= names
        assert all(_mode(c) == 0o644 for c in s.keys_dir.glob("*.pem"))
        assert _mode(s.acl) == 0o644  # the policy, in OUT: readable, not writable by others
        assert not list(out.rglob("*.key"))
    finally:
        s.close()
    assert not s.keys_dir.exists() and not list(runtime_dir.iterdir())
    s.close()  # twice is harmless


def test_a_failed_prepare_leaves_no_key_folder(tmp_path: Path, runtime_dir: Path) -> None:
    with pytest.raises(KeysError, match=r"acl\.json"):
        prepare(tmp_path / "missing" / "out", service_specs(), P, V)  # cannot write acl.json
    assert not list(runtime_dir.iterdir())


def test_runtime_dir_open_to_others_is_not_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(shared))
    d = private_folder()
    try:
        assert d.parent != shared and _mode(d) == 0o700
    finally:
        d.rmdir()


def test_enrolled_set_modes_whatever_the_umask_and_earlier_files(
    tmp_path: Path, open_umask: None
) -> None:
    d = tmp_path / "keys"
    d.mkdir(mode=0o777)
    (d / "plant.key").write_text("old")
    os.chmod(d / "plant.key", 0o666)  # a key file from before, open to everyone
    names = init_keys(d, force=True)
    assert _mode(d) == 0o700
    assert _mode(d / "plant.key") == 0o600 and _mode(d / "ca.key") == 0o600
    assert all(_mode(d / f"{n}.key") == 0o600 for n in names)
    assert "clock" in names  # an enrolled set serves compose's clock master ...
    assert "clock" not in init_keys(tmp_path / "k2", clock_master=False)  # ... unless not


def test_hil_keys_init_no_clock(tmp_path: Path) -> None:
    from hil.cli import main

    d = tmp_path / "k"
    assert main(["keys", "init", str(d), "--no-clock"]) == 0
    assert not (d / "clock.key").exists() and (d / "harness.key").is_file()
    assert (d / "fault.pem").is_file() and (d / "pub.pem").is_file()


def test_mismatched_and_unreadable_keys_are_named(tmp_path: Path) -> None:
    d, other = tmp_path / "k", tmp_path / "other"
    init_keys(d)
    init_keys(other)
    assert pair_problem(d / "plant.pem", d / "plant.key", d / "ca.pem") is None
    mismatch = pair_problem(d / "harness.pem", d / "plant.key", d / "ca.pem")
    assert mismatch is not None and "certificate/key mismatch" in mismatch
    assert "harness.pem" in mismatch and "plant.key" in mismatch
    foreign = pair_problem(other / "plant.pem", other / "plant.key", d / "ca.pem")
    assert foreign is not None and "not signed by the CA" in foreign
    (tmp_path / "bad.key").write_text("not a key\n")
    garbage = pair_problem(d / "plant.pem", tmp_path / "bad.key", None)
    assert garbage is not None and "not a readable PEM private key" in garbage
    gone = pair_problem(d / "plant.pem", tmp_path / "none.key", None)
    assert gone is not None and "cannot read the private key" in gone
    # `hil run --keys` refuses such a folder before anything starts, naming the identity.
    (d / "harness.key").write_bytes((d / "plant.key").read_bytes())
    (tmp_path / "out").mkdir()
    with pytest.raises(KeysError, match=r"'harness'.*certificate/key mismatch"):
        prepare(tmp_path / "out", service_specs(), P, V, keys_dir=d)


def test_tls_listener_with_a_mismatched_key_says_so(tmp_path: Path) -> None:
    """The router's own error, not only zenoh's "Cannot create a new TLS listener"."""
    d = tmp_path / "k"
    init_keys(d)
    sec = SecurityConfig(str(d / "ca.pem"), str(d / "harness.pem"), str(d / "plant.key"))
    cfg = BusConfig(prefix=P, vehicle=V, mode="router", listen=("tls/127.0.0.1:0",), security=sec)
    with pytest.raises(RunError) as exc:
        Router(cfg)
    text = str(exc.value)
    assert "cannot open the run's router on tls/127.0.0.1:0" in text
    assert "certificate/key mismatch" in text and "plant.key" in text


# -- real runs ---------------------------------------------------------------------------------


def _env(runtime_dir: Path) -> dict[str, str]:
    return {**os.environ, "XDG_RUNTIME_DIR": str(runtime_dir), "PYTHONUNBUFFERED": "1"}


def _hil(runtime_dir: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        hil_cmd(*args), cwd=REPO, env=_env(runtime_dir), capture_output=True, text=True,
        timeout=120, check=False,
    )  # fmt: skip


@pytest.mark.multiproc
def test_secure_run_leaves_no_key_under_out(
    tmp_path: Path, runtime_dir: Path, no_orphans: None
) -> None:
    out = tmp_path / "run"
    res = _hil(runtime_dir, "run", "nominal", "--secure", "--duration", "2", "--quiet",
               "--out", str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "metrics.json").read_text())["secure"] is True
    info = json.loads((out / "run.json").read_text())
    keys = Path(info["keys"])
    assert info["ephemeral_keys"] is True and keys.parent == runtime_dir
    assert not list(out.rglob("*.key")) and not (out / "keys").exists()
    assert not keys.exists() and not list(runtime_dir.iterdir())  # removed with the run


def _wait_own_services_alive(log: Path, launcher: subprocess.Popen[bytes]) -> None:
    """Until the launcher waits only for the external device: every spawned service holds
    its liveliness token (the progress line names no service "to start")."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and launcher.poll() is None:
        lines = log.read_text(errors="replace").splitlines()
        if any(ln.startswith("still waiting for external") and "to start" not in ln
               for ln in lines):  # fmt: skip
            return
        time.sleep(0.1)
    raise AssertionError(log.read_text(errors="replace"))


@pytest.mark.multiproc
def test_tools_join_as_their_own_identity_and_a_cut_short_run_removes_its_keys(
    tmp_path: Path, runtime_dir: Path, no_orphans: None
) -> None:
    """A secure run that waits for an external device (so it stays up): its key folder is
    private; `hil pub` and `hil fault` join as `pub` and `fault` and say so (fault's changes
    are answered, pub's puts are announced as dropped); `--identity plant` is said to act as
    the plant; SIGINT ends the run and its keys go with it."""
    out, log = tmp_path / "run", tmp_path / "run.log"
    with open(log, "wb") as f:
        launcher = subprocess.Popen(
            hil_cmd("run", "nominal", "--secure", "--external", "acquisition", "--clock",
                    "lockstep", "--out", str(out)),
            cwd=REPO, env=_env(runtime_dir), stdout=f, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        wait_run_json(out, launcher)
        _wait_own_services_alive(log, launcher)
        keys = Path(json.loads((out / "run.json").read_text())["keys"])
        assert keys.parent == runtime_dir and _mode(keys) == 0o700
        assert all(_mode(k) == 0o600 for k in keys.glob("*.key"))
        assert not (keys / "ca.key").exists() and not (keys / "clock.key").exists()

        for _ in range(10):  # a service declares its fault control soon after its token
            fault = _hil(runtime_dir, "fault", "list", "--run", str(out), "--timeout", "5")
            if "controller" in fault.stdout:
                break
        assert fault.returncode == 0, fault.stderr
        assert "joining the secure run as 'fault' (this tool's own identity" in fault.stderr
        assert "controller" in fault.stdout  # the services answered the fault identity

        pub = _hil(runtime_dir, "pub", "thrust", "tau_surge_n=1", "--run", str(out))
        assert pub.returncode == 0, pub.stderr
        assert "joining the secure run as 'pub' (this tool's own identity" in pub.stderr
        assert "drops puts on hil/auv1/ctrl/thrust from 'pub'" in pub.stderr
        assert "--identity controller" in pub.stderr

        plant = _hil(runtime_dir, "fault", "--run", str(out), "list", "--identity", "plant")
        assert "joining the secure run as 'plant' (chosen with --identity" in plant.stderr
        assert plant.returncode == 1 and "not 'plant'" in plant.stderr  # no right to control
        assert not list(out.rglob("*.key"))
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(timeout=120) == 130, log.read_text()
    finally:
        stop(launcher)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and "interrupted" in metrics["reason"]
    assert not keys.exists() and not list(runtime_dir.iterdir())
    assert not list(out.rglob("*.key"))


def test_tools_print_nothing_about_identity_without_secure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.commands.common import say_identity

    assert say_identity("echo", None, None, "echo") is None
    assert capsys.readouterr().err == ""
    sec = SecurityConfig("ca.pem", "k/controller.pem", "k/controller.key")
    assert say_identity("pub", sec, "controller", "pub") == "controller"
    err = capsys.readouterr().err
    assert "as 'controller' (chosen with --identity" in err and "k/controller.pem" in err


def test_hil_run_help_still_names_where_ephemeral_keys_go() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--help"], cwd=REPO, capture_output=True,
        text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    assert "outside --out" in " ".join(out.split())
