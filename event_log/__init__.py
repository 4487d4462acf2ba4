"""The event log: every event, durably, in order; SQL and replay over it.

Run it with ``python -m event_log``. Storage is in :mod:`event_log.store`.
"""
