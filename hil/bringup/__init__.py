"""bringup: is a device (or an emulated service) right, in form and in meaning?

Owns the checks of ``hil check``: of form, by the protocol (:mod:`~hil.bringup.form`), and of
meaning, against the run's truth and each service's contract (``docs/contracts/``)
(:mod:`~hil.bringup.meaning`, with :mod:`~hil.bringup.acq_meaning` for the acquisition device,
:mod:`~hil.bringup.ctrl_meaning` for the controller, their tolerances from the Cramer-Rao bound
in :mod:`~hil.bringup.physics`, the channel wirings in :mod:`~hil.bringup.wiring`, the run's
messages and truth in :mod:`~hil.bringup.observed`, the emulated twin replayed on the same
inputs in :mod:`~hil.bringup.twin`), on a live run (:mod:`~hil.bringup.live`) or on a
recording (:mod:`~hil.bringup.offline`); and the shadow twin that runs beside an external
device in a live run (:mod:`~hil.bringup.shadow`).

May import: ``hil.observe``, ``hil.harness``, ``hil.trust``, ``services``, ``shared``.
"""
