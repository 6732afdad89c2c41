"""observe: tools that reach a run from outside, live or through its recording.

Owns the wire seen raw (:mod:`~hil.observe.wire`), MCAP files (:mod:`~hil.observe.mcap`), the
live recorder (:mod:`~hil.observe.recorder`), comparing recordings (:mod:`~hil.observe.diff`),
replaying a service from a recording (:mod:`~hil.observe.replay`), the live topic table
(:mod:`~hil.observe.monitor`), one key's messages and hand-made ones (:mod:`~hil.observe.echo`),
fault control of a running run (:mod:`~hil.observe.fault`), a recording as a rosbag2 folder
(:mod:`~hil.observe.rosbag2`, ``hil export``), and the Foxglove view
(:mod:`hil.observe.foxglove`: the decoded channels, the scene, the event log, the layout and
the live WebSocket server).

May import: ``hil.harness``, ``hil.trust``, ``services``, ``shared``.
"""
