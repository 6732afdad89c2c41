"""``python -m services.ship_modem``: run the ship's optical modem (offload receiver)."""

import signal
import sys

# Block the stop signals before numpy's and Zenoh's threads start (see services/modem).
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

from services.ship_modem.service import ShipModemService  # noqa: E402
from shared.runtime import service_main  # noqa: E402

sys.exit(service_main(ShipModemService))
