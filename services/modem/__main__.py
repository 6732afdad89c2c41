"""``python -m services.modem``: run the modem service."""

import sys

from services.modem.service import ModemService
from shared.runtime import service_main

sys.exit(service_main(ModemService))
