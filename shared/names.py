"""Names that every layer needs without importing numpy: the services of one vehicle.

Kept apart from :mod:`shared.protocol` so that the command line can offer them as choices (and
answer ``--help``) without loading the wire codec.
"""

from __future__ import annotations

SERVICES: tuple[str, ...] = (
    "ship",
    "plant",
    "acquisition",
    "localizer",
    "controller",
    "modem",
    "ship_modem",
)
"""``modem`` is the AUV's optical modem (link budget, ARQ sender); ``ship_modem`` the ship's
(ARQ receiver, acknowledgements on the return channel)."""
