"""trust: who may speak in a run, and what the harness believes of what it hears.

Owns the certificates of ``--secure`` runs (:mod:`~hil.trust.keys`: a CA and one certificate
per identity), a run's key folder and access-control policy (:mod:`~hil.trust.secure`), the
per-run secret whose MACs attribute the run's own messages without TLS
(:mod:`~hil.trust.run_keys`), and the harness's plausibility checks on what it takes in
(:mod:`~hil.trust.guard`).

May import: ``services`` and ``shared`` only (it is the lowest room of ``hil``).
"""
