"""The decoded view of a run, for Foxglove: protocol messages turned into Foxglove's schemas.

:mod:`~hil.observe.foxglove.channels` declares the channels, :mod:`~hil.observe.foxglove.scene`
builds the 3D scene and its frames, :mod:`~hil.observe.foxglove.events` the event log,
:mod:`~hil.observe.foxglove.convert` turns each message into view messages (pure, no I/O),
:mod:`~hil.observe.foxglove.fleet` does it for a fleet (every vehicle in one scene),
:mod:`~hil.observe.foxglove.decode` reads them back, :mod:`~hil.observe.foxglove.layout` is the
panel layout (``docs/foxglove_layout.json``) and :mod:`~hil.observe.foxglove.live` the live
WebSocket server. ``docs/viewing.md`` is the user's guide.
"""
