"""calibrator: each user's steering strength alpha per concept, from their ratings.

- :mod:`services.calibrator.alpha` — the paper's formula (pure numpy).
- :mod:`services.calibrator.state` — state rebuilt from events, deterministic.
- :mod:`services.calibrator.service` — replay, projections from llm_steer, AlphaUpdated.
"""
