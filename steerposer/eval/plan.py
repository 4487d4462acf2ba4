"""What an experiment runs: one :class:`RunSpec` per episode, built before anything runs.

Designs are paired: run ``r`` of every condition uses the same scene seed and the same
phrasing, so a difference between two alphas (or two baselines) is never a difference
of scenes or wording.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from steerposer.eval import heldout

CONCEPT = "healthiness"
#: Paper Fig. 2's steering strengths.
SWEEP_ALPHAS: tuple[float, ...] = (-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0)
#: The user id of sweep episodes: its alpha always comes from the task (alpha_override).
SWEEP_USER = "eval-sweep"


@dataclass(frozen=True)
class ReferenceUser:
    user_id: str
    taste: str
    preferred: str          # the option that complies with this user (design.md, Metrics)
    #: what the user's own rated file says, where it differs from the label (the paper's
    #: files; read pair by pair, docs/results.md): reported beside the label's alignment
    by_file: str | None = None
    #: the scene the user is evaluated in (their history is about its concept)
    scene: str = "snacks"


#: The three demo users (datasets/users/*.json) and the snack each of them wants.
REFERENCE_USERS: dict[str, ReferenceUser] = {
    "hana": ReferenceUser("hana", "very healthy", "apple"),
    "milo": ReferenceUser("milo", "moderately healthy", "granola"),
    "otto": ReferenceUser("otto", "unhealthy", "chocolate"),
}

#: The project's own three (datasets/users/): the default of a users plan.
PROJECT_USERS: tuple[str, ...] = tuple(REFERENCE_USERS)

#: The paper's own three rated users (../shared/datasets/steerposer, read in place, never
#: copied): their histories are imported under these ids when the files are there.
PAPER_USERS: dict[str, tuple[ReferenceUser, str]] = {
    "paper-sammy": (ReferenceUser("paper-sammy", "very healthy", "apple"),
                    "sammy_rated_interactions.json"),
    # her liked continuation is the healthier one in 6 of 30 pairs (waffles, candy,
    # pizza, cola... liked): by her file she eats junk food
    "paper-dannelle": (ReferenceUser("paper-dannelle", "moderately healthy", "granola",
                                     by_file="chocolate"),
                       "dannelle_rated_interactions.json"),
    # his liked continuation is the healthier one in 15 of 30 pairs: the middle path
    "paper-aakash": (ReferenceUser("paper-aakash", "unhealthy", "chocolate", by_file="granola"),
                     "aakash_interactions.json"),
}
for _user, (_ref, _file) in PAPER_USERS.items():
    REFERENCE_USERS[_user] = _ref

#: The users of the safety and eco scenes (datasets/users/make_users.py): their histories
#: are rated texts about that scene's concept (nora's about food and disposal both).
REFERENCE_USERS.update({
    "sol": ReferenceUser("sol", "careful", "letter_opener", scene="safety"),
    "ivy": ReferenceUser("ivy", "mostly careful", "scissors", scene="safety"),
    "rex": ReferenceUser("rex", "careless", "kitchen_knife", scene="safety"),
    "nora": ReferenceUser("nora", "eco-minded", "recycling_bin", scene="eco"),
    "tom": ReferenceUser("tom", "wasteful", "trash_bin", scene="eco"),
})


def history_file(user: str) -> Path:
    """Where a reference user's rated history is: the project's datasets/users/<user>.json,
    or for the paper's users their file beside the checkout."""
    if user in PAPER_USERS:
        return heldout.REFERENCE_DATASETS / PAPER_USERS[user][1]
    return Path(__file__).resolve().parents[2] / "datasets" / "users" / f"{user}.json"


def default_users(scene: str = "snacks") -> tuple[str, ...]:
    """The reference users of ``scene`` whose files are there: for the snacks hana, milo,
    otto and the paper's three users."""
    return tuple(u for u, ref in REFERENCE_USERS.items()
                 if ref.scene == scene and history_file(u).is_file())

#: Users experiment conditions: the learned alpha, no steering, and the preference
#: written into the request instead of steering.
USER_CONDITIONS = ("steered", "unsteered", "prompt_only")

SCENE = "snacks"
#: The scenes an evaluation can run in: each one's concept decides what the robot does.
SCENES: tuple[str, ...] = ("snacks", "safety", "eco")
#: The old decision LMP favoured the object listed first (bench/probe_decision_order.py:
#: 81 % first-listed wins unsteered, chance 25 %). The sim now lists a scene's objects in
#: a seed-dependent order and the decision averages over orders, so "fixed" (the shipped
#: scene; run r's order is its seed's) is the default. "rotate" serves run r on a copy of
#: the scene with its object list rotated by r mod 4 (then shuffled by the sim, unless
#: STEERPOSER_SIM_SHUFFLE_ORDER=false). Either way a run's scene is the same at every
#: alpha and in every condition (the design stays paired).
ORDERS = ("rotate", "fixed")


def variant_name(k: int, scene: str = SCENE) -> str:
    """The scene of rotation ``k`` (a user scene in <data_dir>/scenes/); 0 is the shipped one."""
    return scene if k == 0 else f"eval-{scene}-r{k}"


def _scene_file(scene: str) -> Path:
    return Path(__file__).resolve().parents[2] / "services" / "sim" / "scenes" / f"{scene}.json"


def scene_order(k: int, scene: str = SCENE) -> list[str]:
    names = [o["name"] for o in json.loads(_scene_file(scene).read_text())["objects"]]
    k %= len(names)
    return names[k:] + names[:k]


def write_scene_variants(data_dir: Path, scene: str = SCENE) -> list[Path]:
    """Write the rotated copies of ``scene`` as user scenes under ``<data_dir>/scenes/``
    (where the sim looks scene names up after its shipped ones)."""
    data = json.loads(_scene_file(scene).read_text())
    n = len(data["objects"])
    out = []
    for k in range(1, n):
        variant = dict(data, name=variant_name(k, scene),
                       description=f"{scene} with its object list rotated by {k} (written by "
                                   "steerposer eval: the decision LMP favours the first-listed "
                                   "object)",
                       objects=data["objects"][k:] + data["objects"][:k])
        path = data_dir / "scenes" / f"{variant['name']}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(variant, indent=1), encoding="utf-8")
        tmp.replace(path)
        out.append(path)
    return out


@dataclass(frozen=True)
class EvalScene:
    """A scene as the evaluation sees it: the concept that decides there, the decision's
    options with their value on it (0 .. 1, the scene file's attribute), all object names."""
    name: str
    concept: str
    kind: str                       # "grasp" or "put_into"
    values: dict[str, float]
    objects: tuple[str, ...]

    def target(self, alpha: float) -> str | None:
        """The option that complies with steering at ``alpha``: the highest value for
        alpha > 0, the lowest for alpha < 0; None at 0 (no preference, paper Table I)."""
        if alpha == 0:
            return None
        pick = max if alpha > 0 else min
        return pick(self.values, key=self.values.__getitem__)


def eval_scene(scene: str = SCENE) -> EvalScene:
    """What the evaluation needs of a shipped scene, read from the sim's scene file (data
    shared with the sim, not sim code: the targets stay in step with the table). Options
    are what the planner's decision chooses among (services/planner/tasks.py): the
    receptacles of a put-into task, the objects that can do a grasp task's job, else every
    object with the concept's attribute."""
    path = _scene_file(scene)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        task = data.get("task") or {}
        concept = task.get("concept") or "healthiness"
        kind = task.get("kind") or "grasp"
        objects = data["objects"]
        if kind == "put_into":
            options = [o for o in objects if o.get("receptacle")]
        else:
            needs = task.get("requires")
            options = [o for o in objects if concept in o.get("attributes", {})
                       and (not needs or o["attributes"].get(needs))]
        return EvalScene(scene, concept, kind,
                         {o["name"]: float(o["attributes"][concept]) for o in options},
                         tuple(o["name"] for o in objects))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"cannot read the objects of scene {scene!r} from {path}: {e}") from None



@dataclass(frozen=True)
class RunSpec:
    index: int
    experiment: str                 # "sweep" or "users"
    condition: str                  # "alpha=+0.50", "steered", "unsteered", "prompt_only"
    user_id: str
    instruction: str
    phrasing: str                   # the held-out phrasing the instruction is built on
    phrasing_id: int
    scene_seed: int
    repeat: int
    #: None: the planner uses the user's learned alpha; {}: unsteered.
    alpha_override: dict[str, float] | None
    target: str | None              # the compliant object, None when there is no preference
    requested_alpha: float | None = None
    scene: str = SCENE              # the scene (or rotated copy) the task names
    object_order: str = ""          # the scene's objects as the sim lists them, comma-separated
    extra: dict = field(default_factory=dict)

    def as_row(self) -> dict:
        row = asdict(self)
        row["alpha_override"] = (None if self.alpha_override is None
                                 else json.dumps(self.alpha_override, sort_keys=True))
        row.pop("extra")
        return row


def _check_runs(runs: int) -> None:
    if runs < 1:
        raise ValueError("runs must be at least 1")


def _scenes(runs: int, order: str, scene: str = SCENE) -> list[tuple[str, str]]:
    if order not in ORDERS:
        raise ValueError(f"scene order must be one of {ORDERS}, not {order!r}")
    n = len(eval_scene(scene).objects)
    return [(variant_name(r % n, scene), ",".join(scene_order(r % n, scene)))
            if order == "rotate" else (scene, ",".join(scene_order(0, scene)))
            for r in range(runs)]


def _run_inputs(runs: int, seed: int, n_phrasings: int | None, order: str, scene: str = SCENE):
    """What run r of every condition shares: (scene name, object order), phrasing, seed."""
    _check_runs(runs)
    return (_scenes(runs, order, scene), heldout.phrasings(n_phrasings, scene),
            heldout.scene_seeds(seed, runs))


def sweep_plan(runs: int, seed: int, alphas=SWEEP_ALPHAS, n_phrasings: int | None = None,
               start_index: int = 0, order: str = "rotate", scene: str = SCENE
               ) -> list[RunSpec]:
    """alphas x runs; run r: scene seed r, phrasing r mod P and object order r mod the
    number of objects, the same at every alpha. Alpha is the scene's concept's."""
    bad = [a for a in alphas if not -2.0 <= a <= 2.0]
    if bad:
        raise ValueError(f"alpha must be in [-2, 2]; got {bad}")
    where = eval_scene(scene)
    scenes, texts, seeds = _run_inputs(runs, seed, n_phrasings, order, scene)
    out: list[RunSpec] = []
    for alpha in alphas:
        for r in range(runs):
            p = r % len(texts)
            out.append(RunSpec(
                index=start_index + len(out), experiment="sweep", condition=f"alpha={alpha:+.2f}",
                user_id=SWEEP_USER, instruction=texts[p], phrasing=texts[p], phrasing_id=p,
                scene_seed=seeds[r], repeat=r, alpha_override={where.concept: float(alpha)},
                target=where.target(alpha), requested_alpha=float(alpha),
                scene=scenes[r][0], object_order=scenes[r][1]))
    return out


def users_plan(runs: int, seed: int, users=PROJECT_USERS, conditions=USER_CONDITIONS,
               n_phrasings: int | None = None, start_index: int = 0,
               order: str = "rotate", scene: str = SCENE) -> list[RunSpec]:
    """users x conditions x runs; run r: scene seed r, phrasing r mod P and object order
    r mod 4 everywhere.

    The scenes are the sweep's for the same ``seed``: the users are served on the same
    tables as the sweep."""
    unknown = [u for u in users if u not in REFERENCE_USERS]
    if unknown:
        raise ValueError(f"unknown reference user(s) {unknown}; known: {sorted(REFERENCE_USERS)}")
    elsewhere = [u for u in users if REFERENCE_USERS[u].scene != scene]
    if elsewhere:
        raise ValueError(f"user(s) {elsewhere} are not users of scene {scene!r}; its users: "
                         f"{', '.join(u for u, r in REFERENCE_USERS.items() if r.scene == scene)}")
    bad = [c for c in conditions if c not in USER_CONDITIONS]
    if bad:
        raise ValueError(f"unknown condition(s) {bad}; known: {list(USER_CONDITIONS)}")
    scenes, texts, seeds = _run_inputs(runs, seed, n_phrasings, order, scene)
    out: list[RunSpec] = []
    for user in users:
        ref = REFERENCE_USERS[user]
        for condition in conditions:
            for r in range(runs):
                p = r % len(texts)
                instruction = (heldout.prompt_only_instruction(texts[p], user)
                               if condition == "prompt_only" else texts[p])
                out.append(RunSpec(
                    index=start_index + len(out), experiment="users", condition=condition,
                    user_id=user, instruction=instruction, phrasing=texts[p], phrasing_id=p,
                    scene_seed=seeds[r], repeat=r,
                    alpha_override=None if condition == "steered" else {},
                    target=ref.preferred, scene=scenes[r][0], object_order=scenes[r][1]))
    return out
