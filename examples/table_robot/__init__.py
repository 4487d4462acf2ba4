"""A scripted table that serves the robot contract (docs/robot.md) without physics.

``python -m examples.table_robot`` (from the repo root) serves
``steerposer/robots/<robot>/sim/{reset,observe,execute,close_episode}`` (robot id from
``STEERPOSER_ROBOT_ID``, default r1), claims that robot id and declares
``steerposer/alive/sim``, so the robot's planner drives it exactly as it drives the
PyBullet sim. docs/robot.md, "The example".
"""
