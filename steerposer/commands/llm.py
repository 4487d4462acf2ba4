"""CLI verbs of llm_steer: ``vectors train|list|export|check``, ``generate``, ``choose``.

Each verb uses a running llm_steer when one is alive (no model load in the CLI) and
loads the model in-process otherwise (``--local`` forces that). Training in-process
publishes SteeringVectorTrained when a bus with an event log is reachable, and otherwise
just saves the vector (and says so).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from spine.router import router_answers
from steerposer.cli_common import open_bus, print_table
from steerposer.cli_errors import CliError

if TYPE_CHECKING:  # loaded lazily: a call that llm_steer serves loads no model code
    from services.llm_steer.engine import SteerEngine
    from spine.bus import Bus

#: Error codes that mean "your arguments are wrong" (exit 2) rather than "it failed" (1).
USAGE_CODES = {"unknown_concept", "alpha_out_of_range", "empty_prompt", "prompt_too_long",
               "bad_request", "bad_layer", "bad_dataset", "batch_too_large", "no_chat_template"}


def parse_alpha(items: list[str] | None) -> dict[str, float]:
    """``CONCEPT=VALUE`` items, range-checked here so a typo fails before a model loads."""
    import math
    import re

    from schemas.events import NAME_PATTERN
    from services.llm_steer.settings import LlmSteerSettings
    limit = LlmSteerSettings().alpha_limit
    out: dict[str, float] = {}
    for item in items or []:
        concept, sep, value = item.partition("=")
        if not sep or not concept:
            raise CliError(f"--alpha {item!r}: expected CONCEPT=VALUE, e.g. healthiness=1.5", 2)
        if not re.fullmatch(NAME_PATTERN, concept):
            raise CliError(f"--alpha {item!r}: {concept!r} is not a concept name", 2)
        try:
            out[concept] = float(value)
        except ValueError:
            raise CliError(f"--alpha {item!r}: {value!r} is not a number", 2) from None
        if not math.isfinite(out[concept]) or abs(out[concept]) > limit:
            raise CliError(f"alpha_out_of_range: --alpha {item!r} is outside [-{limit}, {limit}]", 2)
    return out


def local_concepts() -> set[str]:
    """Concepts an in-process engine can steer: the built-in ones (trained on first use)
    and the vectors saved under <data_dir>/vectors/."""
    from services.llm_steer.settings import BUILTIN_CONCEPTS
    from spine.settings import CommonSettings

    saved = {p.stem for p in (CommonSettings().data_dir / "vectors").glob("*.safetensors")}
    return set(BUILTIN_CONCEPTS) | saved


def _emit(args, obj: dict, human: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, default=str))
    else:
        print(human)


class _Backend:
    """The running service over the bus, or an in-process engine."""

    def __init__(self, local: bool, concepts=()):
        """``concepts``: what the call steers; checked before an in-process model loads."""
        self.bus: Bus | None = None
        self.engine: SteerEngine | None = None
        if not local:
            try:
                # Probe first: no 5 s connect timeout when nothing listens at all.
                if not router_answers():
                    raise ConnectionError("no router")
                # A router that listens but refuses us must not hang the call either.
                bus = open_bus("cli-llm", durable=False)
                if bus.is_alive("llm_steer", timeout=0.7):
                    self.bus = bus
                else:
                    bus.close()
            except Exception:     # no router, bad endpoint: fall back to in-process
                self.bus = None
        if self.bus is None:
            unknown = sorted(set(concepts) - local_concepts())
            if unknown:  # the engine would say so too, after a model load
                raise CliError(f"unknown_concept: no steering vector for {', '.join(unknown)}; "
                               f"known: {', '.join(sorted(local_concepts()))}", 2)
            print("loading the model in this process" + ("" if local else " (llm_steer is not running)"),
                  file=sys.stderr)
            from services.llm_steer.engine import SteerEngine
            from services.llm_steer.model_loading import ModelLoadError
            try:
                self.engine = SteerEngine()
            except ModelLoadError as e:
                raise CliError(str(e), 1) from None

    @property
    def remote(self) -> bool:
        return self.bus is not None

    @property
    def local_engine(self) -> SteerEngine:
        """The in-process engine: there whenever the call is not ``remote``."""
        assert self.engine is not None, "llm_steer serves this call over the bus"
        return self.engine

    def request(self, key, request, reply_model, timeout=300.0):
        from spine.errors import RequestFailed, Unavailable
        assert self.bus is not None, "only a remote call goes over the bus"
        try:
            return self.bus.request(key, request, reply_model, timeout=timeout)
        except RequestFailed as e:
            raise CliError(f"{e.code}: {e.message}", 2 if e.code in USAGE_CODES else 1) from None
        except (Unavailable, TimeoutError) as e:
            raise CliError(str(e), 1) from None

    def local(self, fn, *a, **kw):
        from services.llm_steer.errors import LlmError
        from services.llm_steer.vectors import DatasetError, VectorError
        try:
            return fn(*a, **kw)
        except LlmError as e:
            raise CliError(f"{e.code}: {e.message}", 2 if e.code in USAGE_CODES else 1) from None
        except (DatasetError, VectorError) as e:
            raise CliError(str(e), 2) from None

    def close(self):
        if self.bus is not None:
            self.bus.close()


def _ensure_builtin(backend: _Backend, concepts) -> None:
    """In-process first use: train the built-in vectors this call names and lacks."""
    eng = backend.local_engine
    missing = [c for c in eng.missing_builtin_concepts() if c in set(concepts)]
    if missing and eng.settings.train_on_start:
        print(f"training built-in vectors {missing} (first use)", file=sys.stderr)
        backend.local(eng.train_builtin, missing, progress=True)


def _check_request(model, fields: dict) -> None:
    """The request's own limits, before a bus call or a model load."""
    from pydantic import ValidationError

    from schemas.events import describe_validation_error
    try:
        model(**fields)
    except ValidationError as e:
        raise CliError(f"bad request: {describe_validation_error(e)}", 2) from None


# ------------------------------------------------------------------------------ generate
def cmd_generate(args) -> int:
    from schemas.llm import KEY_GENERATE, GenerateReply, GenerateRequest, Steering
    steering = Steering(alpha=parse_alpha(args.alpha))
    req = dict(prompt=args.prompt, steering=steering, max_new_tokens=args.max_new_tokens,
               temperature=args.temperature, seed=args.seed, stop=args.stop or [],
               chat=args.chat, system=args.system)
    _check_request(GenerateRequest, req)
    backend = _Backend(args.local, steering.alpha)
    try:
        if backend.remote:
            reply = backend.request(KEY_GENERATE, GenerateRequest(**req), GenerateReply)
            gen, model_id = reply.generations[0], reply.model_id
        else:
            _ensure_builtin(backend, steering.alpha)
            eng = backend.local_engine
            gen = backend.local(eng.generate, [args.prompt], steering,
                                max_new_tokens=args.max_new_tokens, temperature=args.temperature,
                                seed=args.seed, stop=args.stop or [], chat=args.chat,
                                system=args.system)[0]
            model_id = eng.lm.model_id
    finally:
        backend.close()
    _emit(args, {"text": gen.text, "finish_reason": gen.finish_reason, "alpha": steering.alpha,
                 "new_tokens": gen.new_tokens, "model_id": model_id, "remote": backend.remote},
          gen.text)
    return 0


# ------------------------------------------------------------------------------ choose
def cmd_choose(args) -> int:
    from schemas.llm import KEY_CHOOSE, ChooseReply, ChooseRequest, Steering
    options = [o.strip() for o in args.options.split(",") if o.strip()]
    if len(options) < 2:
        raise CliError("--options needs at least two comma-separated options", 2)
    steering = Steering(alpha=parse_alpha(args.alpha))
    req = dict(prompt=args.prompt, options=options, steering=steering, chat=args.chat,
               system=args.system)
    _check_request(ChooseRequest, req)
    backend = _Backend(args.local, steering.alpha)
    try:
        if backend.remote:
            reply = backend.request(KEY_CHOOSE, ChooseRequest(**req), ChooseReply)
            probs, model_id = reply.options, reply.model_id
        else:
            _ensure_builtin(backend, steering.alpha)
            eng = backend.local_engine
            res = backend.local(eng.choose, args.prompt, options, steering, chat=args.chat,
                                system=args.system)
            probs, model_id = res.options, eng.lm.model_id
    finally:
        backend.close()
    best = max(probs, key=probs.get)
    human = "\n".join(f"{o:>20}  {p:6.3f}{'  <-' if o == best else ''}" for o, p in probs.items())
    _emit(args, {"options": probs, "best": best, "alpha": steering.alpha, "model_id": model_id,
                 "remote": backend.remote}, human)
    return 0


# ------------------------------------------------------------------------------ vectors
def cmd_vectors_list(args) -> int:
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    backend = _Backend(args.local)
    try:
        if backend.remote:
            reply = backend.request(KEY_VECTORS, VectorsRequest(), VectorsReply, timeout=30)
            infos, errors = reply.vectors, reply.errors
        else:
            infos, errors = backend.local_engine.list_vectors(), backend.local_engine.vector_errors
    finally:
        backend.close()
    if args.json:
        print(json.dumps({"vectors": [i.model_dump() for i in infos], "errors": errors}))
        return 0
    rows = []
    for i in infos:
        layers = i.steering_layers
        ev = [i.explained_variance[layer] for layer in layers] if i.explained_variance else []
        rows.append([i.concept, i.path, i.method, i.token_position,
                     f"{min(layers)}-{max(layers)}" if layers else "",
                     f"{sum(ev) / len(ev):.3f}" if ev else "", i.n_pairs, i.vector_id])
    print_table(["concept", "file", "method", "position", "layers", "mean EV (layers)", "pairs",
                 "vector_id"], rows, title="steering vectors")
    for concept, err in errors.items():
        print(f"not loaded: {concept}: {err}", file=sys.stderr)
    if not infos:
        print("no vectors yet: `steerposer vectors train --concept NAME --dataset FILE.json`, "
              "or start llm_steer (it trains the built-in ones)", file=sys.stderr)
    return 0


def cmd_vectors_train(args) -> int:
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    dataset = Path(args.dataset)
    if not dataset.is_file():
        raise CliError(f"dataset {dataset} does not exist", 2)
    from services.llm_steer.vectors import DatasetError, load_dataset
    try:  # before the backend: a bad file must not wait for a model load
        pairs, digest = load_dataset(dataset)
    except DatasetError as e:
        raise CliError(str(e), 2) from None
    except OSError as e:
        raise CliError(f"cannot read dataset {dataset}: {e.strerror}", 2) from None
    backend = _Backend(args.local)
    published = False
    try:
        if backend.remote:
            # The pairs travel inline: the service reads no client-named files (only its
            # own data directory), and it may run on another machine anyway.
            from schemas.llm import ContrastPairModel
            reply = backend.request(KEY_VECTORS, VectorsRequest(
                action="train", concept=args.concept, dataset_name=str(dataset.resolve()),
                pairs=[ContrastPairModel(input=p.input, compliant_continuation=p.compliant,
                                         non_compliant_continuation=p.non_compliant)
                       for p in pairs],
                method=args.method, token_position=args.position, pairing=args.pairing),
                VectorsReply, timeout=3600)
            info = reply.trained
            published = True
        else:
            eng = backend.local_engine
            vector = backend.local(eng.train, args.concept, pairs, method=args.method,
                                   position=args.position, pairing=args.pairing,
                                   dataset_hash=digest, dataset_path=str(dataset.resolve()),
                                   progress=True)
            info = eng.vector_info(vector)
            published = _publish_trained(eng, vector)
    finally:
        backend.close()
    ev = [info.explained_variance[layer] for layer in info.steering_layers]
    human = (f"trained {info.concept} ({info.method}, {info.token_position}, {info.n_pairs} pairs) "
             f"-> {info.path}\nvector_id {info.vector_id}; mean explained variance over layers "
             f"{min(info.steering_layers)}-{max(info.steering_layers)}: {sum(ev) / len(ev):.3f}"
             + ("" if published else
                "\n(no event log reachable: saved, SteeringVectorTrained not published)"))
    _emit(args, {"vector": info.model_dump(), "published": published}, human)
    return 0


def _publish_trained(engine, vector) -> bool:
    """Publish SteeringVectorTrained if an event log acknowledges it within a few seconds."""
    try:
        from services.llm_steer.service import trained_event
        if not router_answers():
            return False
        bus = open_bus("cli")
        try:
            bus.publish(trained_event(engine, vector, source="cli"))
            return bus.flush(timeout=float(os.environ.get("STEERPOSER_CLI_FLUSH", "3")))
        finally:
            bus.close()
    except Exception:
        return False


def cmd_vectors_export(args) -> int:
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings
    # Everything that can be checked without the model first: loading it takes a while.
    out = Path(args.out or f"{args.concept}.gguf")
    if out.is_dir() or not out.parent.is_dir():
        raise CliError(f"--out {out}: " + ("is a directory" if out.is_dir() else
                                           f"no directory {out.parent}"), 2)
    vectors_dir = CommonSettings().data_dir / "vectors"
    if not (vectors_dir / f"{args.concept}.safetensors").is_file():  # vectors.vector_paths
        have = sorted(p.stem for p in vectors_dir.glob("*.safetensors"))
        raise CliError(f"no vector {args.concept!r} in {vectors_dir}; have "
                       f"{', '.join(have) or 'none'} (`steerposer vectors list`)", 2)
    try:
        settings = LlmSteerSettings(layers=args.layers) if args.layers else None
    except ValueError as e:
        raise CliError(f"--layers: {e}", 2) from None
    from services.llm_steer.vectors import VectorError, export_control_vector
    backend = _Backend(local=True)        # needs the model's layer scales and identity
    eng = backend.local_engine
    if args.concept not in eng.vectors:
        raise CliError(f"no vector {args.concept!r}; have {sorted(eng.vectors)}", 2)
    try:
        layers = settings.steering_layers(eng.lm.num_layers) if settings else eng.layers
    except ValueError as e:
        raise CliError(str(e), 2) from None
    hint = getattr(eng.lm.model.config, "model_type", "llama")
    try:
        written = export_control_vector(eng.vectors[args.concept], out, eng.scales, layers, hint)
    except VectorError as e:
        raise CliError(str(e), 2) from None
    except OSError as e:  # e.g. a directory we may not write to
        raise CliError(f"cannot write {out}: {e.strerror}", 1) from None
    _emit(args, {"path": str(out), "layers": written, "concept": args.concept},
          f"wrote {out}: llama.cpp control vector, direction.N for layers {written[0]}-{written[-1]} "
          f"(scaled by s_L; use --control-vector-scaled {out} ALPHA)")
    return 0


def _parse_layers(text: str, num_layers: int) -> list[int]:
    from services.llm_steer.settings import LlmSteerSettings
    try:
        return LlmSteerSettings(layers=text).steering_layers(num_layers)
    except ValueError as e:
        raise CliError(f"--layers {text!r}: {e}", 2) from None


def cmd_vectors_check(args) -> int:
    """Per-layer held-out accuracy, explained variance and the surface control of a
    concept's dataset (services/llm_steer/dataset_check.py). In this process: it reads
    every layer's hidden states, which llm_steer does not serve."""
    from services.llm_steer.engine import BUILTIN_CONCEPTS, builtin_dataset
    from services.llm_steer.vectors import DatasetError, load_dataset
    try:  # the dataset first: a bad file must not wait for a model load
        if args.dataset:
            pairs, _ = load_dataset(Path(args.dataset))
            source = args.dataset
        elif args.concept in BUILTIN_CONCEPTS:
            pairs, _, paths = builtin_dataset(args.concept)
            source = ", ".join(str(p) for p in paths)
        else:
            raise CliError(f"{args.concept!r} is not a built-in concept "
                           f"({', '.join(BUILTIN_CONCEPTS)}): give --dataset FILE.json", 2)
    except DatasetError as e:
        raise CliError(str(e), 2) from None
    except OSError as e:
        raise CliError(f"cannot read dataset {args.dataset}: {e.strerror}", 2) from None
    if not 2 <= args.folds <= len(pairs):
        raise CliError(f"--folds {args.folds}: between 2 and the {len(pairs)} pairs", 2)
    if args.plot and not Path(args.plot).parent.is_dir():
        raise CliError(f"--plot {args.plot}: no directory {Path(args.plot).parent}", 2)
    from services.llm_steer import dataset_check as dc
    from services.llm_steer.model_loading import ModelLoadError, load_model
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings
    settings = LlmSteerSettings()
    models_dir = (Path(settings.model_cache_dir) if settings.model_cache_dir
                  else CommonSettings().data_dir / "models")
    print("loading the model in this process", file=sys.stderr)
    try:
        lm = load_model(settings.model, models_dir, "float32")
    except ModelLoadError as e:
        raise CliError(str(e), 1) from None
    steered = settings.steering_layers(lm.num_layers)
    layers = (_parse_layers(args.layers, lm.num_layers) if args.layers
              else list(range(max(steered) + 1)))
    try:
        check = dc.check_dataset(lm, pairs, folds=args.folds, seed=args.seed,
                                 position=args.position, layers=layers)
        result = dc.verdict(check, steered, min_accuracy=args.min_accuracy)
    except DatasetError as e:
        raise CliError(str(e), 2) from None
    if args.plot:
        dc.plot_checks({args.concept: check}, Path(args.plot), steered)
    if args.json:
        print(json.dumps({"concept": args.concept, "dataset": source, "steered_layers": steered,
                          "check": check.as_dict(), "verdict": vars(result)}))
    else:
        print(f"{args.concept}: {check.n_pairs} pairs from {source}; {check.folds}-fold "
              f"held-out, token position {check.position}")
        rows = [[layer, f"{check.explained_variance[i]:.3f}", f"{check.pair_accuracy[i]:.2f}",
                 f"{check.heldout_accuracy[i]:.2f}", f"{check.trimmed_explained_variance[i]:.3f}",
                 f"{check.surface_explained_variance[i]:.3f}", f"{check.surface_agreement[i]:.2f}",
                 " ".join(f"{w!r}{a}/{b}" for w, a, b in check.outlier_tokens[i][:3]),
                 "steered" if layer in steered else ""]
                for i, layer in enumerate(check.layers)]
        print_table(["layer", "EV", "pair acc", "held-out acc", "EV w/o outliers", "surface EV",
                     "agreement", "outlier tokens (compliant/non)", ""], rows,
                    title="per layer (surface: the continuations as context-free words)")
        print(f"bag-of-words probe over the continuations' words: held-out pair accuracy "
              f"{check.words_accuracy:.2f}")
        if check.top_words:
            print("words that differ most (compliant minus non-compliant count): "
                  + ", ".join(f"{w} {n:+d}" for w, n in check.top_words))
        print(("PASS" if result.ok else "FAIL") + f" (wanted: held-out accuracy >= "
              f"{args.min_accuracy} at layers {min(steered)}-{max(steered)}, lowest here "
              f"{result.steered_min_accuracy:.2f}; no early peak that is the continuations' words)")
        for reason in result.reasons:
            print(f"  {reason}")
        if args.plot:
            print(f"plot: {args.plot}")
    return 0 if result.ok else 1


# ------------------------------------------------------------------------------ register
def register(subparsers) -> None:
    def common(p):
        p.add_argument("--json", action="store_true", help="one JSON object on stdout")
        p.add_argument("--local", action="store_true",
                       help="load the model in this process even if llm_steer is running")

    from steerposer.cli_args import between, name, non_empty

    def max_new_tokens(text: str) -> int:  # the limit read only when the option is given
        from services.llm_steer.settings import LlmSteerSettings
        return int(between(1, LlmSteerSettings().max_new_tokens_limit, kind=int)(text))

    p = subparsers.add_parser("generate", help="steered text from the language model")
    p.add_argument("prompt", type=non_empty)
    p.add_argument("--alpha", action="append", metavar="CONCEPT=VALUE",
                   help="steering strength per concept (repeatable)")
    p.add_argument("--max-new-tokens", type=max_new_tokens, default=64,
                   help="1 up to STEERPOSER_LLM_MAX_NEW_TOKENS_LIMIT (1024)")
    p.add_argument("--temperature", type=between(0, 10), default=0.0, help="0 = greedy")
    p.add_argument("--seed", type=between(0, 2**63 - 1, kind=int))
    p.add_argument("--stop", action="append", help="stop sequence (repeatable)")
    p.add_argument("--chat", action="store_true", help="wrap the prompt in the chat template")
    p.add_argument("--system", help="system message (with --chat)")
    common(p)
    p.set_defaults(func=cmd_generate)

    p = subparsers.add_parser("choose", help="probability of each option as the answer")
    p.add_argument("prompt", type=non_empty)
    p.add_argument("--options", required=True, help="comma-separated, e.g. apple,chocolate")
    p.add_argument("--alpha", action="append", metavar="CONCEPT=VALUE")
    p.add_argument("--chat", action="store_true")
    p.add_argument("--system")
    common(p)
    p.set_defaults(func=cmd_choose)

    vp = subparsers.add_parser("vectors", help="steering vectors: train, list, export, check")
    vsub = vp.add_subparsers(dest="vectors_command", required=True)
    p = vsub.add_parser("train", help="train a concept vector from a contrastive dataset")
    p.add_argument("--concept", required=True, type=name("concept"))
    p.add_argument("--dataset", required=True, help="JSON list of {input, compliant_continuation, "
                                                    "non_compliant_continuation}")
    p.add_argument("--method", choices=["pca", "mean_diff"], default="pca")
    p.add_argument("--position", choices=["last", "mean_continuation"], default="last")
    p.add_argument("--pairing", choices=["matched", "all"], default="matched",
                   help="all = every input with every continuation pair (N x N)")
    common(p)
    p.set_defaults(func=cmd_vectors_train)
    p = vsub.add_parser("list", help="concept, file, method, layers, explained variance")
    common(p)
    p.set_defaults(func=cmd_vectors_list)
    p = vsub.add_parser("export", help="write a llama.cpp control vector (GGUF)")
    p.add_argument("--concept", required=True, type=name("concept"))
    p.add_argument("--out", help="output file (default CONCEPT.gguf)")
    p.add_argument("--layers", help="e.g. 12-23 (default: the steering layers)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_vectors_export)
    p = vsub.add_parser(
        "check", help="can a concept dataset be trusted? per-layer held-out pair accuracy, "
        "explained variance and a surface control (exit 1 if it fails)")
    p.add_argument("concept", type=name("concept"),
                   help="a built-in concept (its shipped dataset) or a name for --dataset")
    p.add_argument("--dataset", help="JSON list of {input, compliant_continuation, "
                                     "non_compliant_continuation} (default: the built-in one)")
    p.add_argument("--layers", help="layers to report, e.g. 0-23 (default: 0 to the last "
                                    "steering layer)")
    p.add_argument("--folds", type=between(2, 1000, kind=int), default=5,
                   help="k of the k-fold held-out split over pairs (default 5)")
    p.add_argument("--seed", type=between(0, 2**31 - 1, kind=int), default=0,
                   help="shuffles the pairs into folds")
    p.add_argument("--position", choices=["last", "mean_continuation"],
                   default="mean_continuation",
                   help="token position (default: the built-in vectors' mean_continuation)")
    p.add_argument("--min-accuracy", type=between(0, 1), default=0.9,
                   help="held-out pair accuracy a steered layer needs (default 0.9)")
    p.add_argument("--plot", help="write a PNG of the per-layer curves here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_vectors_check)
