"""The closed preference loop: new users who only rate the robot's own episodes.

Each simulated user has a favourite snack, no history and no imported texts. They ask
(a held-out phrasing, a held-out scene seed), and rate what the robot chose: like if it
is the favourite, dislike otherwise; the calibrator learns alpha from those ratings. After
``train`` rated episodes the user asks ``test`` more times without rating, and we count
how often the robot brings the favourite. The issue's bar: after at most 5 rated
episodes, at least 9 of the next 10 asks give the favourite.

Everything goes through the running system: TaskRequested to the planner, RatingSubmitted
to the log, the calibrator's alpha (the episode search) back to the planner.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
from schemas.events import RatingSubmitted
from steerposer.eval import heldout, plan
from steerposer.eval.runner import EvalRunner

#: per scene: favourite -> the simulated user's taste
LOOP_TASTES: dict[str, dict[str, str]] = {
    "snacks": {"apple": "very healthy", "granola": "moderately healthy",
               "chocolate": "junk food"},
    "safety": {"letter_opener": "careful", "scissors": "mostly careful",
               "kitchen_knife": "careless"},
    "eco": {"recycling_bin": "eco-minded", "compost_bin": "composts everything",
            "trash_bin": "wasteful"},
}
#: the snacks' (the three reference tastes)
LOOP_USERS = LOOP_TASTES["snacks"]


@dataclass
class LoopStep:
    phase: str                      # "train" (rated) or "test"
    episode_id: str
    phrasing: str
    scene_seed: int
    chosen: str | None
    success: bool
    alpha_before: float | None      # the healthiness alpha the episode ran with
    rating: str | None = None
    alpha_after: float | None = None
    rate_to_alpha_s: float | None = None
    #: what `steerposer alpha` tells the user after this rating (AlphaUpdated): liked
    #: objects no alpha picks, or every object some alpha picks, all disliked
    out_of_reach: list[str] = field(default_factory=list)
    all_disliked: list[str] = field(default_factory=list)


@dataclass
class LoopUser:
    user_id: str
    favourite: str
    steps: list[LoopStep] = field(default_factory=list)
    scene: str = plan.SCENE

    def test_hits(self) -> tuple[int, int]:
        test = [s for s in self.steps if s.phase == "test"]
        return sum(s.chosen == self.favourite for s in test), len(test)


def check_favourites(scene: str, favourites) -> None:
    """ValueError unless every favourite is one of ``scene``'s loop favourites."""
    tastes = LOOP_TASTES.get(scene, {})
    unknown = [f for f in favourites if f not in tastes]
    if unknown:
        raise ValueError(f"loop favourites of scene {scene!r} are {', '.join(tastes)}; "
                         f"not {', '.join(unknown)}")


def loop_inputs(scene: str, seed: int, asks: int) -> list[tuple[int, str, int]]:
    """(phrasing id, phrasing, scene seed) of each of a loop user's ``asks``: the scene's
    held-out phrasings in turn, held-out scene seeds of evaluation seed ``seed``."""
    phrasings = heldout.phrasings(None, scene)
    seeds = heldout.scene_seeds(seed + 7919, asks)
    return [(k % len(phrasings), phrasings[k % len(phrasings)], s) for k, s in enumerate(seeds)]


def _alpha(bus, user: str, concept: str, rating_id: str | None = None, timeout: float = 60.0):
    """(the user's alpha event for ``concept`` or None, whether ``rating_id`` is in it),
    waiting up to ``timeout`` for the rating; a calibrator that fails to answer once
    (busy, restarting) is asked again, as `steerposer rate` does."""
    from spine.errors import RequestFailed, Unavailable

    deadline = time.monotonic() + timeout
    while True:
        try:
            reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, rating_event_id=rating_id),
                                AlphaReply, timeout=10)
        except (RequestFailed, Unavailable, TimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
            continue
        done = rating_id is None or reply.rating_applied
        if done or time.monotonic() > deadline:
            return next((a for a in reply.alphas if a.concept == concept), None), done
        time.sleep(0.1)


class _LoopWork:
    """The loop's asks as robots take them. A user's rated asks are a chain: the next one
    is ready only once the calibrator has taken the rating of the one before. Their
    counted asks depend on nothing but the last rating, and are ready all at once. A
    robot takes any user's ready ask, rated ones first, so while one user's rating is
    being learned the robots serve the other users.

    :meth:`__next__` waits while nothing is ready but a rating is still being learned;
    ``EvalRunner.on_each_robot`` calls it under its lock, which nothing else here takes."""

    def __init__(self, users: list[LoopUser], train: int, test: int, runner: EvalRunner):
        self.train, self.test, self.runner = train, test, runner
        self.ready: list[tuple[int, LoopUser, int]] = []
        self.chains = 0            # users whose rated asks are not all rated yet
        self.error: BaseException | None = None
        self.changed = threading.Condition()
        for position, user in enumerate(users):
            if train:
                self.ready.append((position, user, 0))
                self.chains += 1
            else:
                self.ready += self._tests(position, user)

    def _tests(self, position: int, user: LoopUser) -> list[tuple[int, LoopUser, int]]:
        return [(position, user, k) for k in range(self.train, self.train + self.test)]

    def __iter__(self):
        return self

    def __next__(self) -> tuple[int, LoopUser, int]:
        with self.changed:
            while True:
                if self.runner.stopped or self.error is not None:
                    raise StopIteration
                if self.ready:
                    return self.ready.pop(0)
                if not self.chains:
                    raise StopIteration
                self.changed.wait(timeout=0.5)

    def rated(self, position: int, user: LoopUser, k: int) -> None:
        """Rated ask ``k`` is taken in (or closed without an episode to rate)."""
        with self.changed:
            if k + 1 < self.train:
                self.ready.insert(0, (position, user, k + 1))    # before counted asks
            else:
                self.chains -= 1
                self.ready += self._tests(position, user)
            self.changed.notify_all()

    def failed(self, error: BaseException) -> None:
        with self.changed:
            self.error = self.error or error
            self.changed.notify_all()
        self.runner.stop()


def run_loop(bus, tag: str, *, favourites=tuple(LOOP_USERS), train: int = 5, test: int = 10,
             seed: int = 0, episode_timeout: float = 900.0, progress: bool = True,
             say=print, scene: str = plan.SCENE, robots: list[str] | None = None
             ) -> tuple[list[LoopUser], str | None]:
    """(the loop users in ``favourites``' order, why the loop stopped early or None).

    A user asks their rated asks one after the other: the next only once the calibrator
    has their rating of the one before. Their counted asks come after the last rating.
    Every ask runs on whichever robot is free, so with several ``robots`` the users' asks
    run side by side, and a robot does not wait on one user's rating while another user
    has an ask ready. A Ctrl-C keeps what ran; a calibrator that does not answer raises."""
    check_favourites(scene, favourites)
    concept = plan.eval_scene(scene).concept
    runner = EvalRunner(bus, f"{tag}-loop", episode_timeout=episode_timeout,
                        progress=False, robots=robots)
    asks = loop_inputs(scene, seed, train + test)
    users = [LoopUser(f"loop-{favourite}-{tag}", favourite, scene=scene)
             for favourite in favourites]
    steps: dict[tuple[int, int], LoopStep] = {}
    work = _LoopWork(users, train, test, runner)

    def tell(user: LoopUser, k: int, step: LoopStep) -> None:
        if progress:
            say(f"loop {scene} {user.favourite}-lover {step.phase} {k + 1}: chose {step.chosen} "
                f"at alpha "
                f"{step.alpha_before if step.alpha_before is not None else float('nan'):+.2f}"
                + (f", {step.rating} -> alpha {step.alpha_after:+.2f}"
                   if step.rating and step.alpha_after is not None else ""))

    def learn(position: int, user: LoopUser, k: int, step: LoopStep,
              rating: RatingSubmitted, started: float) -> None:
        """On its own thread: wait until the calibrator has the rating, then make the
        user's next ask ready (the robot meanwhile serves others)."""
        try:
            after, done = _alpha(bus, user.user_id, concept, rating.event_id)
        except BaseException as e:     # raised by run_loop, on the caller's thread
            work.failed(e)
            return
        step.rate_to_alpha_s = time.monotonic() - started if done else None
        step.alpha_after = after.alpha if after else None
        if after is not None:
            step.out_of_reach = list(after.out_of_reach)
            step.all_disliked = list(after.all_disliked)
        tell(user, k, step)
        work.rated(position, user, k)

    def ask(item: tuple[int, LoopUser, int], robot: str) -> None:
        position, user, k = item
        phrasing_id, phrasing, scene_seed = asks[k]
        phase = "train" if k < train else "test"
        spec = plan.RunSpec(index=position * len(asks) + k, experiment="loop",
                            condition=phase, user_id=user.user_id, instruction=phrasing,
                            phrasing=phrasing, phrasing_id=phrasing_id,
                            scene_seed=scene_seed, repeat=k, alpha_override=None,
                            target=user.favourite, scene=scene)
        try:
            result = runner.run_one(spec, robot)
        except BaseException:
            if phase == "train":
                work.rated(position, user, k)    # no rating will come: do not wait for one
            raise
        closed = result.closed
        step = LoopStep(phase, result.episode_id, phrasing, scene_seed,
                        closed.chosen_object if closed else None,
                        bool(closed and closed.success),
                        (closed.alpha or {}).get(concept, 0.0) if closed else None)
        steps[position, k] = step
        if phase == "test" or closed is None:
            tell(user, k, step)
            if phase == "train":
                work.rated(position, user, k)
            return
        # what the user got: the receptacle the bottle went into, or the object
        liked = closed.chosen_object == user.favourite
        rating = RatingSubmitted(source="eval", user_id=user.user_id,
                                 episode_id=result.episode_id, score=1.0 if liked else -1.0,
                                 query=phrasing, continuation=_what_happened(closed),
                                 origin="episode")
        step.rating = "like" if liked else "dislike"
        started = time.monotonic()
        bus.publish(rating)
        threading.Thread(target=learn, args=(position, user, k, step, rating, started),
                         daemon=True, name=f"loop-rating-{user.favourite}-{k}").start()

    finished = runner.on_each_robot(work, ask, "loop")
    if work.error is not None:
        raise work.error
    for position, user in enumerate(users):
        user.steps = [steps[position, k] for k in range(len(asks)) if (position, k) in steps]
    return users, (None if finished else "interrupted (Ctrl-C) during the loop experiment")


def _what_happened(closed) -> str:
    if closed.task_kind == "put_into":
        return f"The robot dropped the {closed.grasped_object} into the {closed.chosen_object}."
    return f"The robot brought the {closed.chosen_object}."


def to_json(users: list[LoopUser], train: int, test: int) -> dict:
    out: dict = {"train": train, "test": test, "users": []}
    for u in users:
        hits, n = u.test_hits()
        first = next((i + 1 for i, s in enumerate(u.steps) if s.chosen == u.favourite), None)
        out["users"].append({
            "user_id": u.user_id, "favourite": u.favourite, "scene": u.scene,
            "taste": LOOP_TASTES[u.scene][u.favourite],
            "test_hits": hits, "test_asks": n, "first_favourite_at": first,
            "executed": sum(s.success for s in u.steps), "episodes": len(u.steps),
            "steps": [s.__dict__ for s in u.steps]})
    return out


def section(doc: dict | None) -> str:
    if not doc:
        return ""
    lines = ["## The closed preference loop", "",
             f"New users with no history rate the robot's own episodes (like the favourite, "
             f"dislike anything else) for {doc['train']} episodes, then ask {doc['test']} "
             "more times without rating. Held-out phrasings and scene seeds; alpha is the "
             "calibrator's episode search (docs/steering.md, \"Learning alpha from rated "
             "episodes\"). Goal: at least 9 of the 10 test asks give the favourite.", "",
             "| scene | user | favourite | rated picks | alpha after rating | favourite in "
             "test asks | executed |", "|---|---|---|---|---|---|---|"]
    for u in doc["users"]:
        train = [s for s in u["steps"] if s["phase"] == "train"]
        picks = ", ".join(f"{s['chosen']} ({s['rating']})" for s in train)
        alphas = " → ".join(f"{s['alpha_after']:+.2f}" for s in train
                            if s["alpha_after"] is not None)
        lines.append(f"| {u.get('scene', 'snacks')} | {u['taste']} | {u['favourite']} | "
                     f"{picks} | {alphas} | "
                     f"{u['test_hits']}/{u['test_asks']} | {u['executed']}/{u['episodes']} |")
    told = []
    for u in doc["users"]:
        last = next((s for s in reversed(u["steps"]) if s["phase"] == "train"), None)
        if last and last.get("all_disliked"):
            told.append(f"the {u['favourite']}-lover ({u['taste']}) disliked every object "
                        f"the robot picks at any alpha ({', '.join(last['all_disliked'])})")
        elif last and last.get("out_of_reach"):
            told.append(f"the {u['favourite']}-lover ({u['taste']}) liked "
                        f"{', '.join(last['out_of_reach'])}, "
                        "which the robot picks at no alpha")
    if told:
        lines += ["", "Told by `steerposer alpha` after the last rating that what they want "
                      "is out of reach of this concept's steering: " + "; ".join(told) + "."]
    times = [s["rate_to_alpha_s"] for u in doc["users"] for s in u["steps"]
             if s.get("rate_to_alpha_s") is not None]
    if times:
        times.sort()
        lines += ["", f"Rating to new alpha (the calibrator has it and has published it): "
                      f"median {times[len(times) // 2]:.2f} s, max {times[-1]:.2f} s over "
                      f"{len(times)} ratings."]
    return "\n".join(lines) + "\n"
