"""`ilsrd`'s inference network rewritten for fewer operations: the same function as
`ILSRDPolicy.dense_chunk`, in about half the ONNX nodes and a fifth fewer multiply-adds. It runs
the PyTorch path's trace (`ILSRDPolicy.trace_inference`) and, with the processors' affine maps
and the clip folded in, the exported graph (`ilsrd-export`).

At batch 1 a step is mostly per-operation overhead, so the rewrite removes operations, exactly
(up to float rounding; tests compare it with `dense_chunk`, `ilsrd-export` verifies its graph
against the PyTorch policy before writing it):
- every per-channel affine map (normalisation of the state, the policy's own un-normalisation,
  the decode's re-normalisation, the postprocessor's un-normalisation) is folded into the
  neighbouring linear layer or into one scale and offset;
- the state encoder's error to the target is one matrix (q̂⁻¹ ⊗ q is linear in q), its tiling
  and scaling another;
- the encoder's first memory token φ_z(0) is φ_z's bias (z = 0 at inference), a constant;
- with identical decoder queries (ADT or zeros) and positions on queries and keys only
  (`positional_embedding="act"`), the first decoder layer's self-attention averages identical
  values: its output is out_proj(v_proj(query)) for every token, so it runs on one token;
- attention runs batch-first on packed projections, 1/√d_head folded into W_q, the key bias
  dropped (softmax ignores it) and the output bias moved onto the values (`Attention`);
- the knots' interpolation to every step is one matrix (`densify` of the identity).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from ...envs import dynamics as dyn
from .modeling_ilsrd import KEEP_OUT_SCALES, densify, keep_out_features


def _affine(fn, size: int) -> tuple[Tensor, Tensor]:
    """(scale, offset) of a per-channel affine map fn on (1, size) tensors: fn(x) = scale·x + offset."""
    offset = fn(torch.zeros(1, size))[0]
    return fn(torch.ones(1, size))[0] - offset, offset


def _const(t: Tensor) -> Tensor:
    return t.detach().clone().float()


def scaled_attention(q: Tensor, k: Tensor, v: Tensor, heads: int) -> Tensor:
    """Softmax attention of batch-first q (B, Tq, d), its 1/√d_head already in, over k, v
    (B, Tk, d) with `heads` heads → (B, Tq, d)."""
    def split(x):
        return x.unflatten(-1, (heads, -1)).transpose(1, 2)

    return F.scaled_dot_product_attention(split(q), split(k), split(v), scale=1.0).transpose(1, 2).flatten(2)


class Attention(nn.Module):
    """nn.MultiheadAttention (sequence-first, positions on queries and keys) as batch-first
    projections with the constants folded: q = x W_q' + C_q (C_q = (P_q W_q + b_q)/√d_head),
    k = x W_k + P_k W_k (b_k shifts every score of a query alike: softmax drops it), and
    v = x W_v + β: weights that sum to 1 pass a bias of the values through, so the output's
    bias is moved onto them (β W_o = b_o + b_v W_o), where it costs no node. β needs W_o
    inverted: kept only for a W_o with condition number below FOLD_CONDITION."""

    FOLD_CONDITION = 1e4  # β's float32 rounding, |β| ≤ cond·|b| times 6e-8, stays far below the tolerance

    def __init__(self, mha: nn.MultiheadAttention, q_pos: Tensor | None, k_pos: Tensor | None, attend=scaled_attention):
        super().__init__()
        d, self.heads, self.attend = mha.embed_dim, mha.num_heads, attend
        w, b = _const(mha.in_proj_weight), _const(mha.in_proj_bias)
        scale = (d // self.heads) ** -0.5
        wq, wk, wv = (w[i * d:(i + 1) * d].T * s for i, s in enumerate((scale, 1.0, 1.0)))
        bq, bv = b[:d] * scale, b[2 * d:]
        w_out = _const(mha.out_proj.weight)
        b_out = _const(mha.out_proj.bias) + w_out @ bv  # the output's bias, values without one
        self.register_buffer("w_out", w_out.T.contiguous())
        self.register_buffer("w_vout", (wv @ self.w_out).contiguous())  # the whole map when every value is one token
        self.register_buffer("b_vout", b_out)
        folds = torch.linalg.cond(w_out.double()) < self.FOLD_CONDITION
        beta = torch.linalg.solve(w_out.double(), b_out.double()).float() if folds else torch.zeros(d)
        self.register_buffer("b_out", None if folds else b_out.clone())  # a buffer of its own: tracing refuses shared ones
        self.register_buffer("w_q", wq.contiguous())
        self.register_buffer("c_q", bq if q_pos is None else q_pos @ wq + bq)
        self.register_buffer("w_kv", torch.cat([wk, wv], 1).contiguous())
        self.register_buffer("c_kv", torch.cat([torch.zeros(d), beta]) if k_pos is None
                             else torch.cat([k_pos @ wk, beta.expand_as(k_pos)], -1))
        if q_pos is k_pos:  # self-attention: q, k and v from one product
            self.register_buffer("w_qkv", torch.cat([self.w_q, self.w_kv], 1).contiguous())
            self.register_buffer("c_qkv", torch.cat([self.c_q, self.c_kv], -1))

    def forward(self, x_q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        return self.mix(x_q @ self.w_q + self.c_q, k, v)

    def mix(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        out = self.attend(q, k, v, self.heads) @ self.w_out
        return out if self.b_out is None else out + self.b_out

    def self_attention(self, x: Tensor) -> Tensor:
        return self.mix(*(x @ self.w_qkv + self.c_qkv).chunk(3, dim=-1))

    def of_identical_values(self, x: Tensor) -> Tensor:
        """The output when every value token is x (…, d): weights that sum to 1 average them to x."""
        return x @ self.w_vout + self.b_vout


def _shifted_norm(norm: nn.LayerNorm, shift: Tensor) -> nn.LayerNorm:
    """A copy of `norm` whose output is `shift` (…, d) larger (its β + shift)."""
    out = nn.LayerNorm(norm.normalized_shape, eps=norm.eps)
    out.weight.data, out.bias.data = _const(norm.weight), _const(norm.bias) + shift
    return out


class FeedForward(nn.Module):
    """An ACT layer's linear2(activation(linear1(x))) + x, its input x from the LayerNorm `norm`
    (post-norm). linear2's bias b₂ moves into that LayerNorm (x' = x + b₂, linear1's bias takes
    −W₁b₂), where it costs no operation; `norm` is the shifted copy to use in its place."""

    def __init__(self, layer, norm: nn.LayerNorm):
        super().__init__()
        b2 = _const(layer.linear2.bias)
        self.norm = _shifted_norm(norm, b2)
        self.activation = layer.activation
        self.register_buffer("w1", _const(layer.linear1.weight))  # (out, in), as F.linear takes it
        self.register_buffer("b1", _const(layer.linear1.bias) - _const(layer.linear1.weight) @ b2)
        self.register_buffer("w2", _const(layer.linear2.weight).T.contiguous())

    def forward(self, x: Tensor) -> Tensor:
        """x: the output of `self.norm` → x + FFN, as the layer's x + FFN(x − b₂)."""
        return x + self.activation(F.linear(x, self.w1, self.b1)) @ self.w2


def _ffn(layer, x: Tensor) -> Tensor:
    return layer.linear2(layer.activation(layer.linear1(x)))


class EncoderLayer(nn.Module):
    """ACTEncoderLayer, batch-first, at inference (no dropout, no padding)."""

    def __init__(self, layer, pos: Tensor | None, attend):
        super().__init__()
        self.layer, self.attn, self.pre_norm = layer, Attention(layer.self_attn, pos, pos, attend), layer.pre_norm
        self.ffn = None if self.pre_norm else FeedForward(layer, layer.norm1)

    def forward(self, x: Tensor) -> Tensor:
        ly = self.layer
        x = x + self.attn.self_attention(ly.norm1(x) if self.pre_norm else x)
        if self.pre_norm:
            return x + _ffn(ly, ly.norm2(x))
        return ly.norm2(self.ffn(self.ffn.norm(x)))


class DecoderLayer(nn.Module):
    """ACTDecoderLayer, batch-first, at inference. `identical_queries`: every query token is the
    same (B, 1, d) row and positions touch queries and keys only, so the self-attention is
    computed on that one row (see the module docstring)."""

    def __init__(self, layer, pos: Tensor | None, memory_pos: Tensor | None, identical_queries: bool, attend):
        super().__init__()
        self.layer, self.pre_norm, self.identical = layer, layer.pre_norm, identical_queries
        self.self_attn = Attention(layer.self_attn, pos, pos, attend)
        self.cross_attn = Attention(layer.multihead_attn, pos, memory_pos, attend)
        self.ffn = None if self.pre_norm else FeedForward(layer, layer.norm2)
        if identical_queries:
            self.register_buffer("skip_vout", (torch.eye(len(self.self_attn.b_vout)) + self.self_attn.w_vout).T.contiguous())

    def forward(self, x: Tensor, memory_k: Tensor, memory_v: Tensor) -> Tensor:
        ly = self.layer
        if self.identical and not self.pre_norm:  # x + (x W_vout + b) = x (I + W_vout) + b
            x = y = ly.norm1(F.linear(x, self.skip_vout, self.self_attn.b_vout))
        else:
            y = ly.norm1(x) if self.pre_norm else x
            x = x + (self.self_attn.of_identical_values(y) if self.identical else self.self_attn.self_attention(y))
            if self.pre_norm:
                y = ly.norm2(x)
            else:
                x = y = ly.norm1(x)
        x = x + self.cross_attn(y, memory_k, memory_v)
        if self.pre_norm:
            return x + _ffn(ly, ly.norm3(x))
        return ly.norm3(self.ffn(self.ffn.norm(x)))


class CompactNetwork(nn.Module):
    """`ILSRDPolicy.dense_chunk` of a policy with `prediction="action"`, rewritten: normalised
    states (B, 13) → dense chunk (B, horizon, 6) of normalised actions. With `normalize` (physical
    → normalised state, per channel affine) it takes physical states instead, with `unnormalize`
    (normalised → output action, per channel affine) it returns those units, and with `bounds`
    (low, high) it clamps them. `attend` computes the attention (`scaled_attention`'s signature).
    A policy with `history_steps` > 0 is refused: its input is more than the state."""

    def __init__(self, policy, normalize=None, unnormalize=None, bounds=None, attend=scaled_attention):
        super().__init__()
        config, model = policy.config, policy.model
        if config.history_steps:
            raise ValueError(f"CompactNetwork takes the state alone: history_steps must be 0, got {config.history_steps}")
        # normalised state = a ⊙ x + b; the policy's physical state = p ⊙ x + c.
        a, b = _affine(normalize, dyn.STATE_DIM) if normalize else (torch.ones(dyn.STATE_DIM), torch.zeros(dyn.STATE_DIM))
        p, c = _affine(lambda x: policy._unnorm_state(x * a + b), dyn.STATE_DIM)
        enc = model.state_encoder
        w = _const(enc.proj.weight)
        self.multiscale = enc.multiscale
        self.state_proj = nn.Linear(dyn.STATE_DIM, config.dim_model)  # ψ_s's state columns, a and b folded in
        self.state_proj.weight.data = w[:, :dyn.STATE_DIM] * a
        self.state_proj.bias.data = _const(enc.proj.bias) + w[:, :dyn.STATE_DIM] @ b
        if self.multiscale:
            # e = L(p ⊙ x + c): r − r̂, v, q_e = q̂⁻¹ ⊗ q (linear in q: row i is q̂⁻¹ ⊗ e_i), ω.
            lin = torch.eye(dyn.STATE_DIM)
            lin[6:10, 6:10] = torch.tensor([dyn.quat_mul(enc.target_conj.tolist(), unit) for unit in torch.eye(4).tolist()])
            offset = torch.zeros(dyn.STATE_DIM)
            offset[:3] = -enc.target_position
            self.error = nn.Linear(dyn.STATE_DIM, dyn.STATE_DIM)
            self.error.weight.data = (p[:, None] * lin).T.contiguous()
            self.error.bias.data = c @ lin + offset
            # columns: 0-5 r − r̂, v; 6 q_e,w; 7-9 q_e vector; 10-12 ω → the 12 error features, tiled / scales
            k = len(enc.scales) // 12
            pick = torch.zeros(13, 12)
            for col, row in enumerate((0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12)):
                pick[row, col] = 1.0
            self.register_buffer("features", (pick.tile(1, k) / enc.scales).contiguous())
            flip = torch.ones(13)
            flip[7:10] = -1.0
            self.register_buffer("flip", flip)
            self.register_buffer("feature_weight", w[:, dyn.STATE_DIM:dyn.STATE_DIM + len(enc.scales)].T.contiguous())
        self.keep_out = enc.keep_out
        if self.keep_out:  # the physical r, v (p ⊙ x + c) → `keep_out_features`, ψ_s's last columns
            self.keep_out_radius = enc.keep_out_radius
            self.register_buffer("physical_scale", p[:6].contiguous())
            self.register_buffer("physical_offset", c[:6].contiguous())
            self.register_buffer("keep_out_weight", w[:, -len(KEEP_OUT_SCALES):].T.contiguous())
        # Encoder memory tokens: [φ_z(0), ψ_s(s)] (+ positions on queries and keys).
        self.register_buffer("memory_first", torch.stack([_const(model.latent_proj.bias), torch.zeros(config.dim_model)]))
        self.register_buffer("memory_select", torch.tensor([[0.0], [1.0]]))
        paper = model.paper_positions
        pos = _const(model.decoder_pos.weight)  # P_ADT (n, d)
        memory_pos = None if paper else _const(model.memory_pos.weight)
        self.encoder = nn.ModuleList(EncoderLayer(ly, memory_pos, attend) for ly in model.encoder.layers)
        self.encoder_norm = model.encoder.norm
        identical = config.decoder_target in ("anchored", "zero") and not paper
        self.decoder = nn.ModuleList(DecoderLayer(ly, None if paper else pos, memory_pos, identical and i == 0, attend)
                                     for i, ly in enumerate(model.decoder.layers))
        # The head's bias as a shift of the decoder's last LayerNorm: δ with W_head δ = b_head (6 × d, rank 6);
        # with the asinh decode its gain g in the head too: sinh(clamp(u, −1, 1)·g) = sinh(clamp(u·g, −g, g)).
        self.asinh = config.action_transform == "asinh"
        gain = _const(policy.transform_gain) if self.asinh else torch.ones(dyn.ACTION_DIM)
        w_head, b_head = _const(model.head.weight) * gain[:, None], _const(model.head.bias) * gain
        delta = torch.linalg.lstsq(w_head.double(), b_head.double()[:, None]).solution[:, 0].float()
        self.head_folded = bool(torch.allclose(w_head @ delta, b_head, rtol=1e-5, atol=1e-7))
        self.decoder_norm = _shifted_norm(model.decoder.norm, delta) if self.head_folded else model.decoder.norm
        self.register_buffer("w_head", w_head.T.contiguous())
        self.register_buffer("b_head", None if self.head_folded else b_head)
        self.register_buffer("gain", gain)
        # Every decoder layer's cross-attention keys and values from one product with the memory.
        self.register_buffer("w_memory", torch.cat([ly.cross_attn.w_kv for ly in self.decoder], 1).contiguous())
        self.register_buffer("c_memory", torch.cat([ly.cross_attn.c_kv for ly in self.decoder], -1))
        self.target = config.decoder_target
        if self.target == "learnable":
            self.register_buffer("learned_target", _const(model.learned_target)[:, 0][None])
        self.register_buffer("input_pos", pos[None] if paper else None)  # the paper's positions: once, at the input
        # Decode: the head's u → physical knots (asinh) → every step (one matrix) → the output's units.
        n = config.chunk_size
        self.register_buffer("interpolation", densify(torch.eye(n)[None], config.chunk_stride)[0])  # (horizon, n)

        def to_output(x):
            x = policy._norm_action(x) if self.asinh else x
            return unnormalize(x) if unnormalize else x

        out_scale, out_offset = _affine(to_output, dyn.ACTION_DIM)
        if self.asinh:  # the decode's scale, through the interpolation (rows sum to 1): one Mul
            out_scale = out_scale * _const(policy.transform_scale)
        self.register_buffer("out_scale", out_scale)
        self.register_buffer("out_offset", out_offset)
        self.bounded = bounds is not None
        if self.bounded:
            self.register_buffer("low", torch.as_tensor(bounds[0], dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(bounds[1], dtype=torch.float32))

    def state_embedding(self, x: Tensor) -> Tensor:
        """ψ_s(s) (B, d) from the input state (B, 13)."""
        s = self.state_proj(x)
        if self.multiscale:
            e = self.error(x)
            e = torch.where(e[:, 6:7] < 0, e * self.flip, e)  # the q_e,w ≥ 0 hemisphere
            s = torch.addmm(s, torch.tanh(e @ self.features), self.feature_weight)
        if self.keep_out:
            physical = torch.addcmul(self.physical_offset, x[:, :6], self.physical_scale)
            s = torch.addmm(s, keep_out_features(physical, self.keep_out_radius), self.keep_out_weight)
        return s

    def forward(self, state: Tensor) -> Tensor:
        s = self.state_embedding(state)
        memory = s[:, None] * self.memory_select + self.memory_first  # (B, 2, d)
        for layer in self.encoder:
            memory = layer(memory)
        memory = self.encoder_norm(memory)
        if self.target == "anchored":
            x = s[:, None]
        elif self.target == "zero":
            x = torch.zeros_like(s)[:, None]
        else:
            x = self.learned_target.expand(s.shape[0], -1, -1)
        if self.input_pos is not None:
            x = x + self.input_pos
        keys_values = (memory @ self.w_memory + self.c_memory).chunk(2 * len(self.decoder), dim=-1)
        for i, layer in enumerate(self.decoder):  # (B, 1, d) → (B, n, d) at the first cross-attention's positions
            x = layer(x, *keys_values[2 * i:2 * i + 2])
        u = self.decoder_norm(x) @ self.w_head  # (B, n, 6)
        u = u if self.b_head is None else u + self.b_head
        knots = torch.sinh(torch.clamp(u, -self.gain, self.gain)) if self.asinh else u
        chunk = torch.addcmul(self.out_offset, self.interpolation @ knots, self.out_scale)
        return torch.clamp(chunk, self.low, self.high) if self.bounded else chunk
