"""results: what a run's messages say, as numbers, tables and figures.

Owns the joined time series (:mod:`~hil.results.series`, series.csv), the Section IV metrics
(:mod:`~hil.results.metrics`, pure), metrics.json and the files every run ends with
(:mod:`~hil.results.document`), the figures (:mod:`~hil.results.figures`), the data offload's
accounting (:mod:`~hil.results.offload`), the terminal summary (:mod:`~hil.results.summary`),
the same results from a recording (:mod:`~hil.results.report`) and the model constants table
(:mod:`~hil.results.models`).

May import: ``hil.observe``, ``hil.harness``, ``hil.trust``, ``services``, ``shared`` (not
``hil.bringup``: the two rooms are independent).
"""
