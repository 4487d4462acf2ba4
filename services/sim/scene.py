"""Scenes are data: a JSON file lists the objects and where they may be placed.

A scene file (see ``services/sim/scenes/snacks.json``)::

    {
      "name": "snacks",
      "description": "...",
      "placement": {"x": [0.38, 0.62], "y": [-0.22, 0.22], "yaw": [-3.1416, 3.1416],
                    "min_gap": 0.05},
      "objects": [
        {"name": "apple", "shape": "sphere", "size": [0.066, 0.066, 0.066],
         "colour": [0.8, 0.1, 0.1, 1.0], "mass": 0.12,
         "attributes": {"healthiness": 0.95}}
      ]
    }

``size`` is always the object's own bounding-box extents (x, y, z); a sphere has three
equal extents, a cylinder or capsule equal x and y (the diameter). :func:`sample_placements`
turns a seed into poses that never overlap, the same poses for the same seed;
:func:`listing_order` turns it into the order in which a reset lists the objects.
"""
from __future__ import annotations

import json
import math
import random
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from pydantic import Field, ValidationError, model_validator

from schemas.events import StrictModel, describe_validation_error
from schemas.sim import OBJECT_NAME_PATTERN, RESERVED_NAMES, SceneObject, SceneTask, task_options

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
DEFAULT_SCENE = "snacks"

#: The Panda's fingers open to 2 x 4 cm; a top-down grasp needs one horizontal extent
#: below this (with a few millimetres to spare).
GRIPPER_MAX_OPENING = 0.08
#: Wall and floor thickness of a receptacle (an open box built of five slabs).
RECEPTACLE_WALL = 0.008


class SceneError(ValueError):
    """A scene that cannot be loaded; ``str()`` says which file and what is wrong."""


class ObjectSpec(StrictModel):
    name: str = Field(pattern=OBJECT_NAME_PATTERN)
    shape: str = Field(pattern=r"^(box|cylinder|sphere|capsule)$")
    size: tuple[float, float, float]
    colour: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    mass: float = Field(default=0.1, gt=0, le=5.0)
    #: Sliding friction of the object's surface (PyBullet ``lateralFriction``).
    friction: float = Field(default=1.0, gt=0, le=5.0)
    attributes: dict[str, float | int | bool | str] = Field(default_factory=dict)
    #: An open box (``shape`` "box", ``size`` its outside) that objects can be dropped
    #: into; always fixed to the table.
    receptacle: bool = False
    #: Fixed to the table: the physics gives it no mass, the robot cannot move it.
    fixed: bool = False
    #: A pinned pose (x, y, yaw) instead of one sampled from the seed: receptacles stand
    #: where the scene puts them; the other objects are placed around them.
    at: tuple[float, float, float] | None = None

    @model_validator(mode="after")
    def _size_fits_shape(self) -> ObjectSpec:
        sx, sy, sz = self.size
        if not all(math.isfinite(s) and 0.005 <= s <= 0.5 for s in self.size):
            raise ValueError(f"{self.name}: every size must be between 0.005 and 0.5 m")
        if self.shape == "sphere" and not (sx == sy == sz):
            raise ValueError(f"{self.name}: a sphere's size has three equal extents")
        if self.shape in ("cylinder", "capsule") and sx != sy:
            raise ValueError(f"{self.name}: a {self.shape}'s x and y size are its diameter")
        if self.shape == "capsule" and sz < sx:
            raise ValueError(f"{self.name}: a capsule's length (z) includes its caps, >= diameter")
        if not all(0.0 <= c <= 1.0 for c in self.colour):
            raise ValueError(f"{self.name}: colour components are RGBA in [0, 1]")
        if self.name in RESERVED_NAMES:
            raise ValueError(f"{self.name!r} is reserved for the sim itself")
        if self.receptacle:
            if self.shape != "box":
                raise ValueError(f"{self.name}: a receptacle is an open box (shape 'box')")
            if min(sx, sy) < 4 * RECEPTACLE_WALL or sz < 2 * RECEPTACLE_WALL:
                raise ValueError(f"{self.name}: a receptacle needs room inside its walls")
        if self.at is not None and not all(math.isfinite(v) for v in self.at):
            raise ValueError(f"{self.name}: 'at' is a finite (x, y, yaw)")
        return self

    @property
    def is_fixed(self) -> bool:
        return self.fixed or self.receptacle
    @property
    def footprint_radius(self) -> float:
        """Radius of the circle holding the object's footprint at any yaw."""
        return 0.5 * math.hypot(self.size[0], self.size[1])

    def describe(self) -> SceneObject:
        return SceneObject(name=self.name, shape=self.shape, size=self.size,
                           colour=self.colour, mass=self.mass, attributes=dict(self.attributes),
                           receptacle=self.receptacle, fixed=self.is_fixed)


class PlacementSpec(StrictModel):
    """Where object centres may land on the table (world x, y), and their yaw range."""

    x: tuple[float, float] = (0.38, 0.62)
    y: tuple[float, float] = (-0.22, 0.22)
    yaw: tuple[float, float] = (-math.pi, math.pi)
    #: Minimum clearance between two objects' footprint circles, metres.
    min_gap: float = Field(default=0.05, ge=0.0, le=0.5)

    @model_validator(mode="after")
    def _ranges_are_ordered(self) -> PlacementSpec:
        for label, (lo, hi) in (("x", self.x), ("y", self.y), ("yaw", self.yaw)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"placement.{label} must be [low, high] with low <= high")
        return self


class SceneSpec(StrictModel):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
    description: str = ""
    placement: PlacementSpec = Field(default_factory=PlacementSpec)
    objects: list[ObjectSpec] = Field(min_length=1, max_length=32)
    #: What a request here is about (schemas.sim.SceneTask); None: grasp any object, the
    #: concepts being whatever numeric attributes the objects carry.
    task: SceneTask | None = None

    @model_validator(mode="after")
    def _names_are_unique(self) -> SceneSpec:
        names = [o.name for o in self.objects]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"object names must be unique; repeated: {dupes}")
        if self.task is not None:
            check_task(self.task, self.objects)
        return self

    def object(self, name: str) -> ObjectSpec:
        for spec in self.objects:
            if spec.name == name:
                return spec
        raise KeyError(name)


def check_task(task: SceneTask, objects: list[ObjectSpec]) -> None:
    """Raise ValueError unless every option of ``task``'s decision carries its concept as
    a number in 0..1 (and a put-into task has its movable and receptacles)."""
    by_name = {o.name: o for o in objects}
    if task.kind == "put_into":
        if task.movable is None:
            raise ValueError("task: a put_into task names its 'movable' (the object to put)")
        movable = by_name.get(task.movable)
        if movable is None:
            raise ValueError(f"task.movable {task.movable!r} is not an object of the scene "
                             f"(objects: {', '.join(by_name)})")
        if movable.is_fixed:
            raise ValueError(f"task.movable {task.movable!r} is fixed: it cannot be moved")
    elif task.movable is not None:
        raise ValueError("task.movable belongs to put_into tasks only")
    if task.requires is not None:
        if task.kind != "grasp":
            raise ValueError("task.requires belongs to grasp tasks only")
        missing = [o.name for o in objects if not o.is_fixed
                   and not isinstance(o.attributes.get(task.requires), bool)]
        if missing:
            raise ValueError(f"task.requires {task.requires!r}: objects {missing} do not say "
                             f"whether they can do the job (attribute {task.requires!r}: "
                             "true or false on every graspable object)")
    options = task_options(task, [o.describe() for o in objects])
    if not options:
        what = ("receptacles" if task.kind == "put_into" else
                f"graspable objects with {task.requires} true" if task.requires
                else "graspable objects")
        raise ValueError(f"task: the scene has no {what} to choose among")
    for name in options:
        value = by_name[name].attributes.get(task.concept)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"object {name!r} has no {task.concept!r} attribute; every option "
                             f"of the task's decision needs one (a number 0..1)")
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"object {name!r}: {task.concept} is {value}, outside 0..1")


SCENE_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,63}$")


def scene_dirs(extra: Iterable[Path] = ()) -> list[Path]:
    """Where scene names are looked up: the shipped scenes first, then ``extra``."""
    return [SCENES_DIR, *[Path(d) for d in extra]]


def list_scenes(extra_dirs: Iterable[Path] = ()) -> list[str]:
    """Names of the scenes shipped with the sim (and in ``extra_dirs``)."""
    return sorted({p.stem for d in scene_dirs(extra_dirs) if d.is_dir() for p in d.glob("*.json")})


def is_scene_name(text: str) -> bool:
    return bool(SCENE_NAME_PATTERN.match(text))


def load_scene(name_or_path: str | Path | None = None,
               extra_dirs: Iterable[Path] = ()) -> SceneSpec:
    """Load a scene by name (shipped, or a ``<name>.json`` in ``extra_dirs``) or by path."""
    key = str(name_or_path or DEFAULT_SCENE)
    if is_scene_name(key):
        for directory in scene_dirs(extra_dirs):
            path = directory / f"{key}.json"
            if path.is_file():
                break
        else:
            raise SceneError(f"unknown scene {key!r}; known scenes: "
                             f"{', '.join(list_scenes(extra_dirs))} (or give the path of a "
                             "scene .json file)")
    else:
        path = Path(key)
        if not path.is_file():
            raise SceneError(f"scene file {path} does not exist")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(f"scene file {path} is not readable JSON: {e}") from None
    try:
        return SceneSpec.model_validate(data)
    except ValidationError as e:
        raise SceneError(f"scene file {path}: {describe_validation_error(e)}") from None


def receptacle_slabs(spec: ObjectSpec) -> list[tuple[tuple[float, float, float],
                                                     tuple[float, float, float]]]:
    """(centre, half extents) of a receptacle's floor and four walls, in its own frame
    (origin at the box's centre): what the physics, the cameras and the recording show."""
    hx, hy, hz = (v / 2 for v in spec.size)
    w = RECEPTACLE_WALL / 2
    return [((0.0, 0.0, -hz + w), (hx, hy, w)),
            ((hx - w, 0.0, 0.0), (w, hy, hz)), ((-hx + w, 0.0, 0.0), (w, hy, hz)),
            ((0.0, hy - w, 0.0), (hx - 2 * w, w, hz)), ((0.0, -hy + w, 0.0), (hx - 2 * w, w, hz))]


class Placement(StrictModel):
    name: str
    x: float
    y: float
    yaw: float


def sample_placements(scene: SceneSpec, seed: int, max_tries: int = 2000,
                      restarts: int = 50) -> list[Placement]:
    """Non-overlapping poses for the scene's objects, a pure function of ``seed``.

    Rejection sampling of footprint circles (radius + ``min_gap``) in the placement
    region; objects are placed largest first so crowded scenes still fit. Objects placed
    early can leave no room for a later one (kitchen.json at seed 483 did): the whole
    placement is then drawn again from the same generator, up to ``restarts`` times, so
    every seed that placed before places the same. Raises :class:`SceneError` when the
    region cannot hold the objects.
    """
    rng = np.random.default_rng(seed)
    region = scene.placement
    pinned: dict[int, Placement] = {}
    for index, spec in enumerate(scene.objects):
        if spec.at is not None:   # pinned (receptacles): the others go around them
            pinned[index] = Placement(name=spec.name, x=spec.at[0], y=spec.at[1], yaw=spec.at[2])
    order = sorted((i for i in range(len(scene.objects)) if i not in pinned),
                   key=lambda i: -scene.objects[i].footprint_radius)
    stuck = ""
    for _attempt in range(restarts + 1):
        placed = dict(pinned)
        for index in order:
            spec = scene.objects[index]
            for _ in range(max_tries):
                x = float(rng.uniform(*region.x))
                y = float(rng.uniform(*region.y))
                clear = all(
                    math.hypot(x - other.x, y - other.y)
                    >= spec.footprint_radius + scene.objects[j].footprint_radius + region.min_gap
                    for j, other in placed.items())
                if clear:
                    yaw = float(rng.uniform(*region.yaw))
                    placed[index] = Placement(name=spec.name, x=x, y=y, yaw=yaw)
                    break
            else:
                stuck = spec.name
                break
        else:
            return [placed[i] for i in range(len(scene.objects))]
    raise SceneError(f"scene {scene.name!r}: no room for {stuck!r} after {max_tries} tries "
                     f"(and {restarts} fresh starts) with seed {seed}; widen placement or "
                     "lower min_gap")


def listing_order(scene: SceneSpec, seed: int, shuffle: bool = True) -> list[str]:
    """The order in which a reset lists the scene's objects: a shuffle that is a pure
    function of the scene's name and ``seed`` (the file's order when ``shuffle`` is off).

    A language model choosing among the listed objects favours the first one, so a fixed
    order would decide for it. ``random.Random`` seeded with a string is the same in every
    process and run (it hashes the string with SHA-512, not with ``hash()``). Only the
    listing changes: :func:`sample_placements` gives every object the same pose either way.
    """
    names = [o.name for o in scene.objects]
    if shuffle:
        random.Random(f"{scene.name}:{seed}").shuffle(names)
    return names
