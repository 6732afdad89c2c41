"""The launcher's plausibility checks on what it takes in (``shared/plausibility.py``).

Without ``--secure`` the launcher cannot tell who put a message, so it judges recorded messages
and dones by what they claim, as the services do: a done for a tick not yet issued, going back
or counting another service's topics is refused (it would move the clock); a recorded message
dated beyond the present, with a track reaching into the future, or outside its topic's
sequence window is not recorded (it would enter the metrics, and a flood would grow the
launcher's memory). Refusals are counted per topic and reported as ``untrusted`` in
metrics.json; the values go to the rate-limited log only.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

from shared.plausibility import (
    SeqWindow,
    done_code,
    future_dated,
    track_plausible,
)
from shared.protocol import HEADER, MAGIC, TOPICS, Done

log = logging.getLogger(__name__)


class HarnessGuard:
    """Plausibility state of one run's launcher (sequence windows) and its refusal counts."""

    def __init__(self) -> None:
        self._seq: dict[str, SeqWindow] = {}
        self._untrusted: Counter[str] = Counter()
        self._lock = threading.Lock()  # recorded messages and dones come on Zenoh's thread

    def recorded(self, topic: str, payload: bytes, present_s: float | None) -> str | None:
        """Reject code of a message on a recorded topic, or None to record it: what must be
        judged on arrival (its time against the present, its sequence window), from the
        header alone. What the decoded message says (its track) is judged when the run's
        messages are decoded (:meth:`decoded`), off the lockstep tick's path.

        Malformed payloads are kept (the decoder counts them at the end of the run, as
        before)."""
        if len(payload) < HEADER.size:
            return None
        magic, _version, _type, seq, t_s = HEADER.unpack_from(payload, 0)
        if magic != MAGIC:
            return None
        if future_dated(t_s, present_s):
            return "future_dated"
        with self._lock:
            window = self._seq.setdefault(topic, SeqWindow())
            if not window.accept(seq, t_s, present_s):
                return "seq_window"
        return None

    @staticmethod
    def decoded(msg: Any) -> str | None:
        """Reject code of a decoded recorded message, or None: a track (truth topics) that
        reaches beyond the message's own time."""
        track = getattr(msg, "track", None)
        if track is not None and not track_plausible(track, msg.t_s):
            return "track_future"
        return None

    def done(self, who: str, d: Done, prev: Done | None, k_issued: int, dt_s: float) -> str | None:
        """Reject code of a done from ``who`` (``""``: a harmless repeat), or None to use it."""
        return done_code(who, d, prev, k_issued, dt_s)

    def refuse(self, topic: str, code: str) -> None:
        """Count one refused message (logged, rate-limited)."""
        with self._lock:
            self._untrusted[topic] += 1
            n = sum(self._untrusted.values())
        if n <= 10 or n % 1000 == 0:
            log.warning("harness refused a message on %s (%d so far): %s", topic, n, code)

    def untrusted_by_topic(self) -> dict[str, int]:
        with self._lock:
            return dict(self._untrusted)


def count_lies(
    pending: Iterable[str],
    statuses: Mapping[str, Mapping[str, Any]],
    arrived_at_harness: Mapping[str, int],
) -> list[str]:
    """The false counts a lockstep stall waits on: for each service in ``pending`` whose
    status says it waits for messages an upstream's done claims (``waiting_for``, topic ->
    claimed count), the claims that no receiver has seen that many messages of, neither the
    waiting service, nor any other service (``received_by_topic`` + ``rejected_by_topic``:
    every message that arrived, refused or not), nor the harness (``arrived_at_harness``, for
    the topics it records). Data is put before the done that counts it, on the same links, so
    a claim that nobody has seen fulfilled seconds later was never put: the publisher lied
    about its counts (a certified service can; docs/security.md). One line per lie."""
    lies = []
    for name in pending:
        waiting = statuses.get(name, {}).get("waiting_for") or {}
        for topic, claimed in sorted(waiting.items()):
            seen = [int(arrived_at_harness.get(topic, 0))]
            for st in statuses.values():
                got = (st.get("received_by_topic") or {}).get(topic, 0)
                refused = (st.get("rejected_by_topic") or {}).get(topic, 0)
                seen.append(int(got) + int(refused))
            if int(claimed) > max(seen):
                who = TOPICS[topic].publisher if topic in TOPICS else "?"
                lies.append(
                    f"{who}'s done claims {int(claimed)} {topic} messages, but no receiver "
                    f"has seen more than {max(seen)} ({name} waits for them): its counts "
                    "are false"
                )
    return lies
