"""The in-process reference (hil.harness.inproc) against real lockstep runs over Zenoh.

The same scenario and seed give the same series, bit for bit: the reference calls the same
service code in the lockstep order with the services' own random streams
(``default_rng([seed, 2])`` in the plant, ``[seed, 3]`` in the acquisition), and the wire
format carries every float exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.inproc import LOCKSTEP_ORDER, run_inproc
from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.run_record import RECORDED
from hil.harness.scenario import Scenario, apply_cli, load_scenario
from hil.results.series import SERIES_COLUMNS, build_series
from shared.names import SERVICES


def _scenario(law: str, duration_s: float, seed: int, name: str = "nominal") -> Scenario:
    return apply_cli(load_scenario(name), law, "lockstep", seed, duration_s)  # type: ignore[arg-type]


def _same_messages(a: list[Any], b: list[Any]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x == y, (x, y)


def test_lockstep_order_is_topological() -> None:
    seen: set[str] = set()
    for cls in LOCKSTEP_ORDER:
        assert set(cls.SAME_TICK) <= seen, cls.NAME
        seen.add(cls.NAME)
    assert [c.NAME for c in LOCKSTEP_ORDER] == [
        "ship",
        "plant",
        "acquisition",
        "modem",
        "ship_modem",
        "localizer",
        "controller",
    ]
    assert sorted(seen) == sorted(SERVICES)


def test_inproc_runs_are_deterministic_and_seeded() -> None:
    a = run_inproc(_scenario("pd", 3.0, seed=5))
    b = run_inproc(_scenario("pd", 3.0, seed=5))
    c = run_inproc(_scenario("pd", 3.0, seed=6))
    sa, sb, sc = (build_series(r.messages) for r in (a, b, c))
    for col in SERIES_COLUMNS:
        assert np.array_equal(sa[col], sb[col], equal_nan=True), col
    assert not np.array_equal(sa["fix_ex_m"], sc["fix_ex_m"])  # the seed reaches the noise
    assert a.ticks == 61 and set(a.step_s) == set(SERVICES)
    assert a.statuses["plant"]["commands"] > 0 and a.statuses["localizer"]["fixes"] > 0


@pytest.mark.multiproc
@pytest.mark.parametrize(
    ("law", "duration_s", "seed", "name"),
    [("pd", 6.0, 7, "nominal"), ("mpc", 4.0, 3, "nominal"), ("pd", 31.5, 2, "disturbance")],
)
def test_inproc_equals_lockstep_multiprocess_bit_for_bit(
    law: str, duration_s: float, seed: int, name: str, out_dir: Path, no_orphans: None
) -> None:
    sc = _scenario(law, duration_s, seed, name)
    ref = run_inproc(sc)
    rec = run_scenario(sc, RunOptions(out_dir=out_dir, progress=False))
    assert rec.ticks == ref.ticks
    s_ref, s_run = build_series(ref.messages), build_series(rec.messages)
    for col in SERIES_COLUMNS:
        assert np.array_equal(s_ref[col], s_run[col], equal_nan=True), col
    for topic in RECORDED:  # every recorded message, field for field (arrays included)
        _same_messages(ref.messages[topic], rec.messages[topic])
    for svc in SERVICES:  # and the services put the same numbers of messages on each topic
        assert ref.statuses[svc]["published_by_topic"] == {
            t: n for t, n in rec.statuses[svc]["published_by_topic"].items() if n
        }, svc
