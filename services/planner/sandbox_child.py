"""The sandbox child: runs checked LMP code under OS limits, talks to the parent by frames.

Started by :class:`services.planner.sandbox.Sandbox` as ``python -I <this file> <limits>``
(isolated mode: no PYTHON* variables, no user site, no cwd on sys.path). Before it reads
a single line of generated code it

1. sets its own limits with ``resource.setrlimit``: CPU seconds (SIGXCPU, then SIGKILL),
   address space (allocations past it raise MemoryError), no core files, no file writes
   (RLIMIT_FSIZE=0), few file descriptors, no new processes;
2. tries to leave the network (a new, empty network namespace) and, when started as
   root, drops to user ``nobody`` — best effort, reported back in the ``ready`` frame;
3. moves stdout aside, so only this module writes frames to the parent.

Every piece of code it runs is re-checked here with the same allow-list checker the
parent used (a second wall in case the parent is ever called wrongly), compiled from the
checked AST and executed with a namespace that holds only that LMP's API functions and
a handful of safe builtins.

The API the code sees is defined in :func:`_api_functions`. Whatever needs the world
outside (a nested LMP's code, executing a trajectory) is a request to the parent; what
the code may read about the scene (object names, voxel positions, bounding boxes) was
sent by the parent in advance.
"""
from __future__ import annotations

import json
import os
import resource
import sys
import traceback
from typing import Any

# Isolated mode leaves the project off sys.path; add exactly its root (three levels up).
_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

CLONE_NEWNET = 0x40000000


def _apply_limits(limits: dict) -> dict:
    """CPU and memory limits, set before anything else happens in this process."""
    cpu = int(limits["cpu_seconds"])
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
    mem = int(limits["memory_bytes"])
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    return {"cpu_seconds": cpu, "memory_bytes": mem}


def _harden(limits: dict, achieved: dict) -> dict:
    """Walls that would break our own imports, raised once the imports are done.

    The interpreter may live where user nobody cannot read (here: under /root), so
    root is dropped only after every module the API needs is loaded; a lazy import
    later on fails, which is a refusal, not an escape.
    """
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        achieved["network_namespace"] = libc.unshare(CLONE_NEWNET) == 0
    except Exception:  # no ctypes/libc/permission: the other walls still stand
        achieved["network_namespace"] = False
    if os.getuid() == 0 and limits.get("drop_root", True):
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
        except OSError:
            pass
    achieved["uid"] = os.getuid()
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
    resource.setrlimit(resource.RLIMIT_NOFILE, (16, 16))
    if os.getuid() != 0:  # RLIMIT_NPROC does not bind root
        resource.setrlimit(resource.RLIMIT_NPROC, (0, 0))
    achieved["no_file_writes"] = True
    achieved["no_new_processes"] = os.getuid() != 0
    return achieved


class SandboxFault(Exception):
    """An error the code caused through the API (bad argument, unknown object...)."""


def main() -> int:
    limits = json.loads(sys.argv[1])
    achieved = _apply_limits(limits)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    frame_out = os.dup(1)          # frames go here; print() and stray C output go to stderr
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    frame_in = 0

    import builtins as _builtins

    from services.planner import value_maps as vm  # imports numpy while files are readable
    from services.planner.code_check import SAFE_BUILTINS, CheckPolicy, CodeRejected, parse_checked
    from services.planner.wire import read_frame, write_frame
    achieved = _harden(limits, achieved)
    safe_builtins = {name: getattr(_builtins, name) for name in SAFE_BUILTINS}

    write_frame(frame_out, {"op": "ready", "hardening": achieved})
    header, arrays = read_frame(frame_in)
    if header.get("op") != "init":
        return 3
    policies = {name: CheckPolicy.from_dict(p) for name, p in header["policies"].items()}
    state = {"scene": header["scene"]}

    # ------------------------------------------------------------------ scene objects
    class SceneObject:
        """What code may know about an object: voxel position and bounding box."""

        __slots__ = ("name", "position", "aabb_min", "aabb_max", "size")

        def __init__(self, name, record):
            self.name = name
            self.position = tuple(int(v) for v in record["position"])
            self.aabb_min = tuple(int(v) for v in record.get("aabb_min", record["position"]))
            self.aabb_max = tuple(int(v) for v in record.get("aabb_max", record["position"]))
            self.size = tuple(b - a + 1 for a, b in zip(self.aabb_min, self.aabb_max))

        def __repr__(self):
            return f"SceneObject({self.name!r}, position={self.position})"

    class ValueMapFunction:
        """A helper LMP's answer: its code, re-run against the current scene when called.

        VoxPoser's helper LMPs return functions, not maps, so that a map follows the scene
        as it changes (an object moved, the gripper moved) when execute re-evaluates it.
        """

        __slots__ = ("lmp", "tree", "query")

        def __init__(self, lmp, tree, query):
            self.lmp, self.tree, self.query = lmp, tree, query

        def __call__(self):
            return run_tree(self.lmp, self.tree, want_return=True)

    def scene_object(name):
        if not isinstance(name, str):
            raise SandboxFault(f"object names are text, got {type(name).__name__}")
        objects = state["scene"]["objects"]
        if name == "gripper":
            return SceneObject("gripper", state["scene"]["gripper"])
        if name not in objects:
            raise SandboxFault(f"no object {name!r} in the scene (objects: {', '.join(sorted(objects))})")
        return SceneObject(name, objects[name])

    def rpc(header, arrays=None):
        write_frame(frame_out, header, arrays)
        reply, reply_arrays = read_frame(frame_in)
        if not reply.get("ok"):
            raise SandboxFault(reply.get("error") or "the planner refused the request")
        return reply, reply_arrays

    def nested_code(lmp, query):
        if not isinstance(query, str) or not query.strip():
            raise SandboxFault(f"{lmp}() needs a text query")
        reply, _ = rpc({"op": "lmp", "lmp": lmp, "query": query[:400]})
        return parse_checked(reply["code"], policies[lmp].with_scene(state["scene"]["objects"]),
                             filename=f"<lmp:{lmp}>")

    # ------------------------------------------------------------------ the API
    def detect(name):
        return scene_object(name)

    def parse_query_obj(query):
        # An exact scene name needs no model call: that is most queries, and the cheapest
        # way to keep a small model from turning "apple" into something else.
        if isinstance(query, str) and (query in state["scene"]["objects"] or query == "gripper"):
            return scene_object(query)
        result = run_tree("parse_query_obj", nested_code("parse_query_obj", query), want_return=True)
        if not isinstance(result, SceneObject):
            raise SandboxFault("parse_query_obj's code did not return a scene object")
        return result

    def composer(query):
        run_tree("composer", nested_code("composer", query), want_return=False)

    def make_map_lmp(kind):
        lmp = f"get_{kind}_map"

        def get_map(query):
            return ValueMapFunction(lmp, nested_code(lmp, query), query)
        get_map.__name__ = lmp
        return get_map

    def make_empty(kind):
        def get_empty():
            return vm.empty_map(kind)
        return get_empty

    def workspace():
        return vm.Workspace(tuple(state["scene"]["workspace"]["low"]),
                            tuple(state["scene"]["workspace"]["high"]))

    def set_voxel_by_radius(voxel_map, position, radius_cm, value):
        # The radius is in centimetres, as the queries say ("1cm around the mug"): the
        # default model garbled "cm2index(1, 'x')" next to "1cm" in the query.
        try:
            radius = workspace().cm_to_voxels(float(radius_cm))
            return vm.set_voxel_by_radius(voxel_map, position, radius, value)
        except (TypeError, ValueError) as e:
            raise SandboxFault(f"set_voxel_by_radius: {e}") from None

    def cm2index(cm, axis="x"):
        if axis not in ("x", "y", "z"):
            raise SandboxFault("cm2index's axis is 'x', 'y' or 'z'")
        return int(round(workspace().cm_to_voxels(float(cm), axis)))

    def execute(movable, affordance_map=None, avoidance_map=None, gripper_map=None,
                rotation_map=None, velocity_map=None):
        if not isinstance(movable, SceneObject):
            raise SandboxFault("execute's first argument is the movable from parse_query_obj")
        given = {"affordance": affordance_map, "avoidance": avoidance_map,
                 "gripper": gripper_map, "rotation": rotation_map, "velocity": velocity_map}
        if affordance_map is None:
            raise SandboxFault("execute needs an affordance_map (where to go)")
        maps = {}
        for kind, value in given.items():
            if value is None:
                continue
            if isinstance(value, ValueMapFunction):
                value = value()
            try:
                maps[kind] = vm.validate_map(kind, value)
            except ValueError as e:
                raise SandboxFault(str(e)) from None
        reply, reply_arrays = rpc({"op": "execute", "movable": movable.name}, maps)
        state["scene"] = reply["scene"]
        return None

    all_functions = {
        "detect": detect, "parse_query_obj": parse_query_obj, "composer": composer,
        "execute": execute, "set_voxel_by_radius": set_voxel_by_radius, "cm2index": cm2index,
    }
    for kind in vm.MAP_KINDS:
        all_functions[f"get_{kind}_map"] = make_map_lmp(kind)
        all_functions[f"get_empty_{kind}_map"] = make_empty(kind)

    def run_tree(lmp, tree, want_return):
        policy = policies[lmp]
        namespace: dict[str, Any] = {"__builtins__": safe_builtins}
        for name in policy.functions:
            if name in all_functions:
                namespace[name] = all_functions[name]
        exec(compile(tree, f"<lmp:{lmp}>", "exec"), namespace)  # tree passed parse_checked
        if want_return:
            if "ret_val" not in namespace:
                raise SandboxFault(f"{lmp}'s code did not set ret_val")
            return namespace["ret_val"]
        return None

    # ------------------------------------------------------------------ main loop
    write_frame(frame_out, {"op": "initialized"})
    while True:
        header, _ = read_frame(frame_in)
        op = header.get("op")
        if op == "exit":
            return 0
        if op != "run":
            write_frame(frame_out, {"op": "done", "ok": False, "kind": "protocol",
                                    "error": f"unknown op {op!r}"})
            continue
        lmp = header.get("lmp")
        try:
            if lmp not in policies:
                raise SandboxFault(f"unknown LMP {lmp!r}")
            tree = parse_checked(header["code"], policies[lmp].with_scene(state["scene"]["objects"]),
                                 filename=f"<lmp:{lmp}>")
            run_tree(lmp, tree, want_return=False)
            write_frame(frame_out, {"op": "done", "ok": True})
        except CodeRejected as e:
            write_frame(frame_out, {"op": "done", "ok": False, "kind": "rejected", "error": str(e)})
        except MemoryError:
            write_frame(frame_out, {"op": "done", "ok": False, "kind": "memory",
                                    "error": "the code ran out of its memory limit"})
        except RecursionError:
            write_frame(frame_out, {"op": "done", "ok": False, "kind": "runtime",
                                    "error": "RecursionError"})
        except Exception as e:  # the code's own error: report it with its LMP line
            where = ""
            for frame in traceback.extract_tb(e.__traceback__):
                if frame.filename.startswith("<lmp:"):
                    where = f" ({frame.filename[1:-1]} line {frame.lineno})"
            kind = "api" if isinstance(e, SandboxFault) else "runtime"
            write_frame(frame_out, {"op": "done", "ok": False, "kind": kind,
                                    "error": f"{type(e).__name__}: {e}{where}"[:2000]})


if __name__ == "__main__":
    sys.exit(main())
