"""The application on top of the services: the ``steerposer`` command line (``cli.py``,
``commands/``, what verbs share in ``cli_common.py``), the paper's experiments
(``eval/``), and bringing up the services a command needs (``stack.py``,
``supervisor.py``). It reaches running services over the bus (``spine``)."""
