"""``python -m services.ship``: run the ship service."""

import sys

from services.ship.service import ShipService
from shared.runtime import service_main

sys.exit(service_main(ShipService))
