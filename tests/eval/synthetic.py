"""Synthetic episodes for the eval's tests: real event models, made-up outcomes."""
from __future__ import annotations

from schemas.events import EpisodeClosed, LmpCodeGenerated
from steerposer.eval import failures, plan
from steerposer.eval.runner import EpisodeResult, episode_id, to_row

GOOD_COMPOSER = """movable = parse_query_obj('gripper')
affordance_map = get_affordance_map('the center of the {obj}')
execute(movable, affordance_map=affordance_map)
affordance_map = get_affordance_map('a point 15cm above the {obj}')
execute(movable, affordance_map=affordance_map)
"""


def calls_for(eid: str, chosen: str | None, *, alpha: float = 0.0, composer: str | None = None,
              error: str | None = None, repairs: list[str] | None = None) -> list[LmpCodeGenerated]:
    steering = {"healthiness": alpha} if alpha else {}
    out = [LmpCodeGenerated(source="planner", episode_id=eid, lmp="decision", prompt_id="decision@x",
                            query="q", code=chosen or "", steering=steering, ran=True)]
    out.append(LmpCodeGenerated(source="planner", episode_id=eid, lmp="planner", prompt_id="planner@x",
                                query="q", code=f'composer("pick up the {chosen}")\n', ran=True,
                                repairs=repairs))
    out.append(LmpCodeGenerated(source="planner", episode_id=eid, lmp="composer", prompt_id="composer@x",
                                query=f"pick up the {chosen}",
                                code=composer if composer is not None else GOOD_COMPOSER.format(obj=chosen),
                                ran=error is None, error=error, repairs=repairs))
    return out


def result(spec: plan.RunSpec, tag: str, *, chosen: str | None, grasped: str | None,
           success: bool, failure_mode: str | None = None, composer: str | None = None,
           error: str | None = None, repairs: list[str] | None = None,
           closed: bool = True) -> EpisodeResult:
    eid = episode_id(tag, spec.index)
    alpha = spec.alpha_override if spec.alpha_override is not None else {"healthiness": 1.0}
    r = EpisodeResult(spec=spec, episode_id=eid, wall_seconds=3.0, in_log=closed)
    if closed:
        r.closed = EpisodeClosed(source="planner", episode_id=eid, user_id=spec.user_id,
                                 instruction=spec.instruction, chosen_object=chosen,
                                 grasped_object=grasped, success=success, alpha=alpha,
                                 failure_mode=failure_mode, reason=error, seconds=2.5)
        r.calls = calls_for(eid, chosen, alpha=alpha.get("healthiness", 0.0), composer=composer,
                            error=error, repairs=repairs)
        if success:     # to the grasp, then the lift
            x, y = 0.4 + 0.05 * (spec.index % 4), -0.2 + 0.1 * (spec.index % 5)
            r.paths = [(grasped, [[0.3, 0.0, 0.5], [x, y, 0.15], [x, y, 0.03]]),
                       (grasped, [[x, y, 0.03], [x, y, 0.2]])]
        r.trajectories = len(r.paths)
    else:
        r.error = "timeout"
    return r


def rows(results: list[EpisodeResult], tag: str) -> list[dict]:
    where = plan.eval_scene()
    lexicon = failures.object_lexicon()
    return [to_row(r, tag, where, lexicon) for r in results]
