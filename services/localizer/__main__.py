"""``python -m services.localizer``: run the localizer service."""

import sys

from services.localizer.service import LocalizerService
from shared.runtime import service_main

sys.exit(service_main(LocalizerService))
