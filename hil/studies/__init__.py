"""studies: whole runs, end to end, and what several of them show.

Owns one run with everything it writes (:mod:`~hil.studies.run`: ``hil run``), the PD versus
MPC comparison of Table IV (:mod:`~hil.studies.compare`), sweeps of fault levels x controllers
x seeds (:mod:`~hil.studies.sweep`) and the speed benchmark (:mod:`~hil.studies.bench`).

May import: every other room of ``hil`` but ``hil.commands``, and ``services``, ``shared``.
"""
