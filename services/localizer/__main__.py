"""``python -m services.localizer``: run the localizer service."""

import signal
import sys

# Block the stop signals before numpy's and Zenoh's threads start: they inherit the mask, and
# service_main's signal thread takes SIGTERM/SIGINT (otherwise one of those threads got it and
# the process died of it, exit code 143, without closing its session).
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

from services.localizer.service import LocalizerService  # noqa: E402
from shared.runtime import service_main  # noqa: E402

sys.exit(service_main(LocalizerService))
