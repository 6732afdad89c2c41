"""`hil monitor`'s warnings: services that disagree on the epoch, stale or silent data."""

from __future__ import annotations

import numpy as np

from hil.observe.monitor import KeyStats, health_warnings
from shared.protocol import AcqBuffer, Fix


def _stats(key: str, t_s: float, arrival: float) -> KeyStats:
    st = KeyStats(key, None)
    st.last_t_s, st.last_arrival, st.count = t_s, arrival, 1
    return st


def test_agreeing_run_has_no_warning() -> None:
    epochs = {"ship": 100.0, "plant": 100.002, "localizer": 99.999}
    stats = [_stats("hil/auv1/acq/buffer", 9.95, 110.0), _stats("hil/auv1/loc/fix", 9.96, 110.01)]
    assert health_warnings(epochs, stats, 100.0, 110.02, realtime=True) == []


def test_epoch_disagreement_and_stale_data_are_named() -> None:
    # The compose run: the localizer started 13 s before acquisition, each at t = 0.
    epochs = {"ship": 100.0, "acquisition": 113.0, "localizer": 100.0}
    stats = [_stats("hil/auv1/acq/buffer", 2.0, 115.0)]  # says t = 2 s when the run is at 15 s
    w = health_warnings(epochs, stats, 100.0, 115.1, realtime=True)
    assert any("disagree on the run's epoch by 13.00 s" in x and "acquisition +13.00 s" in x
               for x in w), w
    assert any("hil/auv1/acq/buffer: stale data, 13.0 s behind" in x for x in w), w


def test_silent_key_is_named_and_lockstep_is_not_checked() -> None:
    stats = [_stats("hil/auv1/loc/fix", 5.0, 105.0)]
    w = health_warnings({}, stats, 100.0, 110.0, realtime=True)
    assert w == ["hil/auv1/loc/fix: nothing for 5.0 s (nominal 20 Hz)"], w
    assert health_warnings({"a": 0.0, "b": 50.0}, stats, 100.0, 110.0, realtime=False) == []


def test_keystats_keeps_header_time_of_newest_message() -> None:
    st = KeyStats("hil/auv1/loc/fix", Fix)
    st.add(Fix(seq=1, t_s=3.25).encode(), 50.0)
    assert st.last_t_s == 3.25 and st.last_arrival == 50.0
    buf = AcqBuffer(seq=1, t_s=1.5, n_channels=4, n_samples=2,
                    samples=np.zeros((4, 2), np.float32))
    st2 = KeyStats("hil/auv1/acq/buffer", AcqBuffer)
    st2.add(buf.encode(), 7.0)
    assert st2.last_t_s == 1.5
