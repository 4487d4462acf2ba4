"""A concept's reference scale: what turns a user's rated texts into an alpha in the
decision's own units.

The paper's formula (alpha.py) gives a bounded score of the projections, not an alpha
that the decision responds to in kind: the very healthy users' text alphas (+0.8) fell
in the decision's granola band (docs/steering.md). Rated texts do say one thing directly:
the user's **level** on the concept, the probability that an interaction they liked lies
further along the concept than one they disliked (alpha.concept_level, in [0, 1]).

A reference file (``datasets/concepts/<concept>.reference.json``) names a request and
objects with their level on the same 0..1 scale as the scene attributes. The planner gives
the decision's curve on it (recorded as ReferenceCurveComputed); the user's alpha is the
grid point where the decision best picks the reference object nearest their level, of
those it picks at some alpha (episode_alpha.search_alpha, as if they had liked that
object there). So a user who
likes the healthier text nine times in ten gets the alpha at which the robot brings the
apple, one who does two times in three the granola's.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

REFERENCES_DIR = Path(__file__).resolve().parents[2] / "datasets" / "concepts"


class ReferenceError(ValueError):
    """A reference file that cannot be used (the message says which and why)."""


@dataclass(frozen=True)
class Reference:
    concept: str
    instruction: str
    #: object -> level on the concept (0..1), in the order the file lists them
    levels: dict[str, float]
    #: digest of the file's content: a recorded curve is for this reference only
    reference_id: str

    def nearest(self, level: float, among: set[str] | None = None) -> str:
        """The object whose level is nearest ``level`` (ties: the first listed), of
        ``among`` when given (and any of them is in the reference)."""
        names = [o for o in self.levels if among is None or o in among] or list(self.levels)
        return min(names, key=lambda o: abs(self.levels[o] - level))


def load_reference(path: Path) -> Reference:
    try:
        raw = path.read_bytes()
        data = json.loads(raw)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReferenceError(f"{path}: {e}") from None
    if not isinstance(data, dict):
        raise ReferenceError(f"{path}: expected an object")
    unknown = set(data) - {"concept", "about", "instruction", "objects"}
    if unknown:
        raise ReferenceError(f"{path}: unknown fields {sorted(unknown)}")
    concept, instruction, objects = data.get("concept"), data.get("instruction"), data.get("objects")
    if not isinstance(concept, str) or not concept:
        raise ReferenceError(f"{path}: 'concept' must be a non-empty string")
    if not isinstance(instruction, str) or not instruction.strip():
        raise ReferenceError(f"{path}: 'instruction' must be a non-empty string")
    if not isinstance(objects, dict) or len(objects) < 2:
        raise ReferenceError(f"{path}: 'objects' must map at least two objects to levels")
    for name, level in objects.items():
        if not name.strip() or isinstance(level, bool) or not isinstance(level, (int, float)) \
                or not 0.0 <= level <= 1.0:
            raise ReferenceError(f"{path}: object {name!r} needs a level in [0, 1], not {level!r}")
    return Reference(concept, instruction.strip(), {k: float(v) for k, v in objects.items()},
                     hashlib.sha256(raw).hexdigest()[:16])


def load_references(directory: Path = REFERENCES_DIR) -> tuple[dict[str, Reference], list[str]]:
    """Every ``<concept>.reference.json`` in ``directory``: (concept -> reference, the
    problems of files that could not be used)."""
    out: dict[str, Reference] = {}
    problems: list[str] = []
    for path in sorted(Path(directory).glob("*.reference.json")):
        try:
            ref = load_reference(path)
        except ReferenceError as e:
            problems.append(str(e))
            continue
        if path.name != f"{ref.concept}.reference.json":
            problems.append(f"{path}: names concept {ref.concept!r}; the file name must match")
            continue
        out[ref.concept] = ref
    return out, problems
