"""commands: the ``hil`` command line, one module per verb, imported only when that verb runs.

Each module defines ``add_parser(sub)`` (argparse only: no numpy, no Zenoh) and ``run(args)``,
which imports what it needs from the rooms below when it is called. The table below is what
``hil --help`` lists without importing any of them.

May import: every room of ``hil`` (it is the top one, under ``hil.cli``), ``services``, ``shared``.
"""

from __future__ import annotations

COMMANDS: dict[str, str] = {
    "run": "run a scenario as separate processes over Zenoh",
    "compare": "run a scenario with PD and with adaptive MPC and compare them (Table IV)",
    "models": "print constants derived from the paper's model parameters",
    "fault": "list, set or clear link impairments of a running emulation",
    "sweep": "run a grid of fault levels x controllers x seeds; tables and a plot",
    "monitor": "live table of a run's topics: rate, jitter, size, gaps, decode errors, alive",
    "check": "check a device (or emulated service): protocol and meaning, live or on a recording",
    "record": "record every message of a running emulation to an MCAP file",
    "replay": "re-run a recording with one service played from the file, and compare",
    "report": "metrics.json, series.csv and figure.png of a recording (as `hil run` writes)",
    "export": "a recording as a rosbag2 folder of standard ROS 2 messages (ros2 bag play)",
    "bench": "measure speed and latency of the distributed emulation on this machine",
    "keys": "make certificates and the access-control policy for --secure runs",
    "scenarios": "list the built-in scenarios with their descriptions",
    "view": "serve a running emulation live to Foxglove (WebSocket)",
    "echo": "print the decoded messages of one key, live or from a recording",
    "pub": "publish hand-made messages of one topic into a run (bench tests of a device)",
    "router": "start a run's Zenoh router without Docker, configured as compose.yaml's",
}
"""Verb -> one-line help, in the order ``hil --help`` lists them."""
