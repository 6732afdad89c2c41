"""harness: one run of a scenario, from the router's start to its record.

Owns the scenario (:mod:`~hil.harness.scenario`; the built-in files are ``hil/scenarios/``),
how a run is launched (:mod:`~hil.harness.options`), the launcher and its pieces: the embedded
router (:mod:`~hil.harness.router`), the processes (:mod:`~hil.harness.spawner`), the lockstep
and realtime clocks (:mod:`~hil.harness.lockstep`, :mod:`~hil.harness.realtime`), service
faults (:mod:`~hil.harness.supervision`, :mod:`~hil.harness.dones`), what is recorded for the
metrics (:mod:`~hil.harness.collector`) and the status answers (:mod:`~hil.harness.status`),
put together by :mod:`~hil.harness.launcher` into a :mod:`~hil.harness.run_record`. Also the
run's folder (:mod:`~hil.harness.run_dir`), how a tool joins a running run
(:mod:`~hil.harness.join`), the in-process reference run (:mod:`~hil.harness.inproc`) and
network namespaces for separate hosts (:mod:`~hil.harness.netns`).

May import: ``hil.trust``, ``services``, ``shared``.
"""
