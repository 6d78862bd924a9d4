"""Configuration of the `ilsrd` policy (IL-SRD, §3.3): an ACT-style CVAE transformer with
anchored decoder targets and temporal aggregation, for `SpacecraftDocking-v0`."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from ...envs import checks
from ...envs.checks import ConfigFieldError
from ...envs.dynamics import ACTION_DIM
from ...envs.task import TASK
from ..common import (ACTION_LOSSES, adamw_preset, decay_scheduler_preset, validate_decay, validate_plant_fields,
                      validate_state_action_features)

DECODER_TARGETS = ("anchored", "zero", "learnable")
POSITIONAL_EMBEDDINGS = ("act", "paper")
PREDICTIONS = ("action", "state")
HISTORY_ENCODINGS = ("steps", "authority", "thrust_authority")
ACTION_TRANSFORMS = ("none", "asinh")
MAX_AGGREGATION_EXPONENT = 50.0


@PreTrainedConfig.register_subclass("ilsrd")
@dataclass
class ILSRDConfig(PreTrainedConfig):
    """IL-SRD policy configuration. Defaults are the CPU preset (see `configs/`) but for κ, which
    stays the paper's 1/n here; the paper's Table 1 is chunk 500, 4 heads, 3 encoder / 4 decoder
    layers, dropout 0.2, lr 7e-4, wd 5e-5, batch 256.

    Structure:
        chunk_size: n, predicted knots per chunk. chunk_stride: k, environment steps between
            knots (1 = the paper); between knots actions are linearly interpolated, so a chunk
            spans (n−1)·k+1 steps (action target) or n·k future steps (state target).
        n_action_steps: steps executed per prediction when temporal aggregation is off
            (default: the whole chunk, open loop). Must be 1 with aggregation.
        prediction: "action" (state → wrench chunk, the paper's future work) or "state" (the
            paper's own: future states, turned into a wrench by an inverse-dynamics servo on
            the nominal model below).
        decoder_target: "anchored" (ADT: queries ψ_s(s_t) repeated over the chunk), "zero"
            (LeRobot ACT) or "learnable" (free parameters). P_ADT is a learned positional
            embedding; positional_embedding says where it goes. "act" (LeRobot ACT's convention):
            P_ADT is added to the queries and self-attention keys in every decoder layer, and a
            learned 2-token embedding to the memory's keys. "paper" (§3.3 as written): once, at
            the decoder input, Y = [ψ_s(s_t), …] + P_ADT, and the memory's keys carry no
            position (K = M·W^K).
        temporal_aggregation / aggregation_coeff: executed action = Σ w̃_i a_i over all chunks
            predicting this step, w_i = exp(−κ·i), i = 0 the oldest; κ defaults to 1/horizon
            as the paper's code, which weights the oldest predictions most (a feedback delay of
            about half the horizon in closed loop); κ < 0 weights the newest most
            (configs/ilsrd_cpu.json: −0.1, a ~10-step window).
            aggregation_renormalize: during the first steps, where fewer
            chunks exist, normalise the weights over the chunks present (LeRobot's ensembler)
            instead of over all n (the paper's formula read literally, which shrinks the
            first actions).
    Loss:
        action_transform: the space the network predicts actions in. "none": the normalised
        actions; "asinh": a(u) = s·sinh(u·asinh(limit/s)), u ∈ [−1, 1], with s =
        action_transform_scale per dimension, so an output error costs the same *relative* error
        at every magnitude above s (symlog-like): the ~2e-3 N/kg thrusts that close the last
        5 cm are as resolvable as the saturated de-tumble torques, where normalised by the
        dataset's spread (0.03 N/kg) they are a few per cent of one standard deviation.
        action_loss ("l1"/"mse") on the predicted representation, per-dimension action_loss_weights;
        physical_loss_weight: the same loss on de-normalised actions in units of the actuator
        limit; effort_weight β: sample weight 1 + β·mean(|a|/limit) over the expert chunk, so
        rare saturated phases (the initial de-tumble) are not averaged away; for state targets
        (and the auxiliary head, aux_state_loss_weight > 0) eq. 8: λ_r·MSE(r) + λ_v·MSE(v) +
        λ_q·α(q, q̂)² + λ_ω·MSE(ω), on normalised (α replaced by MSE) and physical values,
        combined by normalized_state_loss_weight and physical_loss_weight; kl_weight λ_KL.
    History: history_steps k conditions the policy on the last k steps (k = 0: none, the paper):
        their normalised states relative to the current one and the actions commanded at them
        (the dataset's action column, i.e. the expert's label, in training; the policy's own
        clipped output in closed loop), served by LeRobot as delta indices −k … −1 of
        `observation.state` and `action`; steps before the episode's start are padded (see
        `ILSRDPolicy.history_input`). ACT's `n_obs_steps` stays 1. With execution noise
        (`ilsrd-record --dart-sigma`) the recorded states moved under the noisy executed actions,
        not the labels the history holds. history_actions=False zeroes the past actions (in
        training and in closed loop alike), so the history holds states only: past expert actions
        predict the next one so well that a policy given them copies its own past actions in
        closed loop (the "copycat" failure of behaviour cloning from histories).
        history_encoding: what of the window the network sees. "steps": every step as above;
        "authority": only 6 numbers, `ILSRDPolicy.authority_estimate`, how strongly the plant
        answered the commands over the window (per velocity and body-rate component, realised over
        the nominal model's one-step response, shrunk towards 1 with prior std
        authority_prior_std against the nominal sensor noise; 0.1, as commands that answer the
        noise bias the windows of fine control): it tells a weak or heavy plant from
        the nominal one without handing the network its past commands. It needs the actions
        executed in the window (history_actions, no DART), so `ilsrd-dagger` gives its segments no
        lead-in (the lead-in's actions are the expert's labels, not what was flown).
        "thrust_authority": its 3 velocity components alone. authority_noise_estimate: weigh the
        prior by the sensor noise the window shows rather than the nominal one (its variance
        over the nominal, ≥ 1, from the position readings' one-step residuals against the nominal
        model, which the authority barely moves), as at k× noise the commands that answer it
        bias ĝ upwards: at 10× to ~1.4 at the hold, at 30× to the clip.
        thrust_compensation (closed loop only, so a trained checkpoint can fly with it or
        without): send the thrust the network commands through the inverse of the plant's 3×3
        thrust response, `ILSRDPolicy.thrust_response_estimate`, fitted in the body frame over the
        last history_steps steps' applied thrusts (with the prior and noise weighting above), so a
        turned or weakened thruster set delivers the commanded direction; the network's own
        history keeps the thrust it commanded, so it sees the compensated plant. Needs
        history_steps >= 1 and history_actions.
    State embedding: multiscale_features adds saturating features of the error to the docking
        target at feature_scale_factors × the docking tolerances (see `StateEncoder`);
        keep_out_features adds three of the chief: the gap to its keep-out sphere
        (keep_out_radius, m), the closing speed on its centre and the deceleration that stops the
        deputy at the sphere, the quantities a braking decision turns on and which the network
        would otherwise have to compose from the position relative to the port.
    Optimiser: AdamW (optimizer_lr, optimizer_weight_decay, optimizer_grad_clip_norm);
        scheduler_decay_lr: None keeps the rate constant, a number decays it along a cosine to
        that value over each lerobot-train run's --steps.
    Plant (nominal model for the state servo, and the clip of outputs): action_low/high,
        orbit_radius (m), inertia (diagonal, kg·m²), dt (s).
    """

    n_obs_steps: int = 1
    history_steps: int = 0
    history_actions: bool = True
    history_encoding: str = "steps"
    authority_prior_std: float = 0.1
    authority_noise_estimate: bool = False
    thrust_compensation: bool = False
    chunk_size: int = 20
    chunk_stride: int = 5
    n_action_steps: int | None = None

    prediction: str = "action"
    decoder_target: str = "anchored"
    positional_embedding: str = "act"
    temporal_aggregation: bool = True
    aggregation_coeff: float | None = None
    aggregation_renormalize: bool = True

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {"STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD}
    )

    # State embedding ψ_s (see modeling_ilsrd.StateEncoder) and the docking target it refers to.
    multiscale_features: bool = True
    keep_out_features: bool = False
    keep_out_radius: float = TASK.keep_out_radius
    feature_scale_factors: list[float] = field(default_factory=lambda: [1.0, 10.0, 100.0, 1000.0])
    target_position: list[float] = field(default_factory=lambda: list(TASK.target_position))
    target_quaternion: list[float] = field(default_factory=lambda: list(TASK.target_quaternion))
    tolerances: list[float] = field(default_factory=lambda: list(TASK.tolerances))  # m, m/s, rad, rad/s

    # Transformer (field names shared with LeRobot ACT's layers, which are reused as they are).
    dim_model: int = 64
    n_heads: int = 4
    dim_feedforward: int = 256
    feedforward_activation: str = "relu"
    pre_norm: bool = False
    n_encoder_layers: int = 1
    n_decoder_layers: int = 4
    use_vae: bool = True
    latent_dim: int = 32
    n_vae_encoder_layers: int = 3
    dropout: float = 0.0

    # Loss.
    action_transform: str = "asinh"
    action_transform_scale: list[float] = field(default_factory=lambda: [1e-3] * 3 + [5e-2] * 3)  # N/kg, N·m
    action_loss: str = "l1"
    action_loss_weights: list[float] = field(default_factory=lambda: [1.0] * ACTION_DIM)
    physical_loss_weight: float = 0.0
    effort_weight: float = 0.0
    aux_state_loss_weight: float = 0.0
    normalized_state_loss_weight: float = 1.0
    state_loss_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0])  # λ_r, λ_v, λ_q, λ_ω
    kl_weight: float = 10.0

    # Nominal plant.
    action_low: list[float] = field(default_factory=lambda: list(TASK.action_low))
    action_high: list[float] = field(default_factory=lambda: list(TASK.action_high))
    orbit_radius: float = TASK.orbit_radius
    inertia: list[float] = field(default_factory=lambda: list(TASK.inertia))
    dt: float = TASK.dt

    # Optimiser preset.
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 5e-5
    optimizer_grad_clip_norm: float = 10.0
    scheduler_decay_lr: float | None = None  # each DAgger fine-tune is a run of its own

    def __post_init__(self):
        super().__post_init__()
        try:
            self._validate()
        except ValueError as e:
            raise ConfigFieldError(f"ilsrd config: {e}") from None

    def _validate(self) -> None:
        """Every field's type and range, named in the error (see `envs.checks`)."""
        checks.choice("prediction", self.prediction, PREDICTIONS)
        checks.choice("decoder_target", self.decoder_target, DECODER_TARGETS)
        checks.choice("positional_embedding", self.positional_embedding, POSITIONAL_EMBEDDINGS)
        checks.choice("action_loss", self.action_loss, ACTION_LOSSES)
        checks.choice("action_transform", self.action_transform, ACTION_TRANSFORMS)
        checks.choice("feedforward_activation", self.feedforward_activation, ("relu", "gelu", "glu"))
        for name in ("chunk_size", "chunk_stride", "dim_model", "n_heads", "dim_feedforward", "n_decoder_layers",
                     "latent_dim", "n_vae_encoder_layers"):
            checks.integer(name, getattr(self, name), minimum=1)
        checks.integer("n_encoder_layers", self.n_encoder_layers, minimum=0)
        checks.integer("history_steps", self.history_steps, minimum=0)
        checks.choice("history_encoding", self.history_encoding, HISTORY_ENCODINGS)
        checks.positive("authority_prior_std", self.authority_prior_std)
        for name in ("temporal_aggregation", "aggregation_renormalize", "multiscale_features", "keep_out_features",
                     "pre_norm", "use_vae", "history_actions", "authority_noise_estimate", "thrust_compensation"):
            checks.boolean(name, getattr(self, name))
        for estimator, on in ((f"history_encoding {self.history_encoding!r}", self.history_encoding != "steps"),
                              ("thrust_compensation", self.thrust_compensation)):
            if on and not (self.history_steps and self.history_actions is True):
                raise ValueError(f"{estimator} estimates from the past actions: it needs history_steps >= 1 and "
                                 f"history_actions true, got history_steps={self.history_steps}, "
                                 f"history_actions={self.history_actions}")
        if self.authority_noise_estimate and self.history_encoding == "steps":
            raise ValueError("authority_noise_estimate weighs the authority estimate's prior: it needs history_encoding "
                             "'authority' or 'thrust_authority', got 'steps'")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads})")
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps must be 1, got {self.n_obs_steps}")
        if self.n_action_steps is None:
            self.n_action_steps = 1 if self.temporal_aggregation else self.horizon
        checks.integer("n_action_steps", self.n_action_steps, minimum=1)
        if not self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in [1, {self.horizon}] (the chunk's horizon in steps: "
                             f"chunk_size {self.chunk_size}, chunk_stride {self.chunk_stride}), got {self.n_action_steps}")
        if self.temporal_aggregation and self.n_action_steps != 1:
            raise ValueError(f"temporal_aggregation predicts every step: n_action_steps must be 1, got {self.n_action_steps}")
        if self.aggregation_coeff is not None:
            bound = MAX_AGGREGATION_EXPONENT / max(self.horizon - 1, 1)
            try:
                checks.number("aggregation_coeff", self.aggregation_coeff, minimum=-bound, maximum=bound)
            except ValueError:
                raise ValueError(
                    f"aggregation_coeff must be a finite number in [{-bound:.3g}, {bound:.3g}] (|κ|·(horizon−1) <= "
                    f"{MAX_AGGREGATION_EXPONENT:g} keeps the float32 weights exp(−κ·i) finite over the "
                    f"{self.horizon}-step horizon), got {self.aggregation_coeff!r}") from None
        checks.number("dropout", self.dropout, minimum=0.0, maximum=0.99)
        checks.numbers("feature_scale_factors", self.feature_scale_factors, len(self.feature_scale_factors),
                       minimum=0, strict=True)
        if not self.feature_scale_factors:
            raise ValueError("feature_scale_factors must not be empty")
        checks.numbers("target_position", self.target_position, 3)
        checks.number("keep_out_radius", self.keep_out_radius, minimum=0)
        checks.unit_quaternion("target_quaternion", self.target_quaternion)
        checks.numbers("tolerances", self.tolerances, 4, minimum=0, strict=True)
        checks.numbers("action_transform_scale", self.action_transform_scale, ACTION_DIM, minimum=0, strict=True)
        weights = checks.numbers("action_loss_weights", self.action_loss_weights, ACTION_DIM, minimum=0)
        if not weights.any():
            raise ValueError(f"action_loss_weights must not all be 0, got {self.action_loss_weights}")
        checks.numbers("state_loss_weights", self.state_loss_weights, 4, minimum=0)
        for name in ("physical_loss_weight", "effort_weight", "aux_state_loss_weight", "normalized_state_loss_weight",
                     "kl_weight", "optimizer_weight_decay"):
            checks.number(name, getattr(self, name), minimum=0)
        validate_plant_fields(self)
        checks.positive("orbit_radius", self.orbit_radius)
        checks.numbers("inertia", self.inertia, 3, minimum=0, strict=True)
        checks.positive("dt", self.dt)
        checks.positive("optimizer_lr", self.optimizer_lr)
        checks.positive("optimizer_grad_clip_norm", self.optimizer_grad_clip_norm)
        validate_decay(self)

    @property
    def horizon(self) -> int:
        """Environment steps covered by one densified chunk."""
        if self.prediction == "state":
            return self.chunk_size * self.chunk_stride
        return (self.chunk_size - 1) * self.chunk_stride + 1

    @property
    def kappa(self) -> float:
        return 1.0 / self.horizon if self.aggregation_coeff is None else self.aggregation_coeff

    @property
    def uses_future_states(self) -> bool:
        return self.prediction == "state" or self.aux_state_loss_weight > 0

    def get_optimizer_preset(self) -> AdamWConfig:
        return adamw_preset(self)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        return decay_scheduler_preset(self)

    def validate_features(self) -> None:
        validate_state_action_features(self, "ilsrd")

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """The k past states (−k … −1, with history_steps k), the current state (0) and, when
        state targets are learned, the future states at the knots; None (the current state
        alone) when there are neither."""
        if not (self.history_steps or self.uses_future_states):
            return None
        future = [self.chunk_stride * (i + 1) for i in range(self.chunk_size)] if self.uses_future_states else []
        return list(range(-self.history_steps, 1)) + future

    @property
    def action_delta_indices(self) -> list[int]:
        """The k past actions (−k … −1, with history_steps k), then the chunk's targets at the knots."""
        return list(range(-self.history_steps, 0)) + [self.chunk_stride * i for i in range(self.chunk_size)]

    @property
    def reward_delta_indices(self) -> None:
        return None
