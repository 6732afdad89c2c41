"""Large messages arrive: real processes over real Zenoh on loopback (issue 20, item 1).

Four processes, each configured as in a run (``shared.bus`` picks the Zenoh runtime, the
environment passes on as the launcher's does to its services):

* ``router``: the run's router exactly as the launcher opens it (:class:`hil.harness.router.
  Router`, mode ``router`` on ``tcp/127.0.0.1:0``), taking in ``modem/frames`` on its Zenoh
  thread as the collector does, and publishing the test's commands as the clock publishes ticks;
* ``service``: a service's bus (a peer that connects to the router and listens on a free
  loopback port) that publishes ``modem/frames`` from its message handler on Zenoh's receive
  thread, as every lockstep step does, or from its main thread, as the realtime timers do;
* ``peer``: another service's bus (the ship modem's place), reached directly;
* ``client``: a tool joined as a client of the router, reached through it.

Each burst is followed by a small message that the service publishes when it takes in the
next command: it proves that the service's receive path still works and that the links held.
Every receiver must see each burst whole, byte for byte (SHA-256), in order, exactly once.
A one-thread Zenoh runtime (the tx task on the thread that runs the callbacks) fails here:
the service's puts block 5 s once a callback has put ~64 KB and the link is closed, and the
router drops every message over ~64 KB it forwards (``shared.bus.ZENOH_RUNTIME_DEFAULT``).

``python -m tests.test_large_messages ROLE ...`` runs one of the processes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

pytestmark = pytest.mark.multiproc

ROOT = Path(__file__).resolve().parent.parent
PREFIX, VEHICLE = "hil", "auv1"
COMMAND_SUFFIX = "test/large/command"
MIB = 1 << 20
WAIT_S = 120.0  # liveness only: generous on a loaded 2-core machine, never a latency bound


def payloads(seed: int, sizes: list[int]) -> Iterator[bytes]:
    """The burst ``seed`` of ``sizes``: deterministic, incompressible bytes."""
    for i, n in enumerate(sizes):
        yield np.random.default_rng([seed, i]).bytes(n)


def marker(case: str) -> bytes:
    """The small message published after the burst ``case``, on the next command."""
    return f"small:{case}".encode()


def digest(payload: bytes) -> str:
    return hashlib.sha256(payload).hexdigest()


# -- the processes ----------------------------------------------------------------------------


def _report(who: str) -> Callable[[str, bytes], None]:
    """A handler that prints one JSON line per message (length and SHA-256)."""
    lock = threading.Lock()

    def on_message(tag: str, payload: bytes) -> None:
        line = json.dumps({"who": who, "n": len(payload), "sha": digest(payload)})
        with lock:
            print(line, flush=True)

    return on_message


def _wait_stdin_eof() -> threading.Event:
    """An event set when stdin closes (the test ended, or died: no process outlives it)."""
    eof = threading.Event()

    def watch() -> None:
        for _ in sys.stdin:
            pass
        eof.set()

    threading.Thread(target=watch, daemon=True).start()
    return eof


def role_router() -> None:
    from hil.harness.router import Router
    from shared.bus import BusConfig
    from shared.protocol import TOPICS

    router = Router(
        BusConfig(prefix=PREFIX, vehicle=VEHICLE, mode="router", listen=("tcp/127.0.0.1:0",))
    )
    bus = router.bus
    bus.subscribe_direct(TOPICS["frames"].key(PREFIX, VEHICLE), "frames", _report("router"))
    print(json.dumps({"locator": router.locator}), flush=True)
    for line in sys.stdin:  # each line a command for the service
        bus.put_key(bus.key(COMMAND_SUFFIX), line.strip().encode())
    router.close()


def role_receiver(mode: str, locator: str) -> None:
    from shared.bus import Bus, BusConfig
    from shared.protocol import TOPICS

    peer = mode == "peer"
    cfg = BusConfig(
        prefix=PREFIX,
        vehicle=VEHICLE,
        mode="peer" if peer else "client",
        connect=(locator,),
        listen=("tcp/127.0.0.1:0",) if peer else (),
    )
    bus = Bus(cfg, f"large_{mode}")
    bus.subscribe_direct(TOPICS["frames"].key(PREFIX, VEHICLE), "frames", _report(mode))
    print(json.dumps({"zid": str(bus.session.info.zid())}), flush=True)
    _wait_stdin_eof().wait()
    bus.close()


def role_service(locator: str, peer_zid: str) -> None:
    """A service's bus: bursts on ``modem/frames`` when a command comes in (on Zenoh's receive
    thread, ``subscribe_direct``), from that handler or handed to the main thread."""
    from shared.bus import Bus, BusConfig
    from shared.protocol import TOPICS

    cfg = BusConfig(  # as the spawner's service_bus
        prefix=PREFIX, vehicle=VEHICLE, mode="peer", connect=(locator,), listen=("tcp/127.0.0.1:0",)
    )
    bus = Bus(cfg, "large_service")
    frames = bus.publisher(TOPICS["frames"])
    to_main: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()

    def execute(cmd: dict[str, Any]) -> None:
        if cmd.get("small"):
            frames.put_raw(marker(cmd["case"]))
            return
        for p in payloads(cmd["seed"], cmd["sizes"]):
            frames.put_raw(p)

    def on_command(tag: str, payload: bytes) -> None:
        cmd = json.loads(payload)
        if cmd["where"] == "handler":
            execute(cmd)
        else:  # in the order they came, as the realtime timers publish under the lock
            to_main.put(cmd)

    bus.subscribe_direct(bus.key(COMMAND_SUFFIX), "command", on_command)
    deadline = time.monotonic() + WAIT_S  # linked to the other peer, as wait_mesh waits for
    while peer_zid not in {str(z) for z in bus.session.info.peers_zid()}:
        if time.monotonic() > deadline:
            raise SystemExit(f"no direct link to the peer {peer_zid}")
        time.sleep(0.02)
    print(json.dumps({"ready": True}), flush=True)
    eof = _wait_stdin_eof()
    while not eof.is_set():
        try:
            execute(to_main.get(timeout=0.2))
        except queue.Empty:
            continue
    bus.close()


# -- the test's side --------------------------------------------------------------------------


class Proc:
    """One role's process: its stdout lines as JSON in :attr:`lines`, stderr in a file."""

    def __init__(
        self, name: str, args: list[str], lines: queue.Queue[tuple[str, Any]], log_dir: Path
    ) -> None:
        self.name = name
        self.log = log_dir / f"{name}.stderr"
        with open(self.log, "wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tests.test_large_messages", *args],
                cwd=ROOT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
            )
        threading.Thread(target=self._read, args=(self.proc.stdout, lines), daemon=True).start()

    def _read(self, out: IO[str], lines: queue.Queue[tuple[str, Any]]) -> None:
        for line in out:
            with contextlib.suppress(ValueError):
                lines.put((self.name, json.loads(line)))

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def stderr(self) -> str:
        return self.log.read_text(errors="replace")[-2000:]


RECEIVERS = ("router", "peer", "client")


class Run:
    """The four processes, and what each receiver took in (SHA-256s in order)."""

    def __init__(self, log_dir: Path) -> None:
        self.lines: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.procs: dict[str, Proc] = {}
        self.seen: dict[str, list[str]] = {r: [] for r in RECEIVERS}
        self.said: dict[str, dict[str, Any]] = {}  # each process's other lines
        self._log_dir = log_dir
        self._cases = 0

    def start(self) -> None:
        router = self._spawn("router", ["router"])
        locator = self._expect("router", "locator")
        zids = {}
        for mode in ("peer", "client"):
            self._spawn(mode, ["receiver", mode, locator])
        for mode in ("peer", "client"):
            zids[mode] = self._expect(mode, "zid")
        self._spawn("service", ["service", locator, zids["peer"]])
        self._expect("service", "ready")
        self.router = router
        # Every receiver's subscription is known to the service once one marker reached all
        # (an earlier one lost to discovery cannot come later: one subscription keeps order).
        deadline = time.monotonic() + WAIT_S
        while True:
            case = self.next_case("warmup")
            self.command({"case": case, "where": "handler", "small": True})
            try:
                self.wait_for(marker(case), 1.0)
                return
            except TimeoutError:
                assert time.monotonic() < deadline, "the receivers never heard the service"

    def _spawn(self, name: str, args: list[str]) -> Proc:
        p = self.procs[name] = Proc(name, args, self.lines, self._log_dir)
        return p

    def _take(self, timeout_s: float) -> tuple[str, Any] | None:
        try:
            return self.lines.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _expect(self, name: str, key: str) -> Any:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if key in self.said.get(name, {}):
                return self.said[name][key]
            got = self._take(0.2)
            if got is not None:
                self._note(*got)
            p = self.procs[name]
            assert p.proc.poll() is None, f"{name} exited: {p.stderr()}"
        raise AssertionError(f"{name} did not say {key}: {self.procs[name].stderr()}")

    def _note(self, name: str, line: dict[str, Any]) -> None:
        if "sha" in line:
            self.seen[line["who"]].append(line["sha"])
        else:
            self.said.setdefault(name, {}).update(line)

    def next_case(self, what: str) -> str:
        self._cases += 1
        return f"{what}-{self._cases}"

    def command(self, cmd: dict[str, Any]) -> None:
        self.router.send(json.dumps(cmd))

    def wait_for(self, small: bytes, timeout_s: float) -> None:
        """Until every receiver has taken in ``small`` (TimeoutError after ``timeout_s``)."""
        want = digest(small)
        deadline = time.monotonic() + timeout_s
        while not all(want in s for s in self.seen.values()):
            for name, p in self.procs.items():
                assert p.proc.poll() is None, f"{name} exited: {p.stderr()}"
            if time.monotonic() > deadline:
                missing = [r for r, s in self.seen.items() if want not in s]
                logs = "".join(
                    f"\n--- {n} stderr:\n{self.procs[n].stderr()}" for n in (*missing, "service")
                )
                raise TimeoutError(f"{small!r} did not reach {missing} in {timeout_s:g} s{logs}")
            got = self._take(0.2)
            if got is not None:
                self._note(*got)

    def burst(self, where: str, sizes: list[int], seed: int) -> dict[str, list[str]]:
        """Have the service publish ``sizes`` from ``where``, then the marker on the next
        command (from the same place, so after the burst); what each receiver took in between
        the previous marker and this one."""
        start = {r: len(s) for r, s in self.seen.items()}
        case = self.next_case(f"{where}-{len(sizes)}x{max(sizes)}")
        self.command({"case": case, "where": where, "sizes": sizes, "seed": seed})
        self.command({"case": case, "where": where, "small": True})
        self.wait_for(marker(case), WAIT_S)
        end = digest(marker(case))
        return {r: s[start[r] : s.index(end, start[r])] for r, s in self.seen.items()}

    def stop(self) -> None:
        for p in reversed(self.procs.values()):
            p.stop()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    r = Run(tmp_path_factory.mktemp("large_messages"))
    try:
        r.start()
        yield r
    finally:
        r.stop()
        left = [n for n, p in r.procs.items() if p.proc.poll() is None]
        assert not left, f"processes left alive: {left}"


@pytest.mark.parametrize("where", ["handler", "main"])
@pytest.mark.parametrize("size", [MIB, 2 * MIB], ids=["1MiB", "2MiB"])
def test_single_large_message_arrives_intact(run: Run, where: str, size: int) -> None:
    from shared.bus import MAX_MESSAGE_BYTES

    assert size <= MAX_MESSAGE_BYTES
    seed = 7 + size // MIB + (where == "main")
    want = [digest(p) for p in payloads(seed, [size])]
    got = run.burst(where, [size], seed)
    assert got == {r: want for r in RECEIVERS}


@pytest.mark.parametrize(
    "sizes",
    [[16 << 10] * 256, [MIB] * 4, [MIB] * 16],
    ids=["4MiB-as-256x16KiB", "4MiB-as-4x1MiB", "16MiB-as-16x1MiB"],
)
def test_handler_output_of_megabytes_arrives_and_receiving_goes_on(
    run: Run, sizes: list[int]
) -> None:
    """Many puts inside one message handler (on Zenoh's receive thread): all arrive, in order,
    and the service still takes in the next command (its marker reaches every receiver)."""
    seed = 100 + len(sizes)
    want = [digest(p) for p in payloads(seed, sizes)]
    got = run.burst("handler", sizes, seed)
    for r in RECEIVERS:
        assert len(got[r]) == len(want), (r, len(got[r]))
        assert got[r] == want, r


def main(argv: list[str]) -> None:
    import zenoh

    # Zenoh's own warnings (a link closed on a blocked put, a dropped message) go to the role's
    # stderr file, which a failure quotes.
    zenoh.init_log_from_env_or("warn")
    role, args = argv[0], argv[1:]
    if role == "router":
        role_router()
    elif role == "receiver":
        role_receiver(*args)
    elif role == "service":
        role_service(*args)
    else:
        raise SystemExit(f"unknown role {role}")


if __name__ == "__main__":
    main(sys.argv[1:])
