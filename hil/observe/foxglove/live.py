"""Live view: a run's decoded channels served over the Foxglove WebSocket protocol.

:class:`LiveView` starts foxglove-sdk's WebSocket server (subprotocol ``foxglove.sdk.v1``,
127.0.0.1 unless told otherwise, read-only: no client publishing, parameters or services),
advertises every channel of its builder at once (one vehicle's:
:data:`hil.observe.foxglove.channels.CHANNELS`), then joins
the run over Zenoh (as ``hil record`` does), converts each message with :class:`ViewBuilder` on
its own thread and logs it to the server (log time = start wall clock + simulated time). The same
channels are in every ``--record`` recording; ``docs/viewing.md`` describes them and the layout.

The run's messages are taken in only while some client is subscribed to some channel: with no
view open, the session follows the services' liveliness alone, and the run's messages cost the
launcher's process nothing (a 20 s lockstep run with ``--view`` and no client took 1.1-2.2x
the wall time of one without, docs/performance.md).

A fleet (``fleet``: its vehicle ids; ``vehicle`` is then the shared id) is viewed whole:
every vehicle's keys and the ship's (``PREFIX/**``), converted by a
:class:`~hil.observe.foxglove.fleet.FleetViewBuilder`, whose channels are advertised.

Used by ``hil run --view [PORT]`` (:func:`viewing_run`) and ``hil view --run OUT | --connect L``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import foxglove
import zenoh

from hil.harness.options import RunError, RunOptions
from hil.observe.foxglove.channels import ChannelClock, ViewChannel, ViewMessage
from hil.observe.foxglove.convert import View, ViewBuilder, view_of
from hil.observe.foxglove.fleet import view_builder_for
from shared.bus import BusConfig, zenoh_config
from shared.names import member_id
from shared.protocol import alive_key

DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""

_ALIVE = "\x00alive"
_GONE = "\x00gone"


class LiveView:
    """A Foxglove WebSocket server showing one run (see the module docstring).

    Parameters
    ----------
    host, port : str, int
        Where the server listens (port 0: a free one; read :attr:`port` after :meth:`serve`).
    view : View, optional
        The converter (default: the paper's geometry, no planned faults; a fleet's from
        :func:`~hil.observe.foxglove.fleet.view_builder_for`).
    prefix, vehicle : str
        Key prefix of the run (a fleet's: ``vehicle`` is its shared id).
    fleet : sequence of str, optional
        A fleet run's vehicle ids: everything under ``prefix/**`` is viewed. Empty: one
        vehicle.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        view: View | None = None,
        prefix: str = "hil",
        vehicle: str = "auv1",
        fleet: Sequence[str] = (),
    ) -> None:
        self.host = host
        self.requested_port = port
        self.view: View = view or ViewBuilder()
        self.prefix = prefix
        self.vehicle = vehicle
        self.fleet = tuple(fleet)
        self.ctx = foxglove.Context()
        self.server: Any = None
        self.channels: dict[str, Any] = {}
        self.epoch_ns = time.time_ns()
        self._clock: ChannelClock | None = None
        self.logged = 0
        self.error: BaseException | None = None
        self._q: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self._thread: threading.Thread | None = None
        self.closing = False
        # (client id, channel id) of every subscription; the run's data subscription exists
        # while this is not empty (see the module docstring).
        self._viewers: set[tuple[int, int]] = set()
        self._data_sub: Any = None
        self._demand = threading.Lock()
        self.attached = 0
        """How many times the run's data subscription was declared (a client came)."""

    @property
    def port(self) -> int:
        return int(self.server.port) if self.server is not None else 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def serve(self) -> None:
        """Start the WebSocket server and advertise every view channel."""
        self.server = foxglove.start_server(
            name=f"auv-hil {self.prefix}/{self.vehicle}",
            host=self.host,
            port=self.requested_port,
            context=self.ctx,
            server_listener=_Demand(self),
        )
        for ch in self.view.channels:
            self.channels[ch.topic] = _fox_channel(ch, self.ctx)

    def join(self, connect: Sequence[str]) -> None:
        """Subscribe to the run at ``connect`` and start converting (returns at once)."""
        cfg = BusConfig(
            prefix=self.prefix, vehicle=self.vehicle, mode="peer", connect=tuple(connect)
        )
        session = zenoh.open(zenoh_config(cfg))
        put = self._q.put

        def on_alive(sample: zenoh.Sample) -> None:
            name = self._member_of(str(sample.key_expr))
            put((_ALIVE if sample.kind == zenoh.SampleKind.PUT else _GONE, name.encode()))

        self._thread = threading.Thread(target=self._loop, name="live-view", daemon=True)
        self._thread.start()
        chunk = "*" if self.fleet else self.vehicle  # a fleet: every vehicle's tokens
        self._subs.append(
            session.liveliness().declare_subscriber(
                alive_key(self.prefix, chunk, "*"), on_alive, history=True
            )
        )
        with self._demand:
            self._session = session
            self._follow_demand()

    def _member_of(self, token_key: str) -> str:
        """The member a token's key names: the service, or a fleet's ``plant@auv2``."""
        chunks = token_key.split("/")
        if not self.fleet or len(chunks) < 4:
            return chunks[-1]
        return member_id(chunks[-1], chunks[1], self.vehicle)

    def viewer(self, client_id: int, channel_id: int, subscribed: bool) -> None:
        """A client subscribed to a channel, or unsubscribed (the server's listener)."""
        with self._demand:
            if subscribed:
                self._viewers.add((client_id, channel_id))
            else:
                self._viewers.discard((client_id, channel_id))
            self._follow_demand()

    def _follow_demand(self) -> None:
        """Declare the run's data subscription while someone views, undeclare it otherwise
        (caller holds the demand lock)."""
        if self._viewers and self._data_sub is None and self._session is not None:
            put = self._q.put

            def on_sample(sample: zenoh.Sample) -> None:
                put((str(sample.key_expr), sample.payload.to_bytes()))

            key = f"{self.prefix}/**" if self.fleet else f"{self.prefix}/{self.vehicle}/**"
            self._data_sub = self._session.declare_subscriber(key, on_sample)
            self.attached += 1
        elif not self._viewers and self._data_sub is not None:
            self._data_sub.undeclare()
            self._data_sub = None

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, payload = item
            try:
                if key in (_ALIVE, _GONE):
                    msgs = self.view.on_service(payload.decode(), key == _ALIVE, self.closing)
                else:
                    msgs = view_of(self.view, key, payload)
                self.publish(msgs)
            except Exception as exc:  # a view problem never stops the run; close() reports it
                self.error = exc

    def publish(self, msgs: Sequence[ViewMessage]) -> None:
        """Log view messages to the server's channels."""
        if self._clock is None or self._clock.epoch_ns != self.epoch_ns:
            self._clock = ChannelClock(self.epoch_ns)  # each channel's log time never goes back
        for vm in msgs:
            self.channels[vm.channel.topic].log(vm.data, log_time=self._clock.log_ns(vm))
            self.logged += 1

    def close(self) -> None:
        """Stop receiving, publish what is queued, stop the server."""
        with self._demand:
            self._viewers.clear()
            self._follow_demand()
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=10.0)
            self._thread = None
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.server is not None:
            self.server.stop()
            self.server = None


class _Demand(foxglove.ServerListener):
    """Tells the view when clients subscribe to channels and unsubscribe (a client that goes
    away is unsubscribed by the server)."""

    def __init__(self, live: LiveView) -> None:
        self.live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.live.viewer(int(client.id), int(channel.id), True)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.live.viewer(int(client.id), int(channel.id), False)


def _fox_channel(ch: ViewChannel, ctx: foxglove.Context) -> Any:
    schema = foxglove.Schema(name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data)
    return foxglove.Channel(
        ch.topic, schema=schema, message_encoding=ch.message_encoding, context=ctx
    )


def builder_for_run_dir(run_dir: Path | None) -> View:
    """A converter with the run's scenario (``OUT/scenario.json``) when there is one (a
    fleet's: every vehicle's, :func:`~hil.observe.foxglove.fleet.view_builder_for`)."""
    from hil.harness.scenario import Scenario
    from shared.config import ConfigError, from_mapping

    path = None if run_dir is None else run_dir / "scenario.json"
    if path is None or not path.exists():
        return ViewBuilder()
    try:
        sc = from_mapping(Scenario, json.loads(path.read_text(encoding="utf-8")), where=str(path))
    except (ConfigError, ValueError):
        return ViewBuilder()  # an older or foreign run folder: the paper's geometry
    return view_builder_for(sc)


def fleet_of_run_dir(run_dir: Path | None) -> tuple[str, ...]:
    """A fleet run's vehicle ids from ``OUT/run.json`` (empty: one vehicle, or none known)."""
    path = None if run_dir is None else run_dir / "run.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8")) if path is not None else {}
    except (OSError, ValueError):
        return ()
    vehicles = info.get("vehicles") if isinstance(info, dict) else None
    return tuple(str(v) for v in vehicles) if isinstance(vehicles, list) else ()


@contextlib.contextmanager
def viewing_run(
    port: int | None,
    opts: RunOptions,
    view: View,
    host: str = "127.0.0.1",
) -> Iterator[RunOptions]:
    """``opts`` extended to serve the run live (unchanged when ``port`` is None).

    The server starts at once (``OUT/view.json`` says where, so a client can connect before
    the clock starts) and joins the run's router once every service is alive. A fleet run
    (``opts.fleet``) is served whole, with ``view`` a fleet's builder.
    """
    if port is None:
        yield opts
        return
    live = LiveView(host, port, view, opts.prefix, opts.vehicle, opts.fleet)
    try:
        live.serve()
    except Exception as exc:  # the SDK raises its own error type when the port is taken
        raise RunError(f"--view: cannot listen on {host}:{port}: {exc}") from None
    (opts.out_dir).mkdir(parents=True, exist_ok=True)
    (opts.out_dir / "view.json").write_text(
        json.dumps({"url": live.url, "host": host, "port": live.port}) + "\n", encoding="utf-8"
    )
    print(f"live view on {live.url} (Foxglove: Open connection)", file=sys.stderr, flush=True)

    def on_ready(locator: str) -> None:
        live.join((locator,))
        if opts.on_ready is not None:
            opts.on_ready(locator)

    def before_stop() -> None:
        if opts.before_stop is not None:
            opts.before_stop()
        live.closing = True

    try:
        yield dataclasses.replace(opts, on_ready=on_ready, before_stop=before_stop)
    finally:
        live.close()
