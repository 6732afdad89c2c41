"""``python -m services.acquisition``: run the acquisition service."""

import sys

from services.acquisition.service import AcquisitionService
from shared.runtime import service_main

sys.exit(service_main(AcquisitionService))
