"""``python -m services.plant``: run the plant service."""

import sys

from services.plant.service import PlantService
from shared.runtime import service_main

sys.exit(service_main(PlantService))
