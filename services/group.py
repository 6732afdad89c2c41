"""``python -m services.group NAME=CONFIG ...``: several services in one process, linked in
memory (``shared/group.py``); started by ``hil run --group``."""

import signal
import sys

# Block the stop signals before numpy's and Zenoh's threads start (see services/*/__main__.py).
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

from services.registry import service_classes  # noqa: E402
from shared.group import group_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(group_main(service_classes(), sys.argv[1:]))
