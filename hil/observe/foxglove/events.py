"""The ``/events`` channel (``foxglove.Log``): the scenario's planned faults when their time
comes, services going away and coming back, watchdog trips, link up/down, cone entry/exit,
fixes becoming (in)valid, and payloads that do not decode."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from foxglove.messages import Log, LogLevel

from hil.observe.foxglove.channels import CH_EVENTS, ViewMessage
from hil.observe.foxglove.scene import stamp

if TYPE_CHECKING:
    from hil.harness.scenario import Scenario


@dataclass(frozen=True)
class PlannedEvent:
    """A scenario fault announced on ``/events`` when the run reaches ``t_s``."""

    t_s: float
    level: str
    name: str
    text: str


def planned_events(sc: Scenario) -> list[PlannedEvent]:
    """The scenario's faults as timed events: kills, blackout windows, impairment windows."""
    out: list[PlannedEvent] = []
    for name, sf in sc.faults.services.items():
        for t in sf.kill_at_s:
            how = (
                f"restart after {sf.restart_delay_s:g} s"
                if sf.restart == "on-failure"
                else "no restart"
            )
            out.append(PlannedEvent(t, "WARNING", name, f"planned kill of {name} ({how})"))
    for topic, imps in sc.faults.rules_by_topic().items():
        for imp in imps:
            for t0, t1 in imp.blackouts:
                out.append(PlannedEvent(t0, "WARNING", topic, f"blackout of {topic} begins"))
                out.append(PlannedEvent(t1, "INFO", topic, f"blackout of {topic} ends"))
            what = _impairment_text(imp)
            if what:
                until = "" if imp.t_to_s is None else f" until {imp.t_to_s:g} s"
                out.append(PlannedEvent(imp.t_from_s, "INFO", topic, f"{topic}: {what}{until}"))
    return sorted(out, key=lambda e: e.t_s)


def _impairment_text(imp: Any) -> str:
    parts = []
    if imp.latency_ms or imp.jitter_ms:
        parts.append(f"latency {imp.latency_ms:g} ms +- {imp.jitter_ms:g} ms")
    for name in ("drop_p", "duplicate_p", "reorder_p", "corrupt_p"):
        v = getattr(imp, name)
        if v:
            parts.append(f"{name} {v:g}")
    if imp.burst is not None:
        parts.append("burst losses")
    return ", ".join(parts)


_LEVELS = {
    "DEBUG": LogLevel.Debug,
    "INFO": LogLevel.Info,
    "WARNING": LogLevel.Warning,
    "ERROR": LogLevel.Error,
}




def log_message(t_s: float, level: str, name: str, text: str) -> ViewMessage:
    """One ``/events`` entry (``level``: DEBUG, INFO, WARNING or ERROR)."""
    msg = Log(timestamp=stamp(t_s), level=_LEVELS[level], message=text, name=name)
    return ViewMessage(CH_EVENTS, t_s, msg.encode())


@dataclass
class EventTracker:
    """What ``/events`` says and when: planned faults once their time comes, changes of a
    watched flag, service liveliness, undecodable payloads (the first and every 100th per key).
    """

    planned: Sequence[PlannedEvent] = ()
    _next_planned: int = 0
    _flags: dict[str, int] = field(default_factory=dict)  # last link_up, in_cone, fix valid
    _bad_keys: dict[str, int] = field(default_factory=dict)

    def due(self, t_s: float) -> list[ViewMessage]:
        """The planned events at or before ``t_s`` not yet announced."""
        out = []
        while self._next_planned < len(self.planned) and (
            self.planned[self._next_planned].t_s <= t_s + 1e-9
        ):
            ev = self.planned[self._next_planned]
            out.append(log_message(ev.t_s, ev.level, ev.name, ev.text))
            self._next_planned += 1
        return out

    def service(self, t_s: float, name: str, alive: bool, expected: bool) -> list[ViewMessage]:
        """A service's liveliness token appeared (``alive``) or went away (``expected``: the
        run is being stopped, so this is not a fault)."""
        if alive:
            return [log_message(t_s, "INFO", name, f"{name} is alive")]
        if expected:
            return [log_message(t_s, "INFO", name, f"{name} stopped")]
        return [log_message(t_s, "WARNING", name, f"{name} went away (liveliness token dropped)")]

    def undecodable(self, t_s: float, key: str, reason: str) -> list[ViewMessage]:
        """A payload on ``key`` did not decode: logged the first time and every 100th after."""
        n = self._bad_keys.get(key, 0) + 1
        self._bad_keys[key] = n
        if n != 1 and n % 100:
            return []
        return [log_message(t_s, "ERROR", key, f"undecodable payload #{n} on {key}: {reason}")]

    def transition(
        self, t_s: float, flag: str, value: int, name: str, off: str, on: str
    ) -> list[ViewMessage]:
        """An event when ``flag`` changes: ``on`` (INFO) when it becomes 1, ``off`` (WARNING)
        when it becomes 0; nothing for the first value seen."""
        prev = self._flags.get(flag)
        self._flags[flag] = value
        if prev is None or prev == value:
            return []
        return [log_message(t_s, "INFO" if value else "WARNING", name, on if value else off)]
