"""llm_steer: the language model, steering vectors, steered generation and projections.

Python API (in-process; the service exposes the same over the bus, schemas/llm.py)::

    from services.llm_steer.engine import SteerEngine
    from schemas.llm import Steering, Condition, ProjectItem

    engine = SteerEngine()                 # settings from env (STEERPOSER_LLM_*, STEERPOSER_DATA_DIR)
    engine.lm.num_layers, engine.lm.hidden_size, engine.layers, engine.scales   # from the model

    # Steering: alpha per concept (they add up); optional per-layer alphas, layer override,
    # and a CAST-style condition (steer only if the request is about the concept).
    s = Steering(alpha={"healthiness": 1.5, "eco": -0.5})
    s = Steering(layer_alpha={"healthiness": {12: 1.0, 13: 0.5}})

    # Generation: batched, a steering setting per row, greedy or sampled, stop sequences,
    # output constrained to options, HF-style logits processors (input_ids, scores) -> scores.
    gens = engine.generate(["prompt a", "prompt b"], [s, None], max_new_tokens=64,
                           temperature=0.0, stop=["\\n#"], prefix=FEW_SHOT,   # prefix KV-cached
                           logits_processors=[my_processor])
    gens = engine.generate(["Grab me a snack."], s, chat=True, system="...",    # system+history
                           options=["apple", "chocolate"])                      # are cached

    # choose: probability of each option as the answer (length-normalised likelihood);
    # .scores has logprob_sum / mean_logprob / tokens per option.
    res = engine.choose("... Reply with the object name only.", ["apple", "chocolate"], s, chat=True)
    engine.loglik(query, continuation, s)    # log p(continuation | query) under steering

    # Projections for the calibrator: per layer, first and second component, + vector_id.
    items = engine.project([ProjectItem(query=q, continuation=c)], ["healthiness"])

    # Vectors: train (pca | mean_diff; last | mean_continuation; matched | all pairing).
    v = engine.train("healthiness", pairs, method="pca", position="last", pairing="matched")
    engine.list_vectors(); engine.vectors["healthiness"].vector_id

Conventions: layer L = output of decoder block L (transformers ``hidden_states[L+1]``);
h' = h + alpha * s_L * v_L with s_L = scale_factor * mean |h_L| (docs/steering.md).
Errors are :class:`services.llm_steer.errors.LlmError` with a stable ``code``
(unknown_concept, alpha_out_of_range, empty_prompt, prompt_too_long, bad_layer, bad_request).

Modules: model_loading (default GGUF -> cached safetensors), extraction (padding-safe
hidden states), vectors (training, files, llama.cpp export), steering (hooks), engine
(generation, choose, projections, prefix cache), fast_decode (the decode steps on the
GGUF's own 4-bit weights, static KV cache), service (bus), sweep (docs' sweep).
"""
