"""``python -m services.controller``: run the controller service."""

import sys

from services.controller.service import ControllerService
from shared.runtime import service_main

sys.exit(service_main(ControllerService))
