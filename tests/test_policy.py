"""The ilsrd policy: training signal, every variant, aggregation formula, ADT, save/load, errors."""

import math

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.policies.ilsrd.configuration_ilsrd import ILSRDConfig
from lerobot_ilsrd.envs.checks import ConfigFieldError
from lerobot_ilsrd.policies.ilsrd.compact_ilsrd import CompactNetwork
from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import ILSRDPolicy, densify
from lerobot_ilsrd.policies.ilsrd.processor_ilsrd import make_ilsrd_pre_post_processors

from conftest import fit

FEATURES = dict(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (13,))},
                output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))}, device="cpu")
STATS = {"observation.state": {"mean": np.linspace(-1, 1, 13), "std": np.linspace(0.5, 2, 13)},
         "action": {"mean": np.array([0.01, 0, -0.01, 0.5, 0, -0.5]), "std": np.array([0.05] * 3 + [2.0] * 3)}}


def config(**kw):
    return ILSRDConfig(**{"chunk_size": 8, "chunk_stride": 2, "dim_model": 32, "dim_feedforward": 64,
                          "n_decoder_layers": 2, "n_vae_encoder_layers": 1, **FEATURES, **kw})


def batch_for(cfg, b=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = cfg.chunk_size
    state = torch.randn(b, 13, generator=g)
    # A learnable target: actions are a fixed linear function of the state, varying along the chunk.
    action = torch.tanh(state[:, :6]).unsqueeze(1) * torch.linspace(1, 0.5, n).view(1, n, 1)
    out = {"observation.state": state, "action": action, "action_is_pad": torch.zeros(b, n, dtype=torch.bool)}
    out["action_is_pad"][:, -2:] = True
    if cfg.uses_future_states:
        future = state.unsqueeze(1) + 0.1 * torch.arange(n + 1).view(1, -1, 1)
        out["observation.state"] = future
        out["observation.state_is_pad"] = torch.zeros(b, n + 1, dtype=torch.bool)
    return out


def test_effort_weight_scales_each_sample_by_its_chunks_mean_command():
    torch.manual_seed(0)
    plain = ILSRDPolicy(config(use_vae=False, dropout=0.0), dataset_stats=STATS)
    weighted = ILSRDPolicy(config(use_vae=False, dropout=0.0, effort_weight=2.0), dataset_stats=STATS)
    weighted.load_state_dict(plain.state_dict())
    batch = batch_for(plain.config)
    # Oracle from the stats and the actuator limits: the mean |a|/limit over the valid chunk steps.
    physical = batch["action"] * torch.tensor(STATS["action"]["std"]) + torch.tensor(STATS["action"]["mean"])
    limit = torch.tensor(plain.config.action_high)
    effort = (physical.abs() / limit).mean(-1)[:, ~batch["action_is_pad"][0]].mean(1)
    ratio = weighted.forward(batch, reduction="none")[0] / plain.forward(batch, reduction="none")[0]
    torch.testing.assert_close(ratio, (1.0 + 2.0 * effort).float(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("prediction", ["action", "state"])
def test_a_few_dozen_steps_reduce_the_loss(prediction):
    torch.manual_seed(0)
    cfg = config(prediction=prediction, dropout=0.0, aux_state_loss_weight=0.0)
    policy = ILSRDPolicy(cfg, dataset_stats=STATS)
    losses, _ = fit(policy, batch_for(cfg))
    assert np.isfinite(losses).all() and losses[-1] < 0.5 * losses[0]


@pytest.mark.parametrize("target", ["anchored", "zero", "learnable"])
@pytest.mark.parametrize("prediction", ["action", "state"])
def test_every_variant_runs_forward_backward_and_select_action(target, prediction):
    cfg = config(decoder_target=target, prediction=prediction, aux_state_loss_weight=0.5 if prediction == "action" else 0)
    policy = ILSRDPolicy(cfg, dataset_stats=STATS)
    policy.train()
    loss, info = policy.forward(batch_for(cfg))
    loss.backward()
    assert all(p.grad is not None for n, p in policy.named_parameters() if p.requires_grad and "learned_target" in n)
    per_sample, _ = policy.forward(batch_for(cfg), reduction="none")
    assert per_sample.shape == (16,)
    policy.reset()
    for _ in range(cfg.horizon + 3):
        a = policy.select_action({"observation.state": torch.randn(1, 13)})
        assert a.shape == (1, 6) and torch.isfinite(a).all()


def paper_aggregation(chunks, kappa, renormalize):
    """Independent statement of the paper's formula: chunks[t] is predicted at step t (t = 1…)
    for steps t … t+n−1; ã^t = Σ_i w̃_i a^{t−n+i}_{n−i+1}, w_i = exp(−κ i), oldest first."""
    n = chunks.shape[1]
    w = np.exp(-kappa * np.arange(1, n + 1))
    out = []
    for t in range(1, len(chunks) + 1):
        if t >= n:
            preds = [chunks[t - n + i - 1][n - i] for i in range(1, n + 1)]
            weights = w
        else:
            preds = [chunks[i - 1][t - i] for i in range(1, t + 1)]
            weights = w[:t]
        denom = weights.sum() if renormalize else w.sum()
        out.append(sum(wi * p for wi, p in zip(weights, preds)) / denom)
    return np.array(out)


@pytest.mark.parametrize("renormalize", [True, False])
def test_temporal_aggregation_equals_the_papers_formula(renormalize, monkeypatch):
    cfg = config(chunk_stride=1, chunk_size=5, aggregation_coeff=0.3, aggregation_renormalize=renormalize)
    policy = ILSRDPolicy(cfg)  # unit stats: normalised = physical
    rng = np.random.default_rng(0)
    chunks = rng.normal(size=(12, 5, 6))
    calls = iter(torch.tensor(chunks, dtype=torch.float32).unsqueeze(1))
    monkeypatch.setattr(policy, "predict_action_chunk", lambda batch: next(calls))
    policy.reset()
    got = np.array([policy.select_action({"observation.state": torch.zeros(1, 13)})[0].numpy() for _ in range(12)])
    assert np.allclose(got, paper_aggregation(chunks, 0.3, renormalize), atol=1e-5)


def test_without_aggregation_chunks_run_open_loop():
    cfg = config(chunk_stride=1, temporal_aggregation=False)
    assert cfg.n_action_steps == cfg.horizon == 8
    policy = ILSRDPolicy(cfg)
    calls = []
    policy.predict_action_chunk = lambda batch: calls.append(1) or torch.arange(8.0).view(1, 8, 1).repeat(1, 1, 6)
    out = [policy.select_action({"observation.state": torch.zeros(1, 13)})[0, 0].item() for _ in range(10)]
    assert out == [0, 1, 2, 3, 4, 5, 6, 7, 0, 1] and len(calls) == 2


def test_densify_interpolates_between_knots():
    knots = torch.tensor([[[0.0], [2.0], [4.0]]])
    assert torch.allclose(densify(knots, 2)[0, :, 0], torch.tensor([0.0, 1, 2, 3, 4]))
    start = torch.tensor([[-2.0]])
    assert torch.allclose(densify(knots, 2, start=start)[0, :, 0], torch.tensor([-1.0, 0, 1, 2, 3, 4]))


def decoder_queries(policy, state):
    return policy.model.decoder_queries(policy.model.state_encoder(state, policy._unnorm_state(state)))


def test_adt_anchors_every_query_to_the_state_and_zero_does_not():
    anchored, zero = ILSRDPolicy(config(decoder_target="anchored")), ILSRDPolicy(config(decoder_target="zero"))
    s1, s2 = torch.zeros(1, 13), torch.ones(1, 13)
    qa1, qa2 = decoder_queries(anchored, s1), decoder_queries(anchored, s2)
    assert qa1.shape == (8, 1, 32)
    assert all(not torch.allclose(qa1[i], qa2[i]) for i in range(8))
    assert torch.equal(decoder_queries(zero, s1), decoder_queries(zero, s2))


@pytest.mark.parametrize("mode", ["act", "paper"])
def test_p_adt_goes_into_every_layer_or_once_at_the_input(mode):
    """"paper": the decoder's input is Y = ψ_s + P_ADT and no position reaches any layer (eq. of
    §3.3); "act": the input is ψ_s and P_ADT is passed to every layer. n_encoder_layers 0 feeds
    the memory [φ_z(z), ψ_s] to the decoder unchanged."""
    policy = ILSRDPolicy(config(positional_embedding=mode, n_encoder_layers=0), dataset_stats=STATS)
    model, seen = policy.model, {}
    model.decoder.register_forward_pre_hook(lambda m, args, kwargs: seen.update(args=args, kwargs=kwargs),
                                            with_kwargs=True)
    state = torch.randn(3, 13)
    policy.eval()
    chunk = policy.predict_action_chunk({"observation.state": state})
    assert chunk.shape == (3, policy.config.horizon, 6) and torch.isfinite(chunk).all()
    queries, memory = seen["args"]
    anchor = decoder_queries(policy, state)
    p_adt = model.decoder_pos.weight.unsqueeze(1)
    s = model.state_encoder(state, policy._unnorm_state(state))
    assert torch.allclose(memory, torch.stack([model.latent_proj(torch.zeros(3, 32)), s]))
    if mode == "paper":
        assert torch.allclose(queries, anchor + p_adt)
        assert seen["kwargs"]["decoder_pos_embed"] is None and seen["kwargs"]["encoder_pos_embed"] is None
        assert not hasattr(model, "memory_pos")
    else:
        assert torch.allclose(queries, anchor) and torch.equal(seen["kwargs"]["decoder_pos_embed"], p_adt)
        assert torch.equal(seen["kwargs"]["encoder_pos_embed"], model.memory_pos.weight.unsqueeze(1))
    policy.train()
    loss, _ = policy.forward(batch_for(policy.config))
    loss.backward()
    assert model.decoder_pos.weight.grad.abs().sum() > 0


def test_save_and_load_give_identical_actions_and_processors_round_trip(tmp_path):
    cfg = config()
    policy = ILSRDPolicy(cfg, dataset_stats=STATS)
    pre, post = make_ilsrd_pre_post_processors(cfg, dataset_stats=STATS)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded = ILSRDPolicy.from_pretrained(tmp_path)
    from lerobot.policies.factory import make_pre_post_processors

    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    assert torch.allclose(loaded.action_std, policy.action_std)
    policy.reset()
    loaded.reset()
    for s in torch.randn(5, 13):
        obs = {"observation.state": s}
        a = post(policy.select_action(pre(obs)))
        b = post2(loaded.select_action(pre2(obs)))
        assert torch.equal(a, b)
        assert (a.abs() <= torch.tensor(cfg.action_high) + 1e-6).all()


def test_outputs_are_clipped_to_actuator_limits():
    _, post = make_ilsrd_pre_post_processors(config(), dataset_stats=STATS)
    out = post(torch.full((1, 6), 1e3))
    assert torch.allclose(out, torch.tensor([[0.2, 0.2, 0.2, 8, 8, 8]]))


def test_state_servo_inverts_the_nominal_dynamics():
    from lerobot_ilsrd.envs import dynamics as dyn

    policy = ILSRDPolicy(config(prediction="state"))
    params = dyn.PlantParams.create(dyn.mean_motion(7.5e6), np.diag(policy.config.inertia))
    s = np.r_[[30, -20, 5], [0.1, 0, -0.05], [1, 0, 0, 0], [0.05, -0.02, 0.01]]
    a = np.array([0.05, -0.1, 0.02, 1.0, -2.0, 0.5])
    nxt = dyn.Plant(params, 0.1).step(s, a)
    got = policy.servo(torch.tensor(s, dtype=torch.float32), torch.tensor(nxt, dtype=torch.float32))
    assert np.allclose(got.numpy(), a, atol=2e-3 * np.r_[[0.2] * 3, [8] * 3])


@pytest.mark.parametrize("kwargs, match", [
    ({"chunk_size": 4, "chunk_stride": 1, "temporal_aggregation": False, "n_action_steps": 5}, "n_action_steps"),
    ({"decoder_target": "random"}, "decoder_target"),
    ({"positional_embedding": "sinusoidal"}, "positional_embedding"),
    ({"prediction": "torque"}, "prediction"),
    ({"n_action_steps": 2}, "n_action_steps must be 1"),
])
def test_bad_configs_fail_at_construction(kwargs, match):
    with pytest.raises(ConfigFieldError, match=match):
        config(**kwargs)


def test_missing_state_feature_fails_at_construction():
    cfg = ILSRDConfig(input_features={"observation.environment_state": PolicyFeature(FeatureType.ENV, (13,))},
                      output_features=FEATURES["output_features"], device="cpu")
    with pytest.raises(ValueError, match="observation.state"):
        ILSRDPolicy(cfg)


def test_kappa_defaults_to_one_over_the_horizon():
    cfg = config()
    assert math.isclose(cfg.kappa, 1 / cfg.horizon) and cfg.horizon == 15


def test_fine_tuning_stats_replace_the_saved_ones(tmp_path):
    ILSRDPolicy(config(), dataset_stats=STATS).save_pretrained(tmp_path)
    new = {k: {"mean": v["mean"] + 1, "std": v["std"] * 2} for k, v in STATS.items()}
    assert torch.allclose(ILSRDPolicy.from_pretrained(tmp_path).action_std, torch.tensor(STATS["action"]["std"]).float())
    tuned = ILSRDPolicy.from_pretrained(tmp_path, dataset_stats=new)
    assert torch.allclose(tuned.action_std, torch.tensor(new["action"]["std"]).float())


def test_multiscale_state_features_are_sign_invariant_and_saturate():
    policy = ILSRDPolicy(config())
    enc = policy.model.state_encoder
    s = torch.tensor([[0.5 + 0.01, 1.26, 0.5, 0, 0, 0, 0.6, 0.8, 0, 0, 0, 0, 0.001]])
    flipped = s.clone()
    flipped[:, 6:10] *= -1
    assert torch.allclose(enc.error(s), enc.error(flipped))
    assert torch.allclose(enc.error(s)[0, :3], torch.tensor([0.01, 0, 0]), atol=1e-6)
    feats = torch.tanh(enc.error(s).tile(4) / enc.scales)
    assert feats.shape == (1, 48) and feats.abs().max() <= 1
    assert feats[0, 0] > 0.15 and feats[0, 36] < 1e-3  # 1 cm at scale 5 cm vs scale 50 m


def test_asinh_action_transform_round_trips_and_keeps_small_actions_resolvable():
    policy = ILSRDPolicy(config(), dataset_stats=STATS)
    a = torch.tensor([[1e-5, -3e-4, 0.19, 1e-3, -7.9, 0.5]])
    u = policy._encode_action(policy._norm_action(a))
    assert u.abs().max() <= 1
    assert torch.allclose(policy._unnorm_action(policy._decode_action(u)), a, rtol=1e-4, atol=1e-6)
    # Well above the scale (1e-3 N/kg) an output error costs the same relative error at every magnitude.
    small, large = (policy._encode_action(policy._norm_action(torch.tensor([[x] * 3 + [1.0] * 3])))
                    for x in (1e-2, 0.15))
    for u0 in (small, large):
        back = policy._unnorm_action(policy._decode_action(u0 + 0.01))[0, 0] / policy._unnorm_action(
            policy._decode_action(u0))[0, 0]
        assert math.isclose(back.item(), math.exp(0.01 * policy.transform_gain[0].item()), rel_tol=0.02)
    # Outputs beyond the representable range decode to the actuator limits.
    assert torch.allclose(policy._unnorm_action(policy._decode_action(torch.full((1, 6), 3.0))),
                          torch.tensor([[0.2] * 3 + [8.0] * 3]), rtol=1e-4)
    plain = ILSRDPolicy(config(action_transform="none"), dataset_stats=STATS)
    x = torch.randn(4, 6)
    assert torch.equal(plain._encode_action(x), x) and torch.equal(plain._decode_action(x), x)


def test_bad_action_transform_is_named():
    with pytest.raises(ConfigFieldError, match="action_transform"):
        config(action_transform="log")
    with pytest.raises(ConfigFieldError, match="action_transform_scale"):
        config(action_transform_scale=[0.0] * 6)


@pytest.mark.parametrize("config_class", ["ilsrd", "vanilla_bc"])
def test_cosine_schedule_decays_over_the_run(config_class):
    """scheduler_decay_lr (both policies, so DAgger fine-tunes either the same way): LeRobot's
    cosine schedule, fitted to the run's --steps by LeRobot itself; None (the default, and every
    checkpoint saved before the field) keeps the rate constant."""
    from lerobot_ilsrd.policies.vanilla_bc.configuration_vanilla_bc import VanillaBCConfig

    config_class = {"ilsrd": ILSRDConfig, "vanilla_bc": VanillaBCConfig}[config_class]
    assert config_class().get_scheduler_preset() is None
    cfg = config_class(optimizer_lr=1e-3, scheduler_decay_lr=1e-5)
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer_lr)
    sched = cfg.get_scheduler_preset().build(opt, num_training_steps=200)
    lrs = []
    for _ in range(200):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-3) and lrs[100] == pytest.approx(0.5 * (1e-3 + 1e-5), rel=0.02)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-5) and all(a >= b for a, b in zip(lrs, lrs[1:]))
    with pytest.raises(ConfigFieldError, match="scheduler_decay_lr"):
        config_class(optimizer_lr=1e-3, scheduler_decay_lr=2e-3)


def test_the_paper_preset_is_table_1_and_section_3_3():
    """configs/ilsrd_paper.json against the paper's Table 1 (chunk 500, batch 256, 400 steps of
    AdamW at lr 7e-4 and wd 5e-5, 4 heads, 3 CVAE-encoder and 4 decoder layers) and §3.3 (state
    targets, memory [φ_z, ψ_s] fed to the decoder directly, the raw state embedded, Y = ψ_s +
    P_ADT, κ = 1/n with the weights normalised over all n, losses on normalised and physical values)."""
    import json

    from lerobot_ilsrd.presets import preset_path

    preset = json.loads(preset_path("ilsrd_paper").read_text())
    cfg = ILSRDConfig(**{k: v for k, v in preset["policy"].items() if k not in ("type", "device")}, **FEATURES)
    assert (preset["batch_size"], preset["steps"]) == (256, 400)
    assert (cfg.chunk_size, cfg.chunk_stride, cfg.prediction, cfg.horizon) == (500, 1, "state", 500)
    assert (cfg.n_heads, cfg.n_vae_encoder_layers, cfg.n_decoder_layers, cfg.n_encoder_layers) == (4, 3, 4, 0)
    assert (cfg.optimizer_lr, cfg.optimizer_weight_decay, type(cfg.get_optimizer_preset()).__name__) == \
        (7e-4, 5e-5, "AdamWConfig")
    assert cfg.decoder_target == "anchored" and cfg.positional_embedding == "paper"
    assert not cfg.multiscale_features and cfg.temporal_aggregation and cfg.kappa == 1 / 500
    assert not cfg.aggregation_renormalize  # w̃_i = w_i / Σ_{j=1..n} w_j also while fewer than n chunks exist
    assert cfg.physical_loss_weight > 0 and cfg.normalized_state_loss_weight > 0 and cfg.use_vae


@pytest.mark.parametrize("kw, one_token", [
    ({}, True), ({"pre_norm": True}, True), ({"positional_embedding": "paper"}, False),
    ({"decoder_target": "zero"}, True), ({"decoder_target": "learnable"}, False),
    ({"multiscale_features": False, "action_transform": "none"}, True),
    # (a 0.1 m sphere: these random states lie ~1-3 m out, not at its surface, where the stopping
    # deceleration's 1/gap amplifies float32 rounding)
    ({"keep_out_features": True, "keep_out_radius": 0.1}, True),
    ({"keep_out_features": True, "keep_out_radius": 0.1, "multiscale_features": False}, True),
    ({"feedforward_activation": "gelu", "n_encoder_layers": 2, "n_decoder_layers": 3, "chunk_stride": 1}, True)])
def test_the_compact_network_is_dense_chunk_rewritten(kw, one_token):
    torch.manual_seed(0)  # the initial weights too: float32 rounding then does not depend on the tests run before
    policy = ILSRDPolicy(config(**kw), dataset_stats=STATS).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # off the initialisation's zeros and ones (biases, LayerNorms, the learned target)
        for p in policy.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    compact = CompactNetwork(policy).eval()
    assert compact.decoder[0].identical == one_token and compact.head_folded
    state = torch.randn(9, 13, generator=g)
    with torch.no_grad():  # float32, normalisation folded into the weights: the roundings differ (~3e-5 seen)
        torch.testing.assert_close(compact(state), policy.dense_chunk(state), rtol=1e-4, atol=5e-5)


def test_keep_out_features_are_the_gap_closing_speed_and_stopping_deceleration():
    """At hand-placed states: 4 m from the chief's centre closing at 0.8 m/s stops at the 1 m
    sphere with 0.8²/(2·3) N/kg; receding gives no deceleration; the features reach ψ_s (three more
    inputs; off by default, so checkpoints from before keep their shapes)."""
    from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import KEEP_OUT_SCALES, keep_out_features

    states = torch.zeros(3, 13)
    states[:, 6] = 1.0
    states[0, :6] = torch.tensor([0.0, 4.0, 0.0, 0.0, -0.8, 0.0])  # on +y, towards the centre
    states[1, :6] = torch.tensor([3.0, 0.0, 4.0, 0.3, 0.0, 0.4])  # 5 m out, receding at 0.5 m/s
    states[2, :6] = torch.tensor([0.6, 0.0, 0.8, 0.0, 0.0, 0.0])  # inside the sphere: the gap's 1 mm floor
    g, c, a = KEEP_OUT_SCALES
    want = torch.tanh(torch.tensor([[3.0 / g, 0.8 / c, 0.8 ** 2 / 6.0 / a], [4.0 / g, -0.5 / c, 0.0],
                                    [1e-3 / g, 0.0, 0.0]]))
    torch.testing.assert_close(keep_out_features(states, 1.0), want)
    on, off = ILSRDPolicy(config(keep_out_features=True), dataset_stats=STATS), ILSRDPolicy(config(), dataset_stats=STATS)
    assert not off.config.keep_out_features and on.model.state_encoder.proj.in_features == off.model.state_encoder.proj.in_features + 3
    with pytest.raises(ConfigFieldError, match="keep_out_radius must be a finite number >= 0, got -1.0"):
        config(keep_out_radius=-1.0)


def test_an_attention_whose_output_bias_cannot_move_onto_its_values_still_traces(monkeypatch):
    """W_o too ill-conditioned to fold (forced here; seen with a trained checkpoint): the bias is
    kept as a buffer of its own, the trace (the PyTorch controller's path) runs and is dense_chunk."""
    from lerobot_ilsrd.policies.ilsrd import compact_ilsrd

    monkeypatch.setattr(compact_ilsrd.Attention, "FOLD_CONDITION", 0.0)
    policy = ILSRDPolicy(config(), dataset_stats=STATS).eval()
    policy.trace_inference()
    state = torch.randn(4, 13)
    with torch.no_grad():
        torch.testing.assert_close(policy.predict_action_chunk({"observation.state": state}),
                                   policy.dense_chunk(state), rtol=1e-4, atol=2e-5)
    assert policy._traced and all(ly.self_attn.b_out is not None for ly in CompactNetwork(policy).decoder)
