"""The foundation every SteerPoser process stands on, below the services and the CLI.

``bus`` (the only module that touches Zenoh), ``errors`` (what can go wrong between
processes), ``settings`` (what every process reads from the environment), ``router``
(a local Zenoh router, and whether one answers), ``recordings`` (what every process
that writes Rerun files shares). It imports only ``schemas``: nothing here knows a
service or a verb.
"""
