"""bringup: is a device (or an emulated service) right, in form and in meaning?

Owns the checks of ``hil check``: of form, by the protocol (:mod:`~hil.bringup.form`), and of
meaning, against the run's truth and the emulated twin fed the same inputs
(:mod:`~hil.bringup.meaning`), on a live run (:mod:`~hil.bringup.live`) or on a recording
(:mod:`~hil.bringup.offline`); and the shadow twin that runs beside an external device in a
live run (:mod:`~hil.bringup.shadow`).

May import: ``hil.observe``, ``hil.harness``, ``hil.trust``, ``services``, ``shared``.
"""
