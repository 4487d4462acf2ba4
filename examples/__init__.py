"""Examples that use SteerPoser from the outside: only ``steerposer.bus``,
``steerposer.settings`` and ``schemas``, never a service's internals."""
