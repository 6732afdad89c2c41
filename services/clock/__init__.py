"""The realtime clock master: publishes the run's time beacons (``python -m services.clock``)."""
