"""``python -m services.group NAME=CONFIG ...``: several services in one process, linked in
memory (``shared/group.py``); started by ``hil run --group``."""

import signal
import sys

# Block the stop signals before numpy's and Zenoh's threads start (see services/*/__main__.py).
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

from services.acquisition.service import AcquisitionService  # noqa: E402
from services.controller.service import ControllerService  # noqa: E402
from services.localizer.service import LocalizerService  # noqa: E402
from services.modem.service import ModemService  # noqa: E402
from services.plant.service import PlantService  # noqa: E402
from services.ship.service import ShipService  # noqa: E402
from shared.group import group_main  # noqa: E402

CLASSES = {
    c.NAME: c
    for c in (
        ShipService,
        PlantService,
        AcquisitionService,
        LocalizerService,
        ControllerService,
        ModemService,
    )
}

if __name__ == "__main__":
    sys.exit(group_main(CLASSES, sys.argv[1:]))
