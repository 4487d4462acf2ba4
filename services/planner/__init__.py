"""The planner: VoxPoser's Language Model Programs on a small local model, safely.

``python -m services.planner`` takes TaskRequested events and runs each as an episode;
``steerposer ask --user NAME "..."`` runs one from the command line. docs/planner.md
describes the design and the measurements; docs/security.md the sandbox's threat model.

Modules (each usable without the bus):

- ``lmps``           the LMPs (planner, composer, parse_query_obj, five value-map helpers,
                     the steered decision LMP), their prompts (``prompts/``) and
                     :class:`~services.planner.lmps.LmpRuntime` (prompt -> model -> code).
- ``decoding``       constrained decoding with llm_steer's stop sequences and options:
                     scene-only object names, no 'or', API-only lines, bounded output.
- ``code_check``     the AST allow-list every program passes before it may run.
- ``sandbox``        the limited child process the code runs in (``sandbox_child``),
                     framed by ``wire`` (JSON + raw arrays, never pickle).
- ``value_maps``     the 100³ workspace grid and the five map kinds.
- ``path_planning``  cost map, A* path search, smoothing, waypoint read-out.
- ``episode``        :class:`~services.planner.episode.EpisodeRunner`: one episode end to
                     end against any language model and world.
- ``llm_client``     llm_steer over the bus, in process, or scripted (tests).
- ``world_client``   the sim over the bus.
- ``alpha_book``     each user's latest alpha from AlphaUpdated events.
- ``recording``      the episode's Rerun recording (code, maps, path, alpha).
- ``service``        the bus wiring; ``settings`` its STEERPOSER_PLANNER_* settings.
"""
