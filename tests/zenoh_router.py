"""A bare Zenoh router process for the deployment tests (the part zenohd plays in compose).

``python -m tests.zenoh_router ENDPOINT [ENDPOINT ...]`` listens on the endpoints (a Unix socket
path in the test's folder, or an address inside a test's own network namespace), prints
``router up`` and serves until SIGTERM/SIGINT.
"""

from __future__ import annotations

import signal
import sys

signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

import zenoh  # noqa: E402

from shared.bus import BusConfig, zenoh_config  # noqa: E402


def main(endpoints: list[str]) -> int:
    session = zenoh.open(zenoh_config(BusConfig(mode="router", listen=tuple(endpoints))))
    print(f"router up on {', '.join(endpoints)}", flush=True)
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
