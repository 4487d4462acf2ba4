"""A scripted table that serves the robot contract (docs/robot.md) without physics.

``python -m examples.table_robot`` (from the repo root) serves
``steerposer/sim/{reset,observe,execute}`` and declares ``steerposer/alive/sim``, so the
planner drives it exactly as it drives the PyBullet sim. docs/robot.md, "The example".
"""
