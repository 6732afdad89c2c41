"""``python -m services.clock``: run the realtime clock master."""

import signal
import sys

# Block the stop signals before Zenoh's threads start (they inherit the mask); the master
# waits for them with sigtimedwait at every stage (services/clock/service.py).
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

from services.clock.service import main  # noqa: E402

sys.exit(main())
