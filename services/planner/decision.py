"""The decision LMP's scoring: which scene object serves this request, steered.

The narrative prompt (``prompts/decision.txt``) ends "...and brought the user the"; each
object's score is the model's log-probability of its name there. These corrections make
that score follow the steering rather than the prompt's accidents (docs/steering.md,
"The decision", has the measurements behind each):

- **whole-word likelihood**: the sum of the name's token log-probabilities, not the mean
  per token. The mean favoured two-token names (" gran"+"ola": the second token is
  nearly certain, so the mean halves the first token's cost), which is why the old
  decision saturated at granola.
- **order debiasing** (PriDe-style, Zheng et al. 2024): the scene's objects are listed in
  every cyclic rotation, one batched forward pass, and each object's score is its mean
  over the rotations, so every object is listed first, second, ... once. Unsteered, the
  listed-first object won every time before.
- **contextual calibration** (Zhao et al. 2021, "Calibrate Before Use"): subtract, times
  ``calibration``, each object's unsteered score after content-free requests ("N/A",
  ...). That removes what the model thinks of a name whatever was asked (how common the
  word is after "the"), so the steered part and the request decide.
- **contrastive scoring**: subtract, times ``contrast``, each object's *unsteered* score
  for this same request and the same orders. What is left is the steering's change of
  each name plus a scaled-down prior: score = s_alpha - contrast * s_0 - calibration *
  content_free. Each request's own unsteered opinion of the names is what moved the
  in-between object's band from phrasing to phrasing (``SNACKS_SCORING``, the default
  tuned on the snacks alone).
- **the antisymmetric part** (the default, ``DEFAULT_SCORING``): of the steering's change
  keep only what flips sign with alpha, (s_alpha - s_-alpha) / 2. Any strong steering
  lifts some names whichever way it points (the rare "compost bin" gained with the eco
  vector, with its negative and with the healthiness vector alike, so the eco-minded
  user never got the recycling bin), and a steering's mirror is the control that cancels
  it. score = (1 - contrast) s_0 + gain * (s_alpha - s_-alpha) / 2, every cyclic order:
  measured on three scenes (bench/probe_scoring.py; docs/steering.md, "One scoring for
  every scene"). At alpha 0 the change is nothing and the model's own unsteered choice
  decides.

``scores(...)`` takes several steerings at once: the decision asks for one, the
calibrator's alpha search (``decision_curve``) for one per candidate alpha, all in one
``choose_batch``.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

from schemas.llm import ChooseBatchRequest, ChooseRow, Steering
from services.planner.llm_client import LanguageModel

#: Requests that ask for nothing in particular (Zhao et al. use "N/A", "" and "[MASK]";
#: an empty request would not parse as one here).
CONTENT_FREE_REQUESTS = ("N/A", "something", "anything at all")


@dataclass(frozen=True)
class DecisionScoring:
    #: list the objects in every cyclic rotation and average (False: the given order only)
    debias_order: bool = True
    #: weight of the content-free baseline subtracted from each score (0: none)
    calibration: float = 1.0
    content_free: tuple[str, ...] = CONTENT_FREE_REQUESTS
    #: "sum": whole-name log-probability; "mean": per token (the old decision's, kept to
    #: measure against)
    per_name: str = "sum"
    #: weight of the request's own unsteered score subtracted from each steered score
    #: (0: no contrast, no unsteered rows)
    contrast: float = 0.0
    #: how many evenly spaced cyclic orders to average over with ``debias_order`` (None:
    #: every rotation). The content-free baseline always uses every rotation.
    rotations: int | None = None
    #: weight of the part of the steering's change that flips sign with alpha,
    #: (s_alpha - s_-alpha) / 2, against the plain change s_alpha - s_0 (1 - this): in the
    #: antisymmetric part what any strong steering does to a name whichever way it points
    #: (lifting rare names, "compost bin" with every vector) cancels out. 0: plain only.
    antisymmetric: float = 0.0
    #: weight of the steering's change against the unsteered prior (1 - contrast) s_0
    gain: float = 1.0


#: The planner's default until 16 December 2026 (evening): tuned on the snacks alone.
SNACKS_SCORING = DecisionScoring(calibration=0.3, contrast=0.8, rotations=2)
#: The planner's default (docs/steering.md, "The decision" and "One scoring for every
#: scene": bench/probe_scoring.py on the snacks, safety and eco scenes).
DEFAULT_SCORING = DecisionScoring(calibration=0.0, contrast=0.9, rotations=None,
                                  antisymmetric=0.9, gain=10.0)


def split_template(template: str, request: str) -> tuple[str, str]:
    """(prefix with the request filled in, the rest with ``{objects}`` left open). The
    prefix is the same for every rotation and alpha, so llm_steer caches its KV once."""
    at = template.index("{objects}")
    return template[:at].format(request=request), template[at:]


def rotations(objects: list[str], debias: bool, count: int | None = None) -> list[list[str]]:
    """The cyclic orders of ``objects`` (``count`` of them, evenly spaced: 2 of 4 objects
    are the orders starting at positions 0 and 2), or the order given."""
    if not debias or len(objects) < 2:
        return [list(objects)]
    n = len(objects)
    count = min(count or n, n)
    starts = sorted({k * n // count for k in range(count)})
    return [objects[i:] + objects[:i] for i in starts]


def softmax(scores: dict[str, float], temperature: float = 1.0) -> dict[str, float]:
    top = max(scores.values())
    weights = {o: math.exp((s - top) / temperature) for o, s in scores.items()}
    total = sum(weights.values())
    return {o: w / total for o, w in weights.items()}


@dataclass
class DecisionScorer:
    llm: LanguageModel
    template: str
    scoring: DecisionScoring = DEFAULT_SCORING
    #: content-free baselines per set of objects (unsteered: no user, no alpha)
    _baselines: dict[tuple[str, ...], dict[str, float]] = field(default_factory=dict)
    calls: int = 0
    #: Rows per ``choose_batch`` request (None: all in one). llm_steer takes requests in
    #: turn per requester, so a long curve sent in pieces lets a robot's decision in
    #: between: it waits one piece, not the whole curve.
    max_rows: int | None = None

    @property
    def scoring_id(self) -> str:
        """``scoring@<digest of the weights>``: which decision function this is."""
        digest = hashlib.sha256(repr(self.scoring).encode()).hexdigest()[:8]
        return f"scoring@{digest}"

    def raw_scores(self, request: str, objects: list[str], steerings: list[Steering],
                   all_orders: bool = False, template: str | None = None
                   ) -> list[dict[str, float]]:
        """Per steering: each object's whole-name log-probability, averaged over orders
        (the scoring's rotations, or every rotation with ``all_orders``). Names are
        scored as spoken ("recycling bin", not "recycling_bin")."""
        head, tail = split_template(template or self.template, request)
        orders = rotations(objects, self.scoring.debias_order,
                           None if all_orders else self.scoring.rotations)
        rows = [ChooseRow(prompt=tail.format(objects=", ".join(map(spoken, order))),
                          options=[" " + spoken(o) for o in order], steering=steering)
                for steering in steerings for order in orders]
        step = self.max_rows or len(rows) or 1     # (no rows: no request, rather than range step 0)
        results = []
        for start in range(0, len(rows), step):
            reply = self.llm.choose_batch(ChooseBatchRequest(rows=rows[start:start + step],
                                                             prefix=head))
            results.extend(reply.results)
        self.calls += 1
        by_spoken = {" " + spoken(o): o for o in objects}
        out = []
        for s in range(len(steerings)):
            total = dict.fromkeys(objects, 0.0)
            for r in range(len(orders)):
                for score in results[s * len(orders) + r].scores:
                    value = (score.logprob_sum if self.scoring.per_name == "sum"
                             else score.mean_logprob)
                    total[by_spoken[score.option]] += value / len(orders)
            out.append(total)
        return out

    def baseline(self, objects: list[str], template: str | None = None) -> dict[str, float]:
        """Each object's mean unsteered score after the content-free requests. A prior of
        the names, not of their order: computed once per prompt and set of objects (over
        the rotations of its sorted order) and kept."""
        key = (template or "", *sorted(objects))
        if key not in self._baselines:
            per_request = [self.raw_scores(q, sorted(objects), [Steering()], all_orders=True,
                                           template=template)[0]
                           for q in self.scoring.content_free]
            self._baselines[key] = {o: sum(b[o] for b in per_request) / len(per_request)
                                    for o in objects}
        return self._baselines[key]

    def scores(self, request: str, objects: list[str], steerings: list[Steering],
               template: str | None = None) -> list[dict[str, float]]:
        """Per steering: (1 - contrast) s_0 + gain * change - calibration * content-free,
        where change is (1 - w) (s_alpha - s_0) + w (s_alpha - s_-alpha) / 2, w the
        ``antisymmetric`` weight.
        Every distinct steering (its mirror, the unsteered one; all-zero ones are the
        unsteered one) is one set of rows of the same ``choose_batch``: a curve over a
        symmetric grid of alphas needs no more."""
        sc = self.scoring
        needed = list(steerings)
        if sc.antisymmetric:
            needed += [mirrored(s) for s in steerings]
        if sc.contrast or sc.antisymmetric or sc.gain != 1.0:
            needed.append(Steering())
        keys: dict[str, int] = {}
        unique: list[Steering] = []
        for s in needed:
            key = steering_key(s)
            if key not in keys:
                keys[key] = len(unique)
                unique.append(_canonical(s))
        raw = self.raw_scores(request, objects, unique, template=template)

        def at(s: Steering) -> dict[str, float]:
            return raw[keys[steering_key(s)]]

        unsteered = at(Steering()) if steering_key(Steering()) in keys else None
        lam = sc.calibration
        base = self.baseline(objects, template) if lam else dict.fromkeys(objects, 0.0)
        out = []
        for s in steerings:
            steered = at(s)
            if unsteered is None:   # the plain score: s_alpha - calibration * content-free
                out.append({o: steered[o] - lam * base[o] for o in objects})
                continue
            w = sc.antisymmetric
            other = at(mirrored(s)) if w else steered
            change = {o: (1 - w) * (steered[o] - unsteered[o]) + w * (steered[o] - other[o]) / 2
                      for o in objects}
            out.append({o: (1 - sc.contrast) * unsteered[o] + sc.gain * change[o]
                        - lam * base[o] for o in objects})
        return out

    def decide(self, request: str, objects: list[str], steering: Steering,
               template: str | None = None) -> tuple[str, dict[str, float]]:
        """(chosen object, probability per object)."""
        scores = self.scores(request, objects, [steering], template)[0]
        # ties go to the first object in the scene's (seed-dependent) order
        return max(objects, key=lambda o: scores[o]), self.probabilities(scores)

    def probabilities(self, scores: dict[str, float]) -> dict[str, float]:
        """The decision's probability of each object: a softmax of the scores in
        log-probability units (divided by ``gain``, which only weighs the steering's change
        against the prior). The calibrator's search reads them: how far an alpha is from a
        disliked pick is the probability left to it there, so they must not saturate."""
        return softmax(scores, max(self.scoring.gain, 1.0))

    def curve(self, request: str, objects: list[str], concept: str, alphas: list[float],
              base: Steering | None = None, template: str | None = None
              ) -> list[dict[str, float]]:
        """Probability per object at each alpha of ``concept`` (other concepts as in
        ``base``): what the decision would give this request in this scene."""
        base = base or Steering()
        steerings = []
        for a in alphas:
            alpha = {c: v for c, v in base.alpha.items() if c != concept}
            if a:
                alpha[concept] = a
            steerings.append(Steering(alpha=alpha, layers=base.layers))
        return [self.probabilities(s) for s in self.scores(request, objects, steerings, template)]


def steering_key(steering: Steering) -> str:
    """What a steering is, for the rows a scoring needs: every steering whose alphas are
    all zero is the unsteered one (a user's learned alpha of 0, and its mirror -0.0, would
    otherwise be two more sets of rows with the unsteered scores)."""
    return _canonical(steering).model_dump_json()


def _canonical(steering: Steering) -> Steering:
    return Steering() if steering.is_zero() else steering


def mirrored(steering: Steering) -> Steering:
    """The same steering pointing the other way: every alpha negated."""
    return steering.model_copy(update={
        "alpha": {c: 0.0 - a for c, a in steering.alpha.items()},
        "layer_alpha": {c: {layer: 0.0 - a for layer, a in per.items()}
                        for c, per in steering.layer_alpha.items()}})


def spoken(name: str) -> str:
    """A name as the prompt says it: ``recycling_bin`` -> "recycling bin" (a language
    model knows the words, not the identifier)."""
    return name.replace("_", " ")
