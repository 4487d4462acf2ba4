"""Examples that use SteerPoser from the outside: only the foundation
(``spine``: bus, errors, settings) and ``schemas``, never a service's internals."""
