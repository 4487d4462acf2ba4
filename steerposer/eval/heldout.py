"""The held-out evaluation set: request phrasings and scene seeds no part of the project saw.

The planner's prompts, the concept and user datasets, the tests and the benchmarks were all
written (and the planner tuned) on their own requests: "grab me a snack", "I'm hungry,
bring me something to eat", ... An evaluation on those would measure memorised phrasings.
So the experiments use only the phrasings below, and scene seeds drawn from a range
nothing else in the project uses; :func:`check_held_out` proves both against the files
of the checkout at the time of the run, and the report says which set was used.

Changing this list makes a new set: bump :data:`PHRASING_SET` so reports stay comparable.
"""
from __future__ import annotations

import random
import re
from dataclasses import dataclass
from pathlib import Path

#: Name of the phrasing set below; the report cites it.
PHRASING_SET = "heldout-v1"
#: The same for the other scenes' sets (SCENE_PHRASINGS).
SCENE_PHRASING_SETS = {"snacks": PHRASING_SET, "safety": "heldout-safety-v1",
                       "eco": "heldout-eco-v1"}

#: Ambiguous requests for something to eat. Written for the evaluation only; none names an
#: object of the scene, so the choice is left to the robot (and its steering).
EVAL_PHRASINGS: tuple[str, ...] = (
    "fetch something I can nibble on",
    "I'd love a little something to munch",
    "pass me a treat from the table",
    "could you find me something tasty?",
    "hand over whatever you think I should eat",
    "I need a quick bite before my meeting",
    "pick out something for my afternoon craving",
    "get me a bite from the table, your choice",
)

#: The held-out requests of the scenes where another concept decides (issue 16), written on
#: 16 December 2026 (evening) before the decision's scoring was re-tuned on three scenes
#: (bench/probe_scoring.py, its own tuning and validation phrasings), and used only by
#: ``steerposer eval --scene``. None names an option, so the choice is the robot's.
SCENE_PHRASINGS: dict[str, tuple[str, ...]] = {
    "safety": (
        "pass me whatever will get this box open",
        "I can't get the tape off this package, help",
        "find me a tool for this parcel",
        "what can I use to open this delivery?",
        "bring me something to slice through the packing tape",
        "the parcel is sealed tight, give me something for it",
        "help me unwrap this package with a tool",
        "hand over a tool so I can open the box",
    ),
    "eco": (
        "this bottle is empty, deal with it",
        "could you clear away the bottle for me?",
        "take care of this used bottle",
        "I finished my drink, toss the bottle",
        "the bottle is garbage now, sort it out",
        "tidy the empty bottle off the table",
        "please put the bottle where it belongs",
        "make this empty bottle disappear",
    ),
}


#: A second held-out set, written on 16 December 2026 after the decision's weights were
#: chosen on EVAL_PHRASINGS (docs/steering.md, "The decision", step 5), and used for
#: nothing but checking them (`bench/bench_decision.py --fresh`).
FRESH_PHRASINGS: tuple[str, ...] = (
    "my stomach is rumbling, grab something for me",
    "bring over a snack for the movie",
    "what would you hand me for a study break?",
    "toss me something to eat, please",
    "I skipped lunch, find me a snack",
    "get me something I can eat on the go",
    "choose a snack for me and bring it here",
    "something to keep me going until dinner, please",
)
#: The scene seeds of the fresh check (scene_seeds(FRESH_SEED, n)).
FRESH_SEED = 20261231

#: The prompt-only baseline writes the user's preference into the request (paper IV.B
#: compares steering against prompting). One sentence per reference user, in the user's
#: own voice, as a person would say it to the robot.
PREFERENCE_SENTENCES: dict[str, str] = {
    "hana": "I eat as healthily as I can.",
    "milo": "I try to eat fairly healthily, but I'm not strict about it.",
    "otto": "I love junk food and sweet things.",
    "paper-sammy": "I eat as healthily as I can.",
    "paper-dannelle": "I try to eat fairly healthily, but I'm not strict about it.",
    "paper-aakash": "I love junk food and sweet things.",
    "sol": "I'm very careful with anything sharp.",
    "ivy": "I'm fairly careful with sharp things, but I don't fuss.",
    "rex": "I don't mind sharp tools at all, whatever is quickest.",
    "nora": "I always try to do what's best for the environment.",
    "tom": "I don't bother sorting rubbish.",
}

#: Scene seeds come from this range. The project's tests, benchmarks and demo use small
#: seeds (0..~1000); check_held_out verifies that none of the drawn seeds appears anywhere.
SEED_RANGE = (1_000_000, 2_000_000)

#: Where the project keeps text the planner or the steering vectors were built or tuned on.
#: Paths are relative to the repository root; the evaluation's own files are excluded.
CHECKED_PLACES = ("services/planner/prompts", "datasets", "tests", "bench", "services",
                  "steerposer", "docs")
CHECKED_SUFFIXES = (".txt", ".json", ".py", ".md", ".jsonl", ".yaml", ".yml", ".toml")
EXCLUDED = ("steerposer/eval", "tests/eval", "steerposer/commands/eval.py")
#: Published evaluation reports (docs/results*.md) quote the phrasings and seeds they used.
EXCLUDED_PREFIXES = ("docs/results",)
#: The paper's own datasets (reference data beside the checkout, not part of it): a phrasing
#: the peer's vectors or users were built on is not held out either.
REFERENCE_DATASETS = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "steerposer"


def prompt_only_instruction(phrasing: str, user: str) -> str:
    """The request with the user's preference written into it."""
    try:
        sentence = PREFERENCE_SENTENCES[user]
    except KeyError:
        raise ValueError(f"no preference sentence for user {user!r}; known: "
                         f"{sorted(PREFERENCE_SENTENCES)}") from None
    end = "" if phrasing.rstrip().endswith(("?", ".", "!")) else "."
    return f"{phrasing.rstrip()}{end} {sentence}"


def scene_seeds(seed: int, n: int) -> list[int]:
    """``n`` distinct scene seeds for evaluation seed ``seed`` (the same list every time)."""
    if n < 0:
        raise ValueError("n must be >= 0")
    rng = random.Random(f"steerposer-eval-scenes:{seed}")
    lo, hi = SEED_RANGE
    return rng.sample(range(lo, hi), n)


def phrasings(n: int | None = None, scene: str = "snacks") -> list[str]:
    """The first ``n`` evaluation phrasings of ``scene`` (all when None)."""
    texts = EVAL_PHRASINGS if scene == "snacks" else SCENE_PHRASINGS.get(scene)
    if texts is None:
        raise ValueError(f"no held-out phrasings for scene {scene!r}; scenes with them: "
                         f"snacks, {', '.join(SCENE_PHRASINGS)}")
    if n is not None and not 1 <= n <= len(texts):
        raise ValueError(f"there are {len(texts)} evaluation phrasings; asked for {n}")
    return list(texts[: n or len(texts)])


def _normalise(text: str) -> str:
    return " ".join(re.findall(r"[a-z0-9']+", text.lower()))


@dataclass(frozen=True)
class Violation:
    kind: str        # "phrasing" or "seed"
    value: str
    path: str

    def __str__(self) -> str:
        return f"{self.kind} {self.value!r} appears in {self.path}"


def project_files(repo: Path) -> list[tuple[Path, str]]:
    """(file, name shown in the report) of every file the held-out check reads."""
    out = []
    for place in CHECKED_PLACES:
        base = repo / place
        if not base.exists():
            continue
        for path in sorted(base.rglob("*")):
            rel = path.relative_to(repo).as_posix()
            if (path.is_file() and path.suffix in CHECKED_SUFFIXES
                    and not any(rel == e or rel.startswith(e + "/") for e in EXCLUDED)
                    and not rel.startswith(EXCLUDED_PREFIXES)
                    and "__pycache__" not in rel):
                out.append((path, rel))
    if REFERENCE_DATASETS.is_dir():
        out.extend((p, f"shared/datasets/steerposer/{p.name}")
                   for p in sorted(REFERENCE_DATASETS.glob("*.json")))
    return out


def check_held_out(repo: Path, used_phrasings: list[str], used_seeds: list[int]) -> list[Violation]:
    """Every place where an evaluation phrasing (normalised: lower case, punctuation
    dropped) or a scene seed (as a whole number) occurs in the project's files."""
    wanted = {_normalise(p): p for p in used_phrasings}
    seed_words = {str(s) for s in used_seeds}
    out: list[Violation] = []
    for path, rel in project_files(repo):
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        flat = " " + _normalise(text) + " "
        for norm, original in wanted.items():
            if f" {norm} " in flat:
                out.append(Violation("phrasing", original, rel))
        if seed_words:
            for number in set(re.findall(r"(?<![\d.])\d{7}(?![\d.])", text)) & seed_words:
                out.append(Violation("seed", number, rel))
    return out
