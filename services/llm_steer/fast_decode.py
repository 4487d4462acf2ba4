"""Fast decoding: the Llama forward for generate's tokens on the GGUF's own quantised weights.

What it gives: :class:`FastDecoder` runs the decoder for ``T`` new tokens per row (one
decode step, a prompt-lookup draft, or generate's prompt after the cached prefix) on top
of a KV state (the float32 model's prefix cache, copied, or its own), with the same
steering offsets at the output of each block, and returns float32 logits. ``choose``,
``project``, conditions, extraction and the prefix cache stay on the float32
transformers model; only ``generate`` comes here.

Why it is faster. A decode step of the 135M model on CPU is bound by reading its weights
(540 MB in float32) and by the Python overhead of transformers' generic forward (mask
building, ``torch.cat`` of the cache per layer). Here:

- every Linear of the blocks is 4-bit codes with a scale and a minimum per group of 32
  inputs, multiplied by torch's own ``_weight_int4pack_mm_for_cpu``. The default model is
  a Q4_1 GGUF, so its weights *are* 16 levels ``d*q + m`` per block of 32 and the codes
  reproduce them exactly (checked when the decoder is built: ``max_error``). The tied
  embedding / LM head is Q8_0 (``d*q``, q in -127..127): two 4-bit products (high and low
  nibble of q + 128), exact as well. ~80 MB are read per step instead of 540;
- that kernel is fast only with bfloat16 activations (float32 ones took 14x as long as a
  float32 matmul here, float16 ones 34x), so activations, scales and outputs of these
  products round to bfloat16 (2^-8 relative), and the best 16 logits are re-scored
  exactly in float32 so greedy picks compare float32 logits;
- its cost grows with the tokens of a pass (17 tokens: 42 ms for the block matrices), so
  where the CPU multiplies bfloat16 natively (AMX tiles, or AVX512-BF16), passes of
  ``bf16_tokens`` (6) or more tokens use the same weights rounded to bfloat16 and
  pre-packed for oneDNN (:class:`Bf16Linear`; AMX: 17 tokens 18 ms, 440 tokens 73 ms;
  AVX512-BF16 on an AMD EPYC: 25 and 316 ms against 44 and 923 in int4) and a bfloat16
  LM head; single-token steps keep the int4 kernel (AMX: 7 against 17 ms; AVX512-BF16:
  7 against 21). Q4_1 levels need up to ~16 significant bits, bfloat16 has 8:
  these weights round (``bf16_max_error``, relative to each matrix's largest weight);
- keys and values live in preallocated buffers (no concatenation), bfloat16 by default
  (half the bytes a pass reads; attention in bfloat16), and the residual stream, norms,
  rotary embedding and steering are float32.

What it guarantees: the steering convention is the project's (``h + alpha*s_L*v_L`` after
block L, per row, at every position, the prompt's too); a row's result does not depend on
the other rows (left padding is masked); the agreement with the float32 model is measured
by :func:`decoder_agreement` (docs/steering.md, "Fast decoding";
tests/llm_steer/test_fast_decode.py): not bit for bit, because bfloat16 rounding flips
greedy picks where float32's top two are nearly tied. Llama-architecture float32 models
on CPU only: :func:`build_fast_decoder` says why not otherwise, and the engine then
decodes with the float32 model as before.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from services.llm_steer.compute_thread import computes

log = logging.getLogger("steerposer.llm_steer.fast_decode")

GROUP = 32
#: Logits re-scored exactly in float32 after the 4-bit LM head (greedy picks among them).
RESCORE_TOP = 16
#: Rows of logits from which the bfloat16 LM head is cheaper than the two 4-bit products
#: (measured at 2 threads: 1 row 1.9 against 5.0 ms, 5 rows 6.9 against 5.3 ms, 17 rows
#: 19 against 6 ms).
BF16_HEAD_ROWS = 4
#: The token count the bfloat16 weights are laid out for (oneDNN's blocked format; any
#: count works, this one was as fast as any from 1 to 440 tokens).
BF16_PACK_HINT = 64


def bf16_products_available() -> tuple[bool, str]:
    """Can bfloat16 products run natively here (oneDNN on AMX tiles or AVX512-BF16)?
    (yes, or why not). Without either, oneDNN emulates them and int4 is faster."""
    if not torch.backends.mkldnn.is_available():
        return False, "this torch has no oneDNN"
    if not hasattr(torch.ops.mkldnn, "_reorder_linear_weight"):
        return False, "this torch cannot pre-pack oneDNN linear weights"
    if not any(getattr(torch.cpu, name, lambda: False)()
               for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")):
        return False, ("the CPU has neither AMX tiles nor AVX512-BF16 (bfloat16 products "
                       "would be slower than int4)")
    return True, ""


def _int4_groups(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """Asymmetric 4-bit codes per group of 32 inputs: w ~ q * scale + min.

    Returns (codes int32 [N, K] in 0..15, scale [N, K/32], min [N, K/32], max abs error
    of the reconstruction in float32). scale = (max - min)/15: on weights that are
    already a Q4_1 grid (min and max of each block are its levels 0 and 15) the codes are
    the GGUF's own and the error is float32 rounding.
    """
    n, k = weight.shape
    w = weight.float().reshape(n, k // GROUP, GROUP)
    lo = w.amin(-1)
    hi = w.amax(-1)
    scale = (hi - lo) / 15
    safe = torch.where(scale > 0, scale, torch.ones_like(scale))
    q = torch.round((w - lo.unsqueeze(-1)) / safe.unsqueeze(-1)).clamp(0, 15)
    recon = q * scale.unsqueeze(-1) + lo.unsqueeze(-1)
    err = float((recon - w).abs().max())
    return q.reshape(n, k).to(torch.int32), scale, lo, err


class _Linear(Protocol):
    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...


class Int4Linear:
    """y = x @ W^T with W as 4-bit group codes (torch's CPU int4 kernel, bf16 activations)."""

    def __init__(self, codes: torch.Tensor, scale: torch.Tensor, lo: torch.Tensor):
        zero = lo + 8 * scale                  # the kernel's form: (q - 8) * scale + zero
        self.out_features, self.in_features = codes.shape
        self.packed = torch.ops.aten._convert_weight_to_int4pack_for_cpu(codes.contiguous(), 1)
        # [K/32, N, 2]: the kernel's layout of scales and zeros.
        self.scales_zeros = torch.stack([scale.t(), zero.t()], -1).contiguous().to(torch.bfloat16)

    @classmethod
    def from_weight(cls, weight: torch.Tensor) -> tuple[Int4Linear, float]:
        codes, scale, zero, err = _int4_groups(weight)
        return cls(codes, scale, zero), err

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        x2 = x.reshape(-1, shape[-1]).to(torch.bfloat16)
        y = torch.ops.aten._weight_int4pack_mm_for_cpu(x2, self.packed, GROUP, self.scales_zeros)
        return y.reshape(*shape[:-1], self.out_features)


class Int8AsInt4Linear:
    """An LM head whose rows are d * q (q in -127..127 per group of 32, the Q8_0 grid) as
    two 4-bit products: q + 128 = 16*hi + lo, so W = 16d*(hi - 8) + d*(lo - 8) + 8d."""

    def __init__(self, weight: torch.Tensor):
        n, k = weight.shape
        w = weight.float().reshape(n, k // GROUP, GROUP)
        d = w.abs().amax(-1) / 127
        safe = torch.where(d > 0, d, torch.ones_like(d))
        q = torch.round(w / safe.unsqueeze(-1)).clamp(-128, 127)
        self.max_error = float((q * d.unsqueeze(-1) - w).abs().max())
        u = (q + 128).to(torch.int32)
        hi, lo = (u // 16).reshape(n, k), (u % 16).reshape(n, k)
        self.hi = Int4Linear(hi, 16 * d, -128 * d)       # 16d*(hi-8) = 16d*hi - 128d
        self.lo = Int4Linear(lo, d, torch.zeros_like(d))
        self.out_features = n

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.hi(x).float() + self.lo(x).float()


class Int8RowLinear:
    """An approximate LM head for greedy draft verification without bfloat16 passes: int8
    weights with one bfloat16 scale per row, in torch's weight-only int8 kernel (bfloat16
    activations). At 2 threads here, 17 rows cost 31 ms against 49 ms for the two exact
    4-bit products (:class:`Int8AsInt4Linear`), 1 row 5 against 7 ms. Q8_0 has a scale
    per group of 32, so one per row rounds (``max_error``); the best ``RESCORE_TOP``
    logits are re-scored exactly in float32 after it, as after every head."""

    def __init__(self, weight: torch.Tensor):
        w = weight.detach().float()
        # the scale as bfloat16 holds it, so only the codes round
        scale = (w.abs().amax(1).clamp_min(1e-30) / 127).to(torch.bfloat16)
        codes = torch.round(w / scale.float().unsqueeze(1)).clamp(-127, 127)
        self.max_error = float((codes * scale.float().unsqueeze(1) - w).abs().max())
        self.codes = codes.to(torch.int8).contiguous()
        self.scales = scale
        self.out_features = w.shape[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        y = torch.ops.aten._weight_int8pack_mm(x.reshape(-1, shape[-1]).to(torch.bfloat16),
                                               self.codes, self.scales)
        return y.reshape(*shape[:-1], self.out_features).float()


class Bf16Linear:
    """y = x @ W^T with W rounded to bfloat16, pre-packed for oneDNN (AMX tiles or
    AVX512-BF16; the figures below are AMX's).

    Its cost hardly grows with the number of tokens (17 tokens: 18 ms for the 120 block
    matrices, 440 tokens: 73 ms, against 42 and 756 ms in the int4 kernel), so passes of
    many tokens (draft verification, the prompt) use it; single-token steps keep the int4
    kernel (7 against 17 ms). Products accumulate in float32; inputs, weights and outputs
    are bfloat16. Q4_1 levels ``d*q + m`` need up to ~16 significant bits, bfloat16 has 8,
    so the weights round (``max_error``, relative to each matrix's largest weight).
    """

    def __init__(self, weight: torch.Tensor):
        w = weight.detach().to(torch.bfloat16).contiguous()
        ref = weight.detach().float()
        self.max_error = float((w.float() - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
        self.exact_fraction = float((w.float() == ref).float().mean())
        self.out_features = w.shape[0]
        self.packed = torch.ops.mkldnn._reorder_linear_weight(w, BF16_PACK_HINT)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._linear_pointwise(x.to(torch.bfloat16), self.packed, None,
                                                  "none", [], "")


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


@dataclass
class _Block:
    qkv: Int4Linear
    o: Int4Linear
    gate_up: Int4Linear
    down: Int4Linear
    norm1: torch.Tensor
    norm2: torch.Tensor
    eps1: float
    eps2: float
    #: The same four matrices in bfloat16 (None: bfloat16 passes are off).
    bf16: tuple[Bf16Linear, Bf16Linear, Bf16Linear, Bf16Linear] | None = None

    @property
    def int4(self) -> tuple[Int4Linear, Int4Linear, Int4Linear, Int4Linear]:
        return self.qkv, self.o, self.gate_up, self.down


class FastKV:
    """Preallocated keys/values [B, kv_heads, capacity, head_dim] per layer (``dtype``:
    float32, or bfloat16, which halves what each pass reads and lets attention run in
    bfloat16).

    ``length`` tokens are valid in every row; ``valid`` [B, capacity] marks which of them
    are real (left padding of a batch is False). Cropping is moving ``length`` back.
    """

    def __init__(self, num_layers: int, batch: int, kv_heads: int, capacity: int,
                 head_dim: int, dtype: torch.dtype = torch.float32):
        shape = (batch, kv_heads, capacity, head_dim)
        self.keys = [torch.zeros(shape, dtype=dtype) for _ in range(num_layers)]
        self.values = [torch.zeros(shape, dtype=dtype) for _ in range(num_layers)]
        self.valid = torch.zeros(batch, capacity, dtype=torch.bool)
        self.length = 0
        self.capacity = capacity
        self.dtype = dtype

    @classmethod
    def from_cache(cls, cache, mask: torch.Tensor, capacity: int,
                   dtype: torch.dtype = torch.float32) -> FastKV:
        """Copy a transformers cache (DynamicCache) and its attention mask [B, L]."""
        layers = cache.layers
        k0 = layers[0].keys
        batch, kv_heads, length, head_dim = k0.shape
        if mask.shape != (batch, length):
            raise ValueError(f"mask {tuple(mask.shape)} does not match the cache ({batch}, {length})")
        kv = cls(len(layers), batch, kv_heads, max(capacity, length), head_dim, dtype)
        for i, layer in enumerate(layers):
            kv.keys[i][:, :, :length] = layer.keys
            kv.values[i][:, :, :length] = layer.values
        kv.valid[:, :length] = mask.bool()
        kv.length = length
        return kv

    def crop(self, length: int) -> None:
        self.length = length


class FastDecoder:
    """The decode-step forward of a Llama-architecture model (see the module docstring)."""

    def __init__(self, model: Any, bf16_tokens: int = 0,
                 kv_dtype: torch.dtype = torch.float32):
        # A transformers LlamaForCausalLM; its submodules are reached by attribute.
        config = model.config
        inner = model.model
        self.num_layers = int(config.num_hidden_layers)
        self.hidden = int(config.hidden_size)
        self.heads = int(config.num_attention_heads)
        self.kv_heads = int(getattr(config, "num_key_value_heads", self.heads))
        self.head_dim = int(getattr(config, "head_dim", None) or self.hidden // self.heads)
        self.rotary = inner.rotary_emb
        self.embed = inner.embed_tokens.weight          # float32 [V, H]
        self.final_norm = inner.norm.weight
        self.final_eps = float(inner.norm.variance_epsilon)
        self.lm_head_weight = model.lm_head.weight       # float32, for the exact re-score
        #: Passes of at least this many tokens (rows x tokens) use the bfloat16 weights;
        #: 0: never (every pass in the int4 kernel).
        self.bf16_tokens = bf16_tokens
        #: The dtype of the KV caches it decodes on (:meth:`new_kv`, :meth:`kv_from_cache`).
        self.kv_dtype = kv_dtype
        self.max_error = 0.0
        #: bfloat16 weights: largest rounding error relative to each matrix's largest
        #: weight, and the fraction of weights bfloat16 holds exactly (0 / 1 when off).
        self.bf16_max_error = 0.0
        self.bf16_exact_fraction = 1.0
        exact: list[float] = []
        self.blocks: list[_Block] = []
        for layer in inner.layers:
            att, mlp = layer.self_attn, layer.mlp
            qkv_w = torch.cat([att.q_proj.weight, att.k_proj.weight, att.v_proj.weight], 0)
            gate_up_w = torch.cat([mlp.gate_proj.weight, mlp.up_proj.weight], 0)
            weights = (qkv_w, att.o_proj.weight, gate_up_w, mlp.down_proj.weight)
            lins = []
            for w in weights:
                codes, scale, lo, err = _int4_groups(w)
                self.max_error = max(self.max_error, err)
                lins.append(Int4Linear(codes, scale, lo))
            bf16 = None
            if bf16_tokens > 0:
                b0, b1, b2, b3 = (Bf16Linear(w) for w in weights)
                bf16 = (b0, b1, b2, b3)
                self.bf16_max_error = max([self.bf16_max_error] + [b.max_error for b in bf16])
                exact.extend(b.exact_fraction for b in bf16)
            self.blocks.append(_Block(lins[0], lins[1], lins[2], lins[3],
                                      layer.input_layernorm.weight,
                                      layer.post_attention_layernorm.weight,
                                      float(layer.input_layernorm.variance_epsilon),
                                      float(layer.post_attention_layernorm.variance_epsilon),
                                      bf16))
        self.lm_head = Int8AsInt4Linear(self.lm_head_weight)
        self.lm_head_error = self.lm_head.max_error
        self.lm_head_bf16 = Bf16Linear(self.lm_head_weight) if bf16_tokens > 0 else None
        #: Without bfloat16 passes, a greedy draft's verification (``picks_only``) takes
        #: this cheaper approximate int8 head; everything else keeps the exact one.
        self.lm_head_rows = (Int8RowLinear(self.lm_head_weight)
                             if bf16_tokens <= 0 and hasattr(torch.ops.aten, "_weight_int8pack_mm")
                             else None)
        if exact:
            self.bf16_exact_fraction = sum(exact) / len(exact)
        self.scaling = self.head_dim ** -0.5

    def new_kv(self, batch: int, capacity: int) -> FastKV:
        """An empty KV cache for this model."""
        return FastKV(self.num_layers, batch, self.kv_heads, capacity, self.head_dim,
                      self.kv_dtype)

    def kv_from_cache(self, cache, mask: torch.Tensor, capacity: int) -> FastKV:
        """A copy of a transformers cache (the float32 model's prefix or prefill)."""
        return FastKV.from_cache(cache, mask, capacity, self.kv_dtype)

    @torch.inference_mode()
    def forward(self, ids: torch.Tensor, positions: torch.Tensor, kv: FastKV,
                offsets: dict[int, torch.Tensor] | None = None,
                last_only: bool = True, valid: torch.Tensor | None = None,
                picks_only: bool = False) -> torch.Tensor:
        """Logits [B, T or 1, V] (float32) for ``ids`` [B, T] at ``positions`` [B, T];
        extends ``kv`` by T tokens. ``offsets``: {layer: [B, hidden]}. ``valid`` [B, T]:
        which new tokens are real (a left-padded prompt); None: all of them.
        ``picks_only``: the caller takes only each position's argmax (a greedy draft's
        verification), so a pass of several positions may use the approximate int8 head
        (``lm_head_rows``): the re-scored best logits are exact, the others are not."""
        b, t = ids.shape
        start = kv.length
        end = start + t
        if end > kv.capacity:
            raise ValueError(f"fast KV cache full ({kv.capacity} tokens)")
        kv.valid[:, start:end] = True if valid is None else valid.bool()
        kv.length = end
        h = self.embed[ids]                          # [B, T, H], a new tensor: added into in place
        cos, sin = self.rotary(h, positions)
        cos, sin = cos.unsqueeze(2), sin.unsqueeze(2)             # [B, T, 1, D]
        # Causal over the new tokens, padding masked: [B, 1, T, end].
        if t == 1 and bool(kv.valid[:, :end].all()):
            mask = None
        else:
            key_pos = torch.arange(end)
            query_pos = (start + torch.arange(t)).view(-1, 1)
            causal = key_pos.view(1, -1) <= query_pos                            # [T, end]
            # Every query sees itself: a pad query with no real key before it would
            # otherwise get NaN, and its NaN value would reach real rows through 0 * NaN.
            seen = ((kv.valid[:, None, :end] & causal[None])
                    | (key_pos.view(1, -1) == query_pos)[None]).unsqueeze(1)
            # additive, in the cache's dtype: SDPA's CPU kernel converts a boolean mask
            # per call (measured: 27 against 22 ms for 30 layers of 17 queries, 1.5k keys)
            mask = torch.zeros(seen.shape, dtype=kv.dtype).masked_fill_(~seen, float("-inf"))
        nq, nk, hd = self.heads, self.kv_heads, self.head_dim
        offsets = offsets or {}
        use_bf16 = self.bf16_tokens > 0 and b * t >= self.bf16_tokens
        rms_norm = torch.nn.functional.rms_norm
        hidden = (self.hidden,)
        for i, blk in enumerate(self.blocks):
            lins: tuple[_Linear, ...] = blk.bf16 if use_bf16 and blk.bf16 else blk.int4
            qkv_l, o_l, gate_up_l, down_l = lins
            qkv = qkv_l(rms_norm(h, hidden, blk.norm1, blk.eps1)).float()
            # Queries and keys rotated together, in [B, T, heads, D]: one rotation per block.
            qk = qkv[..., :(nq + nk) * hd].view(b, t, nq + nk, hd)
            qk = qk * cos + _rotate_half(qk) * sin
            q = qk[:, :, :nq].transpose(1, 2).to(kv.dtype)
            kv.keys[i][:, :, start:end] = qk[:, :, nq:].transpose(1, 2)
            kv.values[i][:, :, start:end] = qkv[..., (nq + nk) * hd:].view(b, t, nk, hd).transpose(1, 2)
            att = torch.nn.functional.scaled_dot_product_attention(
                q, kv.keys[i][:, :, :end], kv.values[i][:, :, :end], attn_mask=mask,
                scale=self.scaling, enable_gqa=nq != nk)
            # (the projections take bfloat16 inputs: a float32 attention output rounds here)
            h += o_l(att.transpose(1, 2).reshape(b, t, nq * hd))     # bf16 added into float32
            gu = gate_up_l(rms_norm(h, hidden, blk.norm2, blk.eps2))
            inter = gu.shape[-1] // 2
            h += down_l(torch.nn.functional.silu(gu[..., :inter].float()) * gu[..., inter:])
            off = offsets.get(i)
            if off is not None:
                h += off.view(b, 1, -1)
        if last_only:
            h = h[:, -1:]
        h = torch.nn.functional.rms_norm(h, (self.hidden,), self.final_norm, self.final_eps)
        rows = h.shape[0] * h.shape[1]
        if self.lm_head_bf16 is not None and rows >= BF16_HEAD_ROWS:
            logits = self.lm_head_bf16(h).float()
        elif picks_only and self.lm_head_rows is not None and rows > 1:
            logits = self.lm_head_rows(h)
        else:
            logits = self.lm_head(h)
        # Exact float32 logits for the best candidates: greedy picks are float32 argmaxes.
        top = torch.topk(logits, RESCORE_TOP, dim=-1).indices        # [B, T', k]
        exact = (self.lm_head_weight[top] * h.unsqueeze(-2)).sum(-1)
        logits.scatter_(-1, top, exact)
        return logits


def build_fast_decoder(model: Any, bf16_tokens: int = 0, kv_dtype: torch.dtype = torch.float32
                       ) -> tuple[FastDecoder | None, str]:
    """A FastDecoder for this model, or (None, why not). ``bf16_tokens`` > 0: passes of
    that many tokens or more use bfloat16 weights (see :class:`Bf16Linear`), if the CPU
    multiplies bfloat16 natively (:func:`bf16_products_available`; otherwise every pass
    runs in the int4 kernel, and a log line says why)."""
    config = model.config
    if getattr(config, "model_type", None) != "llama":
        return None, f"model type {getattr(config, 'model_type', None)!r} is not llama"
    if not hasattr(torch.ops.aten, "_weight_int4pack_mm_for_cpu"):
        return None, "this torch has no _weight_int4pack_mm_for_cpu"
    if next(model.parameters()).device.type != "cpu":
        return None, "the model is not on the CPU"
    if int(config.hidden_size) % GROUP or int(config.intermediate_size) % GROUP:
        return None, f"hidden/intermediate sizes are not multiples of {GROUP}"
    if getattr(config, "attention_bias", False) or getattr(config, "mlp_bias", False):
        return None, "biases in attention or MLP"
    if bf16_tokens > 0:
        ok, why = bf16_products_available()
        if not ok:
            log.info("bfloat16 passes off: %s", why)
            bf16_tokens = 0
    try:
        return FastDecoder(model, bf16_tokens, kv_dtype), ""
    except Exception as e:   # an unexpected layout: decode with the float32 model instead
        log.warning("fast decoder unavailable: %s", e)
        return None, str(e)


@dataclass
class RowAgreement:
    """How one row's fast decoding compares with float32 along the float32 greedy path."""

    #: Positions (of ``new_tokens``) where both decoders pick the same greedy token; the
    #: greedy continuations are identical iff this is all of them.
    agreeing: int
    new_tokens: int
    #: First position where the picks differ (None: identical continuation).
    first_difference: int | None
    #: Total variation between the two next-token distributions, max and mean over positions.
    max_tv: float
    mean_tv: float
    #: At each position where the picks differ: float32's logit of its own pick minus its
    #: logit of the fast decoder's pick (how near a tie float32 itself was there).
    gaps: list[float]


@computes
@torch.inference_mode()
def decoder_agreement(engine, prompts, steerings, new_tokens: int, *, one_pass: bool = False,
                      fast_prefill: bool = False) -> list[RowAgreement]:
    """Float32 greedy decoding of each row, and the fast decoder teacher-forced along it.

    The fast decoder's greedy continuation equals float32's exactly when its pick agrees
    at every position of the float32 path (by induction), so one batched pass of each
    measures both the identity and the distance of the distributions. By default both
    start from the same float32 prefill and the fast decoder steps one token at a time
    (int4 single-token steps). ``one_pass``: it reads the whole path in one pass instead,
    the arithmetic of a prompt-lookup draft's verification (bfloat16 weights when that
    pass is long enough). ``fast_prefill``: the prompt runs through the fast decoder too,
    as :meth:`SteerEngine.generate` does with ``STEERPOSER_LLM_FAST_PREFILL``.
    """
    from services.llm_steer.engine import _FastSteps, _FloatSteps  # engine imports us
    if engine.fast is None:
        raise ValueError(f"no fast decoder: {engine.fast_reason}")
    with engine.lock:
        rows = engine._row_steering(steerings, len(prompts))
        prefix_ids, row_ids, plan, cache, _, _ = engine._prepare(
            list(prompts), rows, False, None, [], None, False, new_tokens)
        fast_first = None
        if fast_prefill:
            # reads the prefix cache (copies it into its own buffers), never writes it
            prompt = engine._fast_prefill(prefix_ids, row_ids, plan, cache, new_tokens)
            if prompt is None:
                raise ValueError("the fast prefill is off (no bfloat16 passes)")
            fast_first, fast, _, _ = prompt
        logits, cache, mask, next_pos, _ = engine._prefill(prefix_ids, row_ids, plan, cache)
        if not fast_prefill:
            fast = _FastSteps(engine, engine.fast, cache, mask, plan, new_tokens)   # copies the KV
        ref = _FloatSteps(engine, cache, mask, plan)
        ref_logits = [logits]
        pos = next_pos.view(-1, 1)
        path = []
        for i in range(new_tokens - 1):
            path.append(ref_logits[-1].argmax(-1, keepdim=True))
            ref_logits.append(ref.step(path[-1], pos + i)[:, -1])
        fast_logits = [logits if fast_first is None else fast_first]
        if one_pass and path:
            tokens = torch.cat(path, 1)
            positions = pos + torch.arange(tokens.shape[1]).view(1, -1)
            out = fast.step(tokens, positions, last_only=False)
            fast_logits.extend(out[:, j] for j in range(out.shape[1]))
        else:
            for i, token in enumerate(path):
                fast_logits.append(fast.step(token, pos + i)[:, -1])
    out = []
    for b in range(len(prompts)):
        picks_ref = [int(x[b].argmax()) for x in ref_logits]
        picks_fast = [int(x[b].argmax()) for x in fast_logits]
        tv = [0.5 * float((torch.softmax(r[b], -1) - torch.softmax(f[b], -1)).abs().sum())
              for r, f in zip(ref_logits, fast_logits)]
        diff = next((i for i, (a, c) in enumerate(zip(picks_ref, picks_fast)) if a != c), None)
        gaps = [float(r[b, a] - r[b, c]) for r, a, c in zip(ref_logits, picks_ref, picks_fast)
                if a != c]
        out.append(RowAgreement(sum(a == c for a, c in zip(picks_ref, picks_fast)), new_tokens,
                                diff, max(tv), sum(tv) / len(tv), gaps))
    return out
