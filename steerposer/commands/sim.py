"""``steerposer sim ...``: look at and drive the running sim service.

    steerposer sim scenes                 the shipped scenes and their objects (no service needed)
    steerposer sim reset --seed 3         a new scene
    steerposer sim observe apple gripper  what the cameras see
    steerposer sim grasp apple            a scripted top-down grasp from the detection
    steerposer sim grasp bottle --into recycling_bin   ... then drop it into a receptacle

``--robot R`` drives robot R's sim (default: STEERPOSER_ROBOT_ID, r1).
"""
from __future__ import annotations

import argparse

from steerposer.cli_args import between, name
from steerposer.cli_common import (
    CliError,
    call,
    connect,
    print_json,
    print_table,
    require_robot,
    robot_id,
)


def _default_robot() -> str:
    from spine.settings import CommonSettings

    try:
        return CommonSettings().robot_id
    except ValueError:   # a bad STEERPOSER_ROBOT_ID: --robot is then required
        return "r1"


def _robot_arg(parser) -> None:
    parser.add_argument("--robot", type=robot_id, default=None,
                        help="the robot whose sim (default: STEERPOSER_ROBOT_ID, r1)")


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="the PyBullet tabletop: scenes, reset, observe, grasp")
    verbs = p.add_subparsers(dest="sim_verb", metavar="VERB", required=True)

    s = verbs.add_parser("scenes", help="list the shipped scenes and their objects")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_scenes)

    s = verbs.add_parser("reset", help="build a new scene from a seed")
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--scene", help="scene name: shipped, or <data_dir>/scenes/<name>.json "
                   "(default: the sim's)")
    s.add_argument("--episode", type=name("episode id"),
                   help="episode id (starts its Rerun recording)")
    s.add_argument("--json", action="store_true")
    _robot_arg(s)
    s.set_defaults(func=cmd_reset)

    s = verbs.add_parser("observe", help="detect objects (and 'gripper', 'table')")
    s.add_argument("names", nargs="+", type=_object_name)
    s.add_argument("--max-points", type=between(0, 20_000, kind=int), default=0,
                   help="points per object in the reply (default 0: summary only)")
    s.add_argument("--json", action="store_true")
    _robot_arg(s)
    s.set_defaults(func=cmd_observe)

    s = verbs.add_parser("grasp", help="pick an object up with a scripted top-down grasp")
    s.add_argument("name", type=_object_name)
    s.add_argument("--into", type=_object_name, metavar="RECEPTACLE",
                   help="then carry it above this receptacle and let go (scripted place)")
    s.add_argument("--episode", type=name("episode id"), help="episode id (default: a new one)")
    s.add_argument("--json", action="store_true")
    _robot_arg(s)
    s.set_defaults(func=cmd_grasp)


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is a whole number, got {text!r}") from None
    if not 0 <= value <= 2**31 - 1:
        raise argparse.ArgumentTypeError(f"a seed is between 0 and {2**31 - 1}")
    return value


def _object_name(text: str) -> str:
    if not 1 <= len(text) <= 128:  # what ObserveRequest takes
        raise argparse.ArgumentTypeError("an object name is 1 to 128 characters")
    return text


def cmd_scenes(args) -> int:
    from services.sim.scene import list_scenes, load_scene

    scenes = [load_scene(name) for name in list_scenes()]
    if args.json:
        print_json({"scenes": [{"name": s.name, "description": s.description,
                                "task": s.task.model_dump() if s.task else None,
                                "objects": [o.describe().model_dump() for o in s.objects]}
                               for s in scenes]})
        return 0
    for scene in scenes:
        print_table(["object", "shape", "size (m)", "mass (kg)", "attributes"],
                    [[o.name, ("receptacle" if o.receptacle else o.shape)
                      + (", fixed" if o.is_fixed and not o.receptacle else ""),
                      " x ".join(f"{v:.3f}" for v in o.size), o.mass,
                      ", ".join(f"{k}={v}" for k, v in o.attributes.items())]
                     for o in scene.objects], title=f"{scene.name}: {scene.description}")
        if scene.task is not None:
            t = scene.task
            print(f"task: {t.kind} ({t.concept} decides"
                  + (f"; options need {t.requires}" if t.requires else "")
                  + (f"; moves the {t.movable}" if t.movable else "") + ")"
                  + (f", e.g. `steerposer ask --scene {scene.name} \"{t.example}\"`"
                     if t.example else ""))
    return 0


def cmd_reset(args) -> int:
    from schemas.sim import ResetReply, ResetRequest, sim_keys
    from steerposer.commands.planner import check_scene

    if args.scene is not None:
        check_scene(args.scene)
    robot = args.robot or _default_robot()
    with connect(durable=False) as bus:
        require_robot(bus, robot)
        reply = call(bus, sim_keys(robot).reset, ResetRequest(seed=args.seed, scene=args.scene,
                                                  episode_id=args.episode), ResetReply)
    if args.json:
        print_json(reply.model_dump())
    else:
        print_table(["object", "shape", "attributes"],
                    [[o.name, o.shape, ", ".join(f"{k}={v}" for k, v in o.attributes.items())]
                     for o in reply.objects], title=f"scene {reply.scene}, seed {reply.seed}")
    return 0


def cmd_observe(args) -> int:
    from schemas.sim import ObserveReply, ObserveRequest, sim_keys

    robot = args.robot or _default_robot()
    with connect(durable=False) as bus:
        require_robot(bus, robot)
        reply = call(bus, sim_keys(robot).observe, ObserveRequest(names=args.names,
                                                      max_points=args.max_points), ObserveReply)
    if args.json:
        print_json(reply.model_dump())
        return 0
    print_table(["name", "position", "aabb min", "aabb max", "points", "voxels", "grasp yaw"],
                [[o.name, _xyz(o.position), _xyz(o.aabb_min), _xyz(o.aabb_max), o.n_points,
                  len(o.occupancy), "" if o.grasp_yaw is None else f"{o.grasp_yaw:.2f}"]
                 for o in reply.objects], title=f"sim time {reply.sim_time:.2f} s")
    g = reply.gripper
    print(f"gripper at {_xyz(g.position)}, {'open' if g.is_open else 'closed'} "
          f"({g.opening * 100:.1f} cm), holding {g.holding or 'nothing'}")
    return 0


def cmd_grasp(args) -> int:
    from schemas.events import new_episode_id
    from schemas.grasping import place_into, top_down_grasp
    from schemas.sim import ExecuteReply, ExecuteRequest, ObserveReply, ObserveRequest, sim_keys

    episode = args.episode or new_episode_id()
    robot = args.robot or _default_robot()
    keys = sim_keys(robot)
    with connect(durable=False) as bus:
        require_robot(bus, robot)
        names = [args.name] + ([args.into] if args.into else [])
        # both detected before anything moves: an unknown receptacle is refused first
        seen = call(bus, keys.observe, ObserveRequest(names=names, max_points=2000,
                                                     episode_id=episode), ObserveReply)
        if args.into and not seen.objects[1].receptacle:
            raise CliError(f"{args.into!r} is not a receptacle: nothing can be dropped into "
                           "it (a scene's receptacles: `steerposer sim scenes`)", 2)
        reply = call(bus, keys.execute, ExecuteRequest(
            episode_id=episode, waypoints=top_down_grasp(seen.objects[0],
                                                         table_top=seen.table.top_z)),
            ExecuteReply, timeout=120)
        place = None
        if args.into and reply.completed and reply.lifted:
            place = call(bus, keys.execute, ExecuteRequest(
                episode_id=episode, waypoints=place_into(seen.objects[1], seen.objects[0],
                                                         table_top=seen.table.top_z)),
                ExecuteReply, timeout=120)
    if args.json:
        out = reply.model_dump(exclude={"ee_path"})
        if args.into:
            out["place"] = place.model_dump(exclude={"ee_path"}) if place else None
        print_json(out)
    else:
        verdict = "completed" if reply.completed else f"failed ({reply.failure}: {reply.reason})"
        print(f"{episode}: {verdict}; grasped {reply.grasped_object or 'nothing'}, "
              f"lifted {'yes' if reply.lifted else 'no'}, {reply.sim_seconds:.1f} s simulated "
              f"in {reply.wall_seconds:.1f} s")
        if place is not None:
            done = "completed" if place.completed else f"failed ({place.failure}: {place.reason})"
            print(f"place: {done}; {place.released_object or 'nothing'} came to rest in "
                  f"{place.placed_in or 'no receptacle'}")
    grasped = reply.completed and reply.grasped_object == args.name
    if args.into:
        return 0 if grasped and place is not None and place.placed_in == args.into else 1
    return 0 if grasped else 1



def _xyz(v) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"
