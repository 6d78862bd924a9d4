"""The `ilsrd` policy: IL-SRD (§3.3) on LeRobot ACT's transformer layers and temporal ensembler.

CVAE: ψ_s (state) and ψ_a (target) project into one d-dimensional space; a transformer encoder
over [ψ_s(s), ψ_a(a₁), …, ψ_a(aₙ)] + P_VAE gives μ and log σ² from the state token; z is
reparameterised in training and 0 at inference. Decoder memory M = [φ_z(z), ψ_s(s_t)] (through
`n_encoder_layers` of ACT's encoder); queries are the decoder target (ADT: ψ_s(s_t) repeated)
with P_ADT (in every layer, as ACT, or once at the input, as the paper: `positional_embedding`). The predicted knots are interpolated to a dense chunk and aggregated over time.

History (`history_steps` k > 0): M gets a third token η_h(h), a linear embedding of the
flattened history h (B, k, 20) of `ILSRDPolicy.history_input` (with "act" positions its own
learned memory position); the CVAE encoder is unchanged. Training takes h from LeRobot's delta
indices −k … −1, `select_action` rebuilds it from the observations it saw and the actions it
output since `reset()`, padded alike before the episode's first step. With history_encoding
"authority" η_h embeds `ILSRDPolicy.authority_estimate` of h instead (6 numbers; "thrust_authority":
its 3 velocity components).
"""

from __future__ import annotations

import warnings
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.act.modeling_act import (
    ACTDecoder,
    ACTEncoder,
    ACTTemporalEnsembler,
    create_sinusoidal_pos_embedding,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .configuration_ilsrd import ILSRDConfig
from ..common import require_dataset_stats
from ...envs import dynamics as dyn
from ...envs.task import SENSOR_NOISE_STD

HISTORY = "history"  # predict_action_chunk's batch key of the history input (select_action adds it)
HISTORY_FEATURES = dyn.STATE_DIM + dyn.ACTION_DIM + 1  # per past step: state − current state, action, pad flag
RESPONSE = [3, 4, 5, 10, 11, 12]  # the state components a one-step command moves: velocity, body rate
ESTIMATED = {"authority": slice(0, 6), "thrust_authority": slice(0, 3)}  # authority_estimate's components by encoding


# `keep_out_features`' scales: a gap of 5 m, a closing speed of 1 m/s, a deceleration of the 0.2 N/kg thrust bound.
KEEP_OUT_SCALES = (5.0, 1.0, 0.2)


def keep_out_features(state_phys: Tensor, keep_out_radius: float) -> Tensor:
    """(…, 3) from physical states (…, 13): tanh of the gap g = ‖r‖ − R to the chief's keep-out
    sphere (m), of the closing speed c = −r·v/‖r‖ on its centre (m/s) and of the deceleration
    max(c, 0)²/(2·g) (N/kg) that stops the deputy at the sphere, each over `KEEP_OUT_SCALES`
    (g floored at 1 mm, as inside the sphere the episode has ended)."""
    r, v = state_phys[..., :3], state_phys[..., 3:6]
    rho = torch.linalg.vector_norm(r, dim=-1, keepdim=True).clamp_min(1e-6)
    gap = (rho - keep_out_radius).clamp_min(1e-3)
    closing = -(r * v).sum(-1, keepdim=True) / rho
    need = closing.clamp_min(0.0).square() / (2.0 * gap)
    g, c, a = KEEP_OUT_SCALES
    return torch.tanh(torch.cat([gap / g, closing / c, need / a], dim=-1))


class StateEncoder(nn.Module):
    """ψ_s: a linear embedding of the normalised state and, with `multiscale_features`, of
    tanh(e / (c·tol)) for each scale factor c, where e is the physical error to the docking target
    (r − r̂ in m, v in m/s, the vector part of q̂⁻¹ ⊗ q in its q_w ≥ 0 hemisphere, ω in rad/s)
    and tol its docking tolerance. Normalised by the dataset's spread alone, a 5 cm error is
    ~1e-3 of a 50 m range; the saturating features give the network gain at every scale, and
    the hemisphere makes q and −q the same input. With `keep_out_features`, also
    `keep_out_features` of the state."""

    def __init__(self, config: ILSRDConfig):
        super().__init__()
        self.multiscale = config.multiscale_features
        pos, vel, att, rate = config.tolerances
        tol = torch.tensor([pos] * 3 + [vel] * 3 + [att / 2] * 3 + [rate] * 3)  # |q_vec| ≈ angle / 2
        self.register_buffer("scales", torch.cat([c * tol for c in config.feature_scale_factors]))
        self.register_buffer("target_position", torch.tensor(config.target_position))
        # q̂⁻¹, under the buffer name saved checkpoints carry.
        self.register_buffer("target_conj", torch.tensor(dyn.quat_conj(config.target_quaternion)))
        self.keep_out = config.keep_out_features
        self.keep_out_radius = float(config.keep_out_radius)
        extra = (len(self.scales) if self.multiscale else 0) + (len(KEEP_OUT_SCALES) if self.keep_out else 0)
        self.proj = nn.Linear(dyn.STATE_DIM + extra, config.dim_model)

    def error(self, state: Tensor) -> Tensor:
        """Physical error to the target (…, 12), sign-invariant in q."""
        target = dyn.quat_conj(self.target_conj.unbind(-1))
        qe = torch.stack(dyn.attitude_error(state[..., 6:10].unbind(-1), target), dim=-1)
        return torch.cat([state[..., :3] - self.target_position, state[..., 3:6], qe[..., 1:], state[..., 10:13]], -1)

    def forward(self, state: Tensor, state_phys: Tensor) -> Tensor:
        parts = [state]
        if self.multiscale:
            k = len(self.scales) // 12
            parts.append(torch.tanh(self.error(state_phys).tile(k) / self.scales))
        if self.keep_out:
            parts.append(keep_out_features(state_phys, self.keep_out_radius))
        return self.proj(torch.cat(parts, dim=-1))


class ILSRD(nn.Module):
    """The network: (normalised) state → chunk of n normalised targets (actions or states)."""

    def __init__(self, config: ILSRDConfig):
        super().__init__()
        self.config = config
        d, n = config.dim_model, config.chunk_size
        out_dim = dyn.STATE_DIM if config.prediction == "state" else dyn.ACTION_DIM
        self.state_encoder = StateEncoder(config)  # ψ_s, shared by the VAE, memory and ADT
        if config.use_vae:
            self.target_proj = nn.Linear(out_dim, d)  # ψ_a
            self.vae_encoder = ACTEncoder(config, is_vae_encoder=True)
            self.latent_out = nn.Linear(d, 2 * config.latent_dim)
            self.register_buffer("vae_pos", create_sinusoidal_pos_embedding(n + 1, d).unsqueeze(1))
        self.latent_proj = nn.Linear(config.latent_dim, d)  # φ_z
        k = config.history_steps
        encoding = config.history_encoding
        width = len(RESPONSE[ESTIMATED[encoding]]) if encoding in ESTIMATED else k * HISTORY_FEATURES
        self.history_proj = nn.Linear(width, d) if k else None  # η_h
        self.encoder = ACTEncoder(config)
        self.paper_positions = config.positional_embedding == "paper"
        if not self.paper_positions:
            self.memory_pos = nn.Embedding(2 + (k > 0), d)
        self.decoder = ACTDecoder(config)
        self.decoder_pos = nn.Embedding(n, d)  # P_ADT
        if config.decoder_target == "learnable":
            self.learned_target = nn.Parameter(torch.zeros(n, 1, d))
        self.head = nn.Linear(d, out_dim)
        self.aux_state_head = nn.Linear(d, dyn.STATE_DIM) if config.aux_state_loss_weight > 0 else None
        for p in list(self.encoder.parameters()) + list(self.decoder.parameters()):
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def decoder_queries(self, state_embed: Tensor) -> Tensor:
        """Decoder target tokens (n, B, d) before P_ADT: ADT, zeros or learned."""
        n, (b, d) = self.config.chunk_size, state_embed.shape
        if self.config.decoder_target == "anchored":
            return state_embed.unsqueeze(0).expand(n, b, d)
        if self.config.decoder_target == "learnable":
            return self.learned_target.expand(n, b, d)
        return state_embed.new_zeros(n, b, d)

    def forward(self, state: Tensor, state_phys: Tensor, target: Tensor | None = None,
                target_is_pad: Tensor | None = None, history: Tensor | None = None):
        """state (B, 13) normalised and state_phys the same in physical units; target
        (B, n, out_dim) and its pad mask (B, n) in training; history (B, k, 20) with
        history_steps k > 0 (`ILSRDPolicy.history_input`), or its authority estimate (B, 6 or 3).

        Returns the chunk (B, n, out_dim), the auxiliary state chunk (or None) and (μ, log σ²)
        (None when z = 0)."""
        if (history is None) != (self.history_proj is None):
            raise ValueError(f"ilsrd: history_steps={self.config.history_steps} but "
                             f"{'no' if history is None else 'a'} history input")
        b = state.shape[0]
        s = self.state_encoder(state, state_phys)
        mu = log_var = None
        if self.config.use_vae and self.training and target is not None:
            tokens = torch.cat([s.unsqueeze(1), self.target_proj(target)], dim=1).transpose(0, 1)
            pad = torch.cat([target_is_pad.new_zeros(b, 1), target_is_pad], dim=1)
            latent = self.latent_out(self.vae_encoder(tokens, pos_embed=self.vae_pos, key_padding_mask=pad)[0])
            mu, log_var = latent.chunk(2, dim=-1)
            z = mu + (0.5 * log_var).exp() * torch.randn_like(mu)
        else:
            z = s.new_zeros(b, self.config.latent_dim)
        queries, query_pos = self.decoder_queries(s), self.decoder_pos.weight.unsqueeze(1)
        if self.paper_positions:  # Y = queries + P_ADT once; memory keys without position
            queries, query_pos, memory_pos = queries + query_pos, None, None
        else:
            memory_pos = self.memory_pos.weight.unsqueeze(1)
        tokens = [self.latent_proj(z), s]
        if history is not None:
            tokens.append(self.history_proj(history.flatten(1)))
        memory = self.encoder(torch.stack(tokens), pos_embed=memory_pos)
        out = self.decoder(queries, memory, decoder_pos_embed=query_pos, encoder_pos_embed=memory_pos).transpose(0, 1)
        aux = self.aux_state_head(out) if self.aux_state_head is not None else None
        return self.head(out), aux, (mu, log_var)


class _DenseChunk(nn.Module):
    """`ILSRDPolicy.dense_chunk` as a module, to be traced."""

    def __init__(self, policy: "ILSRDPolicy"):
        super().__init__()
        self.policy = policy

    def forward(self, state: Tensor, history: Tensor | None = None) -> Tensor:
        return self.policy.dense_chunk(state, history)


def densify(knots: Tensor, stride: int, start: Tensor | None = None) -> Tensor:
    """Linear interpolation of knots (B, n, D) spaced `stride` steps apart to every step.

    Without `start` the first knot is step 0 (→ (n−1)·stride+1 steps); with `start` (B, D) the
    knots are steps stride … n·stride after it (→ n·stride steps, start excluded)."""
    if stride == 1:
        return knots
    if start is not None:
        knots = torch.cat([start.unsqueeze(1), knots], dim=1)
    frac = torch.arange(stride, device=knots.device, dtype=knots.dtype) / stride
    a, b = knots[:, :-1].unsqueeze(2), knots[:, 1:].unsqueeze(2)
    dense = (a + (b - a) * frac.view(1, 1, -1, 1)).flatten(1, 2)
    dense = torch.cat([dense, knots[:, -1:]], dim=1)
    return dense[:, 1:] if start is not None else dense


def quaternion_angle_sq(q_pred: Tensor, q_true: Tensor) -> Tensor:
    """α(q, q̂)² = (2·arccos|⟨q, q̂⟩|)² with q_pred renormalised; shape (...)."""
    q = F.normalize(q_pred, dim=-1)
    dot = (q * q_true).sum(-1).abs().clamp(max=1.0 - 1e-7)
    return (2.0 * torch.acos(dot)) ** 2


class ILSRDPolicy(PreTrainedPolicy):
    """IL-SRD for LeRobot: `lerobot-train --policy.type=ilsrd`, `lerobot-eval --policy.path=...`."""

    config_class = ILSRDConfig
    name = "ilsrd"

    def __init__(self, config: ILSRDConfig, **kwargs):
        """`dataset_stats`, when passed (lerobot-train passes the training dataset's, None if it has
        none), must hold the state and action mean/std."""
        super().__init__(config)
        self._trace_enabled, self._traced = False, {}  # see `trace_inference`; a plain dict, outside the module tree
        self.register_load_state_dict_post_hook(lambda module, keys: module._traced.clear())
        config.validate_features()
        self.config = config
        self.model = ILSRD(config)
        # Copies of the normalisation stats (saved with the weights): the physical-scale losses and
        # the state servo work in physical units, while inputs and outputs stay normalised.
        for prefix, size in (("state", dyn.STATE_DIM), ("action", dyn.ACTION_DIM)):
            self.register_buffer(f"{prefix}_mean", torch.zeros(size))
            self.register_buffer(f"{prefix}_std", torch.ones(size))
        if "dataset_stats" in kwargs:
            self.set_stats(require_dataset_stats(kwargs["dataset_stats"], "ilsrd"))
        self.register_buffer("action_limit", torch.tensor(config.action_high, dtype=torch.float32))
        bounds = torch.tensor([config.action_low, config.action_high], dtype=torch.float32)
        self.register_buffer("action_bounds", bounds, persistent=False)  # (low, high), the postprocessor's clip
        scale = torch.tensor(config.action_transform_scale, dtype=torch.float32)
        self.register_buffer("transform_scale", scale, persistent=False)
        self.register_buffer("transform_gain", torch.asinh(self.action_limit / scale), persistent=False)
        self.register_buffer("inertia", torch.diag(torch.tensor(config.inertia, dtype=torch.float32)))
        self.mean_motion = dyn.mean_motion(config.orbit_radius)
        inertia = torch.diag(torch.tensor(config.inertia, dtype=torch.float64))
        self.nominal_plant = dyn.PlantParams.create(self.mean_motion, inertia.tolist())  # for authority_estimate
        noise = torch.tensor(SENSOR_NOISE_STD, dtype=torch.float64)
        # Least-squares prior weight: a one-step residual's noise variance (two readings) over the prior's.
        self.register_buffer("authority_prior", 2 * noise[RESPONSE] ** 2 / config.authority_prior_std ** 2,
                             persistent=False)
        self.register_buffer("position_residual_var", 2 * noise[:3] ** 2, persistent=False)
        self.ensembler = ACTTemporalEnsembler(config.kappa, config.horizon) if config.temporal_aggregation else None
        self.reset()

    def set_stats(self, dataset_stats: dict) -> None:
        """Take mean/std of `observation.state` and `action` from LeRobot dataset stats."""
        for key, prefix in ((OBS_STATE, "state"), (ACTION, "action")):
            for stat in ("mean", "std"):
                if stat in dataset_stats.get(key, {}):
                    buf = getattr(self, f"{prefix}_{stat}")
                    buf.copy_(torch.as_tensor(dataset_stats[key][stat], dtype=buf.dtype).reshape(buf.shape))

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """As PreTrainedPolicy's, but stats passed in (fine-tuning on a new dataset, as
        lerobot-train does with --policy.path) replace the saved ones, matching the processors."""
        has_stats = "dataset_stats" in kwargs
        dataset_stats = kwargs.pop("dataset_stats", None)
        policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        if has_stats:
            policy.set_stats(require_dataset_stats(dataset_stats, "ilsrd"))
        return policy

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        """Clear the aggregation and the observation/action history (call at every env reset)."""
        if self.ensembler is not None:
            self.ensembler.reset()
        self._queue = deque([], maxlen=self.config.n_action_steps)
        self._history = deque([], maxlen=self.config.history_steps)  # (state, commanded, sent action), normalised
        self._response_sums = {}  # thrust_response_sums of every step since reset (thrust_compensation)
        self._step = 0

    # ------------------------------------------------------------------ units
    def _unnorm_state(self, x: Tensor) -> Tensor:
        return x * (self.state_std + 1e-8) + self.state_mean

    def _unnorm_action(self, x: Tensor) -> Tensor:
        return x * (self.action_std + 1e-8) + self.action_mean

    def _norm_action(self, x: Tensor) -> Tensor:
        return (x - self.action_mean) / (self.action_std + 1e-8)

    def _encode_action(self, x: Tensor) -> Tensor:
        """Normalised actions → the network's action representation (see `action_transform`)."""
        if self.config.action_transform == "none":
            return x
        return torch.asinh(self._unnorm_action(x) / self.transform_scale) / self.transform_gain

    def _decode_action(self, u: Tensor) -> Tensor:
        """The network's action representation → normalised actions, within the limits."""
        if self.config.action_transform == "none":
            return u
        a = self.transform_scale * torch.sinh(u.clamp(-1.0, 1.0) * self.transform_gain)
        return self._norm_action(a)

    def _rescale(self, x: Tensor, factor: float) -> Tensor:
        """Scale a normalised action (or state) by `factor` in physical units."""
        if self.config.prediction == "state":
            return (self._unnorm_state(x) * factor - self.state_mean) / (self.state_std + 1e-8)
        return self._norm_action(self._unnorm_action(x) * factor)

    def servo(self, state: Tensor, next_state: Tensor) -> Tensor:
        """Inverse dynamics on the nominal model (physical units): the wrench that moves the
        velocity and body rate of `state` to those of `next_state` in one step dt."""
        dt, n = self.config.dt, self.mean_motion
        acc_g = torch.stack(dyn.cw_free_acceleration(state.unbind(-1), n), dim=-1)
        thrust = (next_state[..., 3:6] - state[..., 3:6]) / dt - acc_g
        w = state[..., 10:13]
        gyro = torch.cross(w, w @ self.inertia.T, dim=-1)
        torque = (next_state[..., 10:13] - w) / dt @ self.inertia.T + gyro
        return torch.cat([thrust, torque], dim=-1).clamp(-self.action_limit, self.action_limit)

    # ------------------------------------------------------------------ history
    def history_input(self, states: Tensor, actions: Tensor, is_pad: Tensor, state: Tensor) -> Tensor:
        """The network's history input (B, k, 20) from the k past steps' normalised states
        (B, k, 13) and actions (B, k, 6), oldest first, their pad flags (B, k; True before the
        episode's first step) and the current normalised state (B, 13): per step the state minus
        the current one, the action (0 with history_actions False) and the flag as 1.0, a pad's
        state and action entries 0 (so whatever fills them, LeRobot's copy of the first frame or
        nothing, is not seen)."""
        valid = ~is_pad.unsqueeze(-1)
        seen = valid & self.config.history_actions
        return torch.cat([torch.where(valid, states - state.unsqueeze(1), 0.0), torch.where(seen, actions, 0.0),
                          is_pad.unsqueeze(-1).to(states.dtype)], dim=-1)

    def authority_estimate(self, history: Tensor, state: Tensor) -> Tensor:
        """How strongly the plant answered the commands over the window of `history_input`
        (B, k, 20) ending at the normalised state (B, 13), as ĝ − 1 clipped to [−1, 2] (B, 6). Per
        velocity (LVLH) and body-rate component, ĝ fits r ≈ ĝ·b by least squares over the window's
        consecutive steps, with a prior ĝ = 1 (std authority_prior_std against the nominal sensor
        noise): b is the nominal model's one-step response to the commanded action (its RK4 step
        with the action less the one without), r the observed next state less the step without. A
        true thrust gain g / mass factor m gives ĝ = g/m on the velocity; inertia factor f gives
        1/f on the body rate. In closed loop a command that answers sensor noise correlates with
        that noise in r, which biases ĝ where the commands are that small; the prior's weight
        holds such windows near 1 — with authority_noise_estimate, times `noise_level` of the
        window, so it holds them at any noise."""
        valid, _, _, response, residual, position_residual = self._window_responses(history, state)
        prior = self.authority_prior
        if self.config.authority_noise_estimate:
            prior = prior * self.noise_level(position_residual, valid)
        gain = ((valid * response * residual).sum(1) + prior) / ((valid * response ** 2).sum(1) + prior)
        return (gain - 1).clamp(-1.0, 2.0).to(state.dtype)

    def thrust_response_estimate(self, history: Tensor, state: Tensor) -> Tensor:
        """The plant's thrust response (B, 3, 3, body frame) over the window of `history_input`
        (B, k, 20) ending at the normalised state (B, 13): `thrust_response` of its
        `thrust_response_sums`."""
        return self.thrust_response(self.thrust_response_sums(history, state))

    def thrust_response_sums(self, history: Tensor, state: Tensor) -> dict[str, Tensor]:
        """The least-squares sums of a thrust response fit over the window of `history_input`
        (B, k, 20) ending at the normalised state (B, 13), float64, which add over windows: "fit"
        Σ r·bᵀ and "spread" Σ b·bᵀ (B, 3, 3), with b and r the velocity parts of
        `authority_estimate`'s commanded response and observed residual turned into the body frame
        at each step's mid-attitude (the mean of its two readings' quaternions: at the start's
        tumble of up to 1 rad/s a step turns the body by 0.1 rad); "noise" and "pairs" (B, 1),
        `noise_level`'s sum and count."""
        valid, past, after, response, residual, position_residual = self._window_responses(history, state)
        before, after = past[..., 6:10], after[..., 6:10]
        after = after * torch.sign((before * after).sum(-1, keepdim=True) + 1e-12)  # q and −q are one attitude
        attitude = dyn.quat_conj(tuple(F.normalize(before + after, dim=-1).unbind(-1)))
        b, r = (valid * torch.stack(dyn.quat_rotate(attitude, tuple(x[..., :3].unbind(-1))), -1)
                for x in (response, residual))
        noise, pairs = self._noise_sums(position_residual, valid)
        return {"fit": r.transpose(1, 2) @ b, "spread": b.transpose(1, 2) @ b, "noise": noise, "pairs": pairs}

    def thrust_response(self, sums: dict[str, Tensor]) -> Tensor:
        """Ĝ (B, 3, 3) minimising Σ‖r − Ĝ·b‖² + λ‖Ĝ − I‖² from `thrust_response_sums`, λ the
        authority estimate's prior weight on the velocity (times the sums' noise level with
        authority_noise_estimate). A thruster set turned by rotation M with gain g over mass
        factor m has Ĝ = (g/m)·M (the realised thrust is R·M·Rᵀ of the commanded one), so Ĝ⁻¹
        undoes a misalignment, which a per-axis gain cannot."""
        prior = self.authority_prior[0].expand_as(sums["noise"])
        if self.config.authority_noise_estimate:
            prior = prior * self._noise_ratio(sums["noise"], sums["pairs"])
        weight = prior.unsqueeze(-1) * torch.eye(3, dtype=prior.dtype, device=prior.device)  # (B, 3, 3)
        fit, spread = sums["fit"] + weight, sums["spread"] + weight
        return torch.linalg.solve(spread, fit.transpose(1, 2)).transpose(1, 2).to(self.state_mean.dtype)

    def _window_responses(self, history: Tensor, state: Tensor):
        """Per pair of consecutive steps in a `history_input` window ending at `state`, float64:
        its validity (B, k, 1), the earlier and the later physical state (B, k, 13 each), over
        `RESPONSE` the nominal model's one-step response to the action and the observed next state
        less the unforced step (B, k, 6), and the position reading less the nominal model's
        prediction (B, k, 3)."""
        valid = (history[..., -1] == 0).unsqueeze(-1).double()  # a pair is valid where its first step is
        past = self._unnorm_state(history[..., :dyn.STATE_DIM] + state.unsqueeze(1)).double()
        after = torch.cat([past[:, 1:], self._unnorm_state(state).double().unsqueeze(1)], dim=1)
        action = self._unnorm_action(history[..., dyn.STATE_DIM:dyn.STATE_DIM + dyn.ACTION_DIM]).double()

        # The unforced and the commanded step in one call (the states broadcast over the pair):
        # half the small-tensor operations of two, on the closed loop's hot path.
        both = torch.stack([torch.zeros_like(action), action])  # (2, B, k, 6)
        out = dyn.rk4_step(tuple(past.unbind(-1)), tuple(both.unbind(-1)), self.nominal_plant, self.config.dt)
        free, commanded = torch.stack(out, dim=-1).unbind(0)
        response, residual = commanded[..., RESPONSE] - free[..., RESPONSE], after[..., RESPONSE] - free[..., RESPONSE]
        return valid, past, after, response, residual, after[..., :3] - commanded[..., :3]

    def compensate_thrust(self, action: Tensor, state: Tensor, response: Tensor) -> Tensor:
        """The normalised action (B, 6) whose thrust the plant of body-frame thrust response
        `response` (B, 3, 3) turns into the thrust of normalised `action` at normalised `state`:
        R·Ĝ⁻¹·Rᵀ applied to it, Ĝ's singular values held in [0.1, 10] (a window that excites an
        axis weakly must not invert to a huge thrust), then scaled as a whole into the thrust
        limits so its direction is kept; the torque unchanged."""
        physical = self._unnorm_action(action)
        attitude = tuple(self._unnorm_state(state)[..., 6:10].unbind(-1))
        u, s, vh = torch.linalg.svd(response)
        inverse = vh.transpose(1, 2) @ torch.diag_embed(1 / s.clamp(0.1, 10.0)) @ u.transpose(1, 2)
        body = dyn.quat_rotate(dyn.quat_conj(attitude), tuple(physical[:, :3].unbind(-1)))
        body = (inverse @ torch.stack(body, -1).unsqueeze(-1)).squeeze(-1)
        thrust = torch.stack(dyn.quat_rotate(attitude, tuple(body.unbind(-1))), -1)
        excess = (thrust.abs() / self.action_limit[:3]).amax(-1, keepdim=True).clamp_min(1.0)
        return self._norm_action(torch.cat([thrust / excess, physical[:, 3:]], -1))

    def noise_level(self, position_residual: Tensor, valid: Tensor) -> Tensor:
        """The window's sensor-noise variance over the nominal (B, 1), at least 1: the mean of
        the valid pairs' squared one-step position residuals (m², (B, k, 3): reading less the
        nominal model's prediction from the previous reading under the command) over their
        nominal variance, 2·SENSOR_NOISE_STD² (two readings). A command moves the position by
        ½·a·dt² in a step (≤ 1e-3 m at the thrust limit), so an authority error barely shows in it
        while the nominal noise's residual is 1.4e-2 m."""
        return self._noise_ratio(*self._noise_sums(position_residual, valid))

    def _noise_sums(self, position_residual: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """`noise_level`'s sum of squared residuals over their nominal variance and its count (B, 1)."""
        ratio = (valid * position_residual ** 2 / self.position_residual_var).sum((1, 2)).unsqueeze(-1)
        return ratio, 3 * valid.sum((1, 2)).unsqueeze(-1)

    @staticmethod
    def _noise_ratio(ratio: Tensor, pairs: Tensor) -> Tensor:
        return (ratio / pairs.clamp_min(1.0)).clamp_min(1.0)

    def _network_history(self, history: Tensor | None, state: Tensor) -> Tensor | None:
        """What the network's history token embeds: the history input, or (components of) its authority estimate."""
        if history is None or self.config.history_encoding == "steps":
            return history
        return self.authority_estimate(history, state)[:, ESTIMATED[self.config.history_encoding]]

    def _closed_loop_history(self, state: Tensor) -> Tensor:
        """`history_input` at the current normalised state (B, 13) from the last k select_action
        calls since reset(): their states and the actions the network commanded (before
        thrust_compensation); missing steps are pads."""
        k, n, b = self.config.history_steps, len(self._history), state.shape[0]
        states, actions = state.new_zeros(b, k, dyn.STATE_DIM), state.new_zeros(b, k, dyn.ACTION_DIM)
        if n:
            past_states, commanded, _ = zip(*self._history)
            states[:, k - n:], actions[:, k - n:] = torch.stack(past_states, 1), torch.stack(commanded, 1)
        is_pad = (torch.arange(k, device=state.device) < k - n).expand(b, k)
        return self.history_input(states, actions, is_pad, state)

    # ------------------------------------------------------------------ inference
    def dense_chunk(self, state: Tensor, history: Tensor | None = None) -> Tensor:
        """Dense chunk (B, horizon, D) of normalised actions (or states, for state targets) from
        the normalised state (B, 13) and, with history_steps > 0, the history input (B, k, 20),
        z = 0: the function `predict_action_chunk` evaluates and `ilsrd-export` exports."""
        chunk = self.model(state, self._unnorm_state(state), history=self._network_history(history, state))[0]
        if self.config.prediction == "state":
            return densify(chunk, self.config.chunk_stride, start=state)
        return densify(self._decode_action(chunk), self.config.chunk_stride)

    def train(self, mode: bool = True):
        if mode != self.training:
            self._traced.clear()  # a trace holds eval-mode control flow
        return super().train(mode)

    def _apply(self, fn, *args, **kwargs):
        self._traced.clear()  # a trace holds the device and dtype it was made with
        return super()._apply(fn, *args, **kwargs)

    def trace_inference(self, enabled: bool = True) -> None:
        """Evaluate `dense_chunk` in predict_action_chunk through a frozen TorchScript trace of its
        rewrite for fewer operations (`compact_ilsrd.CompactNetwork`; `dense_chunk` itself for
        state targets or a history), made on first use from the weights of then, at any batch
        size, and made again after train(), a move or load_state_dict: the same function without
        the Python dispatch of ~40 module calls, which is most of a batch-1 step on CPU. Off by
        default, as forward hooks inside the network see no traced call; `PolicyController`
        turns it on."""
        self._trace_enabled = enabled
        self._traced.clear()

    def _traced_dense_chunk(self) -> torch.jit.ScriptModule:
        if "dense_chunk" not in self._traced:
            from .compact_ilsrd import CompactNetwork  # it imports `densify` from here

            k = self.config.history_steps
            compact = self.config.prediction == "action" and not k
            network = CompactNetwork(self) if compact else _DenseChunk(self)
            inputs = (self.state_mean.new_zeros(2, dyn.STATE_DIM),)
            if k:
                inputs += (self.state_mean.new_zeros(2, k, HISTORY_FEATURES),)
            with warnings.catch_warnings():  # shape reads inside torch's attention, constant here
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                traced = torch.jit.trace(network.eval(), inputs, check_trace=False)
            self._traced["dense_chunk"] = torch.jit.freeze(traced)
        return self._traced["dense_chunk"]

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """`dense_chunk` of the batch's normalised state (B, 13) and, with history_steps > 0, its
        history input under `HISTORY` (B, k, 20) → (B, horizon, D), traced if `trace_inference`
        is on."""
        if self.training:  # eval() walks every module: a fifth of a batched step's cost
            self.eval()
        inputs = (batch[OBS_STATE], batch[HISTORY]) if self.config.history_steps else (batch[OBS_STATE],)
        if not self._trace_enabled:
            return self.dense_chunk(*inputs)
        with torch.inference_mode():  # skips autograd's bookkeeping in every traced op: a tenth of the step
            chunk = self._traced_dense_chunk()(*inputs)
        return chunk.clone()  # a normal tensor again, for the ensembler's in-place updates

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised action (B, 6) for the current step (de-normalised and clipped by the
        post-processor). With history_steps > 0 it conditions on the last k steps since reset()
        and keeps this step's normalised state and action, clipped to the actuator limits (as
        the dataset's action column, the expert's label, is clipped: `ilsrd-record`); the
        commanded action, not the one applied after a safety filter or execution noise. With
        thrust_compensation it returns the commanded action through `compensate_thrust` at the
        `thrust_response` of every step since reset() (the actions it returned and the readings
        after them; the misalignment and gain it undoes are fixed in an episode), and keeps both."""
        if self.training:  # eval() walks every module: a fifth of a batched step's cost
            self.eval()
        self._step += 1
        if self.config.history_steps:
            batch = {**batch, HISTORY: self._closed_loop_history(batch[OBS_STATE])}
        if self.ensembler is not None:
            x = self.ensembler.update(self.predict_action_chunk(batch))
            if not self.config.aggregation_renormalize:  # the paper's formula read literally
                w = self.ensembler.ensemble_weights_cumsum
                x = self._rescale(x, float(w[min(self._step, self.config.horizon) - 1] / w[-1]))
        else:
            if not self._queue:
                self._queue.extend(self.predict_action_chunk(batch)[:, : self.config.n_action_steps].transpose(0, 1))
            x = self._queue.popleft()
        if self.config.prediction == "state":
            state = self._unnorm_state(batch[OBS_STATE])
            x = self._norm_action(self.servo(state, self._unnorm_state(x)))
        if self.config.history_steps:
            low, high = self._norm_action(self.action_bounds)
            state, commanded = batch[OBS_STATE], torch.clamp(x, low, high)
            if self.config.thrust_compensation:
                if self._history:  # the last step's pair joins the episode's sums
                    before, _, sent = self._history[-1]
                    pair = self.history_input(before.unsqueeze(1), sent.unsqueeze(1),
                                              torch.zeros_like(state[:, :1], dtype=torch.bool), state)
                    last = self.thrust_response_sums(pair, state)
                    self._response_sums = {k: v + last[k] for k, v in self._response_sums.items()} \
                        if self._response_sums else last
                if self._response_sums:
                    x = self.compensate_thrust(commanded, state, self.thrust_response(self._response_sums))
            self._history.append((state, commanded, torch.clamp(x, low, high)))
        return x

    # ------------------------------------------------------------------ training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """The batch as LeRobot serves it at `observation_delta_indices` and `action_delta_indices`:
        the first history_steps k entries of `observation.state` and `action` are the history
        (padded where `observation.state_is_pad` is, as `action_is_pad`: the same frames), the
        rest the current state, future states and targets."""
        cfg, k = self.config, self.config.history_steps
        states, history = batch[OBS_STATE], None
        actions, action_pad = batch[ACTION][:, k:], batch["action_is_pad"][:, k:]
        if cfg.observation_delta_indices is None:
            state, future, future_pad = states, None, None
        else:
            state_pad = batch[f"{OBS_STATE}_is_pad"]
            state, future, future_pad = states[:, k], states[:, k + 1:], state_pad[:, k + 1:]
            if k:
                history = self.history_input(states[:, :k], batch[ACTION][:, :k], state_pad[:, :k], state)
        if cfg.prediction == "state":
            target, target_pad = future, future_pad
        else:
            target, target_pad = self._encode_action(actions), action_pad
        pred, aux, (mu, log_var) = self.model(state, self._unnorm_state(state), target, target_pad,
                                              history=self._network_history(history, state))

        valid = (~target_pad).float()
        info = {}
        if cfg.prediction == "state":
            per_sample = self._state_loss(pred, future, valid, info, "state")
        else:
            per_sample = self._action_loss(pred, target, actions, valid, info)
            if aux is not None:
                per_sample = per_sample + cfg.aux_state_loss_weight * self._state_loss(
                    aux, future, (~future_pad).float(), info, "aux_state")
        if cfg.effort_weight > 0:
            effort = (self._unnorm_action(actions).abs() / self.action_limit).mean(-1)
            action_valid = (~action_pad).float()
            effort = (effort * action_valid).sum(1) / action_valid.sum(1).clamp_min(1)
            per_sample = per_sample * (1.0 + cfg.effort_weight * effort)
        if mu is not None:
            kld = (-0.5 * (1 + log_var - mu.pow(2) - log_var.exp())).sum(-1)
            info["kld_loss"] = kld.mean().item()
            per_sample = per_sample + cfg.kl_weight * kld
        info["loss"] = per_sample.mean().item()
        return (per_sample if reduction == "none" else per_sample.mean()), info

    @staticmethod
    def _masked_mean(err: Tensor, valid: Tensor) -> Tensor:
        """Mean over the chunk of per-step errors (B, n), ignoring padded steps → (B,)."""
        return (err * valid).sum(1) / valid.sum(1).clamp_min(1)

    def _action_loss(self, pred: Tensor, target: Tensor, action: Tensor, valid: Tensor, info: dict) -> Tensor:
        """`pred` and `target` in the network's representation, `action` the normalised labels."""
        cfg = self.config
        w = pred.new_tensor(cfg.action_loss_weights)
        elementwise = F.l1_loss if cfg.action_loss == "l1" else F.mse_loss
        norm = self._masked_mean((elementwise(pred, target, reduction="none") * w).mean(-1), valid)
        info[f"{cfg.action_loss}_loss"] = norm.mean().item()
        loss = norm
        if cfg.physical_loss_weight > 0:
            scale = self.action_limit
            phys_err = elementwise(self._unnorm_action(self._decode_action(pred)) / scale,
                                   self._unnorm_action(action) / scale, reduction="none")
            phys = self._masked_mean((phys_err * w).mean(-1), valid)
            info["physical_loss"] = phys.mean().item()
            loss = loss + cfg.physical_loss_weight * phys
        return loss

    def _state_loss(self, pred: Tensor, target: Tensor, valid: Tensor, info: dict, name: str) -> Tensor:
        """The paper's eq. 8 on normalised and on physical values, per sample (B,)."""
        cfg = self.config
        lam = cfg.state_loss_weights
        groups = (slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13))

        def weighted(terms):
            return sum(l * t for l, t in zip(lam, terms))

        norm = weighted([self._masked_mean(((pred[..., g] - target[..., g]) ** 2).mean(-1), valid) for g in groups])
        loss = cfg.normalized_state_loss_weight * norm
        info[f"{name}_normalized_loss"] = norm.mean().item()
        if cfg.physical_loss_weight > 0:
            p, t = self._unnorm_state(pred), self._unnorm_state(target)
            terms = [self._masked_mean(((p[..., g] - t[..., g]) ** 2).mean(-1), valid) for g in (groups[0], groups[1])]
            terms.append(self._masked_mean(quaternion_angle_sq(p[..., 6:10], t[..., 6:10]), valid))
            terms.append(self._masked_mean(((p[..., 10:13] - t[..., 10:13]) ** 2).mean(-1), valid))
            phys = weighted(terms)
            info[f"{name}_physical_loss"] = phys.mean().item()
            loss = loss + cfg.physical_loss_weight * phys
        return loss

