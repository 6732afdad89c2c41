"""The services' status answers as the results take them: every answer checked
(:func:`hil.harness.status.check_status`), the final one of each service and the last one of
each killed incarnation, and what was refused, for metrics.json and the summary.

A status answer is input (from a service, an outside device or anyone on the router): the
results read only the checked answers, so a field of the wrong type or shape is dropped,
counted under ``untrusted`` (``status/NAME``: fields refused in NAME's answers) and listed in
``status_fields_refused``; it never crashes the results nor makes a run incomplete.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from hil.harness.status import Refusal, check_status

MAX_LISTED = 50
"""Most refusals listed in metrics.json ``status_fields_refused`` (all are counted)."""


@dataclass(frozen=True)
class CheckedStatuses:
    """A run's status answers, checked.

    Attributes
    ----------
    final : dict
        Service -> its last answer at the end of the run (services that answered).
    retired : dict
        Service -> the last answer of each of its killed incarnations, in order.
    refusals : tuple of Refusal
        Every field refused in any of them.
    """

    final: dict[str, dict[str, Any]]
    retired: dict[str, list[dict[str, Any]]]
    refusals: tuple[Refusal, ...]

    def every(self) -> list[dict[str, Any]]:
        """Each incarnation's last answer: the final ones, then the retired ones."""
        return [*self.final.values(), *(s for v in self.retired.values() for s in v)]


def check_statuses(
    statuses: Mapping[str, Any], retired: Mapping[str, Iterable[Any]]
) -> CheckedStatuses:
    """Check a run's answers (``RunRecord.statuses`` and ``retired_statuses``); answers the
    launcher checked already keep their refusals (:class:`~hil.harness.status.CheckedStatus`)."""
    refusals: list[Refusal] = []
    final: dict[str, dict[str, Any]] = {}
    for name, st in statuses.items():
        final[str(name)], refused = check_status(str(name), st)
        refusals += refused
    old: dict[str, list[dict[str, Any]]] = {}
    for name, answers in retired.items():
        for st in answers:
            clean, refused = check_status(str(name), st)
            old.setdefault(str(name), []).append(clean)
            refusals += refused
    return CheckedStatuses(final, old, tuple(refusals))


def refusal_counts(refusals: Iterable[Refusal]) -> dict[str, int]:
    """Fields refused per service, as ``untrusted`` keys: ``{"status/NAME": n}``."""
    out: dict[str, int] = {}
    for r in refusals:
        key = f"status/{r.service}"
        out[key] = out.get(key, 0) + 1
    return out


def refusal_metrics(refusals: Iterable[Refusal]) -> dict[str, Any]:
    """metrics.json ``status_fields_refused``: the first :data:`MAX_LISTED` refusals (service,
    field, why); nothing when none was refused (the document of a clean run is unchanged)."""
    listed = [r.as_dict() for r in refusals]
    return {"status_fields_refused": listed[:MAX_LISTED]} if listed else {}


def offload_incarnations(
    name: str, statuses: Mapping[str, Any], retired: Mapping[str, Iterable[Any]]
) -> list[dict[str, Any]]:
    """The checked ``offload`` counters of each incarnation of ``name``, killed ones first
    (``{}`` for one without offload counters): what ``hil/results/offload.py`` sums.

    Every value is a finite non-negative number, those of
    :data:`~hil.harness.status.OFFLOAD_COUNTS` non-negative ints, so ``int(d.get(key, 0))``
    cannot fail on any of them.
    """
    answers = [*retired.get(name, [])]
    if name in statuses:
        answers.append(statuses[name])
    return [check_status(name, st)[0].get("offload") or {} for st in answers]
