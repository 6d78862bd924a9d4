"""ilsrd's history (`history_steps`): LeRobot's delta indices, the same network input in training
and in closed loop, history_steps=0 unchanged, the real lerobot-train, and export refused."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.controllers.policy import PolicyController
from lerobot_ilsrd.envs.checks import ConfigFieldError
from lerobot_ilsrd.envs.rollout import rollout
from lerobot_ilsrd.policies.ilsrd.compact_ilsrd import CompactNetwork
from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import ILSRDPolicy
from lerobot_ilsrd.policies.ilsrd.processor_ilsrd import make_ilsrd_pre_post_processors

from conftest import BIN, REPO, run
from test_export import cli, error_line
from test_policy import STATS, batch_for, config

K = 3


def record_history(policy) -> list:
    """The history input of every call of the network, in order."""
    seen = []
    policy.model.register_forward_pre_hook(lambda m, args, kwargs: seen.append(kwargs["history"]), with_kwargs=True)
    return seen


@pytest.mark.parametrize("kwargs, observations", [
    ({}, None), ({"aux_state_loss_weight": 0.5}, [0, 2, 4, 6, 8, 10, 12, 14, 16]),
    ({"history_steps": 2}, [-2, -1, 0]),
    ({"history_steps": 2, "prediction": "state"}, [-2, -1, 0, 2, 4, 6, 8, 10, 12, 14, 16])])
def test_history_steps_prepend_the_past_to_the_delta_indices(kwargs, observations):
    cfg = config(**kwargs)
    assert cfg.observation_delta_indices == observations
    assert cfg.action_delta_indices == [-2, -1] * ("history_steps" in kwargs) + [0, 2, 4, 6, 8, 10, 12, 14]


@pytest.mark.parametrize("value", [-1, 1.5, True, "2"])
def test_a_bad_history_steps_is_refused_naming_the_field(value):
    with pytest.raises(ConfigFieldError, match="history_steps must be an integer >= 0"):
        config(history_steps=value)
    with pytest.raises(ConfigFieldError, match="history_actions must be true or false"):
        config(history_steps=2, history_actions=str(value))


def test_without_history_the_policy_is_the_one_before_history_and_old_checkpoints_load(tmp_path):
    """Values of a seeded history_steps=0 policy as the code before `history_steps` gave them
    (the same parameters, loss and chunk), and a checkpoint whose config predates the field."""
    torch.manual_seed(0)
    cfg = config(aux_state_loss_weight=0.5)
    policy = ILSRDPolicy(cfg, dataset_stats=STATS)
    state = policy.state_dict()
    assert (len(state), sum(v.numel() for v in state.values())) == (86, 49535) and policy.model.history_proj is None
    assert sum(p.double().sum().item() for p in policy.parameters()) == pytest.approx(370.2091457126653, rel=1e-9)
    policy.train()
    torch.manual_seed(1)
    assert policy.forward(batch_for(cfg))[0].item() == pytest.approx(85.86084747314453, rel=1e-5)
    policy.eval()
    with torch.no_grad():
        chunk = policy.dense_chunk(torch.linspace(-1, 1, 13)[None])[0, ::5]
    np.testing.assert_allclose(chunk[:2, :3], [[-0.19551904, -0.02842308, 0.17052761],
                                               [-0.20682199, -0.03821324, 0.16755138]], rtol=1e-5)
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["history_steps"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    loaded = ILSRDPolicy.from_pretrained(tmp_path)
    assert loaded.config.history_steps == 0
    s = torch.randn(3, 13)
    assert torch.equal(loaded.dense_chunk(s), policy.dense_chunk(s))


@pytest.mark.parametrize("kwargs", [{}, {"aux_state_loss_weight": 0.5}, {"history_actions": False},
                                    {"history_encoding": "authority"}, {"history_encoding": "thrust_authority"}])
def test_training_and_closed_loop_give_the_network_the_same_history(tiny_dataset, kwargs):
    """The key oracle: the second episode's first frames as lerobot-train's batches (LeRobot's
    dataset at the policy's delta timestamps, preprocessed) and the same episode fed step by step
    to select_action, with the dataset's actions in place of the policy's: the network sees
    equal history inputs, pads before the episode's first step included (with the authority
    encoding: equal estimates, the prior's at the episode's first step)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    cfg = config(history_steps=K, temporal_aggregation=False, n_action_steps=1, **kwargs)
    meta = LeRobotDatasetMetadata(REPO, root=tiny_dataset)
    ds = LeRobotDataset(REPO, root=tiny_dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    policy = ILSRDPolicy(cfg, dataset_stats=meta.stats)
    pre, _ = make_ilsrd_pre_post_processors(cfg, dataset_stats=meta.stats)
    start, steps = meta.episodes[1]["dataset_from_index"], K + 3
    items = [ds[start + t] for t in range(steps)]
    batches = [pre(default_collate([item])) for item in items]
    seen = record_history(policy)
    policy.train()
    for batch in batches:
        policy.forward(batch)
    assert all(torch.equal(b["observation.state_is_pad"][0, :K], torch.arange(K) < K - t) for t, b in enumerate(batches))

    policy.eval()
    step, network = iter(batches), policy.predict_action_chunk

    def the_datasets_action(batch):  # the network runs; the action executed is the dataset's
        network(batch)
        return next(step)["action"][:, K:K + 1]

    policy.predict_action_chunk = the_datasets_action
    policy.reset()
    for item in items:
        policy.select_action(pre({"observation.state": item["observation.state"][K]}))
    trained, closed_loop = seen[:steps], seen[steps:]
    assert len(closed_loop) == steps
    for t in range(steps):
        assert torch.equal(trained[t], closed_loop[t]), t
        if cfg.history_encoding != "steps":
            assert trained[t].shape == (1, 3 if "thrust" in cfg.history_encoding else 6)
            assert (t == 0) == (not trained[t].any())
            continue
        pad = trained[t][0, :, -1]
        assert torch.equal(pad, (torch.arange(K) < K - t).float())
        assert not trained[t][0, pad.bool(), :-1].any()
        actions = trained[t][0, ~pad.bool(), 13:19]
        if kwargs.get("history_actions", True):
            assert t == 0 or actions.abs().sum() > 0  # the past actions are there
        else:
            assert not actions.any() and (t == 0 or trained[t][0, ~pad.bool(), :13].abs().sum() > 0)  # states only


def test_select_action_conditions_on_its_own_clipped_outputs_until_reset():
    cfg = config(history_steps=2, action_transform="none")  # outputs unbounded: the clip shows
    policy = ILSRDPolicy(cfg, dataset_stats=STATS).eval()
    with torch.no_grad():
        policy.model.head.bias.add_(torch.tensor([50.0, -50, 0, 0, 0, 0]))  # past the thrust limits
    seen = record_history(policy)
    states = torch.randn(4, 2, 13)
    low, high = policy._norm_action(policy.action_bounds)
    for _ in range(2):  # the second episode starts afresh
        policy.reset()
        outputs = [policy.select_action({"observation.state": s}) for s in states]
    assert len(seen) == 8 and torch.equal(seen[4], torch.cat([torch.zeros(2, 2, 19), torch.ones(2, 2, 1)], -1))
    history = seen[7]
    assert torch.equal(history[:, :, :13], states[1:3].transpose(0, 1) - states[3].unsqueeze(1))
    clipped = torch.stack([torch.clamp(outputs[i], low, high) for i in (1, 2)], 1)
    assert torch.equal(history[:, :, 13:19], clipped) and not torch.equal(clipped, torch.stack(outputs[1:3], 1))
    assert not history[:, :, 19].any()


@pytest.mark.parametrize("prediction, encoding", [("action", "steps"), ("state", "steps"), ("action", "thrust_authority")])
def test_the_trace_of_a_history_policy_is_its_dense_chunk(prediction, encoding):
    policy = ILSRDPolicy(config(history_steps=2, prediction=prediction, history_encoding=encoding),
                         dataset_stats=STATS).eval()
    with pytest.raises(ValueError, match="history_steps must be 0, got 2"):
        CompactNetwork(policy)
    history = torch.randn(5, 2, 20)
    history[..., -1] = 0  # no pads: the authority estimate has steps to fit
    batch = {"observation.state": torch.randn(5, 13), "history": history}
    reference = policy.predict_action_chunk(batch)
    policy.trace_inference()
    torch.testing.assert_close(policy.predict_action_chunk(batch), reference, rtol=1e-5, atol=1e-6)
    assert policy._traced


@pytest.fixture(scope="module")
def history_checkpoint(tiny_dataset, tmp_path_factory):
    """A history_steps=2 `ilsrd` from the real lerobot-train (3 steps on the tiny dataset)."""
    tmp = tmp_path_factory.mktemp("history")
    out = tmp / "train"
    run([BIN / "lerobot-train", "--policy.type=ilsrd", "--policy.history_steps=2", f"--dataset.repo_id={REPO}",
         f"--dataset.root={tiny_dataset}", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
         "--num_workers=0", "--steps=3", "--batch_size=4", "--save_freq=3", "--policy.chunk_size=6",
         "--policy.chunk_stride=2", f"--output_dir={out}"], tmp)
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_with_history_acts_in_closed_loop_and_export_refuses_it(history_checkpoint, tmp_path):
    checkpoint = history_checkpoint
    controller = PolicyController(checkpoint)
    assert controller.policy.config.history_steps == 2 and controller.policy.model.history_proj is not None
    traj = rollout(gym.make("SpacecraftDocking-v0", max_episode_steps=30), controller, seed=3)
    assert len(traj.actions) == 30 and np.isfinite(traj.actions).all() and len(controller.policy._history) == 2
    assert (np.abs(traj.actions) <= np.r_[[0.2] * 3, [8.0] * 3]).all()
    res = cli("ilsrd-export", "--policy-path", checkpoint, "--output-dir", tmp_path / "onnx", cwd=tmp_path)
    assert "history_steps=2" in error_line(res, "ilsrd-export") and res.returncode == 1
    assert not (tmp_path / "onnx").exists()


def test_lerobot_train_with_an_authority_estimate_acts_in_closed_loop_and_dagger_gives_it_no_lead_in(
        tiny_dataset, tmp_path):
    from lerobot_ilsrd.workflows import dagger

    out = tmp_path / "train"
    run([BIN / "lerobot-train", "--policy.type=ilsrd", "--policy.history_steps=4", "--policy.history_encoding=thrust_authority",
         f"--dataset.repo_id={REPO}", f"--dataset.root={tiny_dataset}", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0", "--steps=2", "--batch_size=4",
         "--save_freq=2", "--policy.chunk_size=6", "--policy.chunk_stride=2", f"--output_dir={out}"], tmp_path)
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    controller = PolicyController(checkpoint)
    assert controller.policy.model.history_proj.in_features == 3
    traj = rollout(gym.make("SpacecraftDocking-v0", max_episode_steps=12), controller, seed=3)
    assert len(traj.actions) == 12 and np.isfinite(traj.actions).all()
    assert dagger.lead_in_steps(checkpoint) == 0  # the expert's labels are not the actions flown


def test_lerobot_eval_flies_a_history_checkpoint_with_thrust_compensation_and_refuses_it_without_history(
        history_checkpoint, checkpoint, tmp_path):
    """The flag is the checkpoint's config read by the real CLI: `--policy.thrust_compensation=true`
    flies a misaligned plant; on a checkpoint without a history it is refused naming the field."""
    flags = ["--env.type=spacecraft_docking", "--env.randomize={thrust_misalignment_deg: [75, 75]}", "--env.episode_length=15",
             "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", "--policy.thrust_compensation=true"]
    run([BIN / "lerobot-eval", f"--policy.path={history_checkpoint}", *flags, f"--output_dir={tmp_path / 'eval'}"],
        tmp_path)
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    res = cli("lerobot-eval", f"--policy.path={checkpoint}", *flags, f"--output_dir={tmp_path / 'refused'}",
              cwd=tmp_path)
    assert res.returncode != 0 and "thrust_compensation" in res.stderr + res.stdout and "history_steps=0" in res.stderr + res.stdout


def test_a_dagger_segment_begins_with_the_history_its_rollout_flew(history_checkpoint, tmp_path):
    """DAgger for a history policy: each segment's first k frames are the k observations its
    policy acted on before the visited state (the rollout rerun alone is the oracle), with the
    rewards it got there and the labels of the expert run over them in turn (a fresh expert fed
    them is the oracle), so LeRobot serves the segment's first own frame the policy's past, not a
    pad. A visit at the rollout's start has none; the lead-in keys the segments apart."""
    import argparse

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ilsrd.dataset_tools import record as rec
    from lerobot_ilsrd.workflows import dagger

    k = dagger.lead_in_steps(history_checkpoint)
    assert k == 2
    settings = rec.RecordingSettings(expert="mpc", episode_steps=30)
    visits = dagger.visited_states(history_checkpoint, settings, [500_000], steps=12, every=5, lead_in=k)
    assert [v.step for v in visits] == [0, 5, 10] and [len(v.lead_in) for v in visits] == [0, 2, 2]
    flown = rollout(settings.make_env(), PolicyController(history_checkpoint), seed=500_000, max_steps=12)
    for v in visits[1:]:
        np.testing.assert_array_equal([o for o, _ in v.lead_in], flown.observations[v.step - k:v.step])
        np.testing.assert_array_equal([r for _, r in v.lead_in], flown.rewards[v.step - k:v.step])
        np.testing.assert_array_equal(v.state, flown.states[v.step])

    args = argparse.Namespace(rollout_steps=12, label_every=5, segment_steps=4)
    jobs = dagger.segment_jobs(visits, 1, "0" * 16, args, lead_in=k)
    assert jobs[1].key != dagger.segment_jobs(visits, 1, "0" * 16, args)[1].key
    root = tmp_path / "ds"
    rec.create_root(root, REPO, settings)
    assert rec.run_jobs(REPO, root, jobs, settings) == 3
    metas = rec.recorded_episodes(root)
    assert [m["length"] for m in metas] == [4, 6, 6] and [m.get("lead_in") for m in metas] == [None, 2, 2]
    ds = LeRobotDataset(REPO, root=root, delta_timestamps={"observation.state": [-0.2, -0.1, 0.0]})
    env = settings.make_env()
    for e, v in ((1, visits[1]), (2, visits[2])):
        first = ds.meta.episodes[e]["dataset_from_index"]
        expert = rec.make_expert("mpc", env)
        expert.reset()
        labels = np.clip([expert.act(np.float32(o)) for o, _ in v.lead_in], env.unwrapped.action_low,
                         env.unwrapped.action_high).astype(np.float32)
        frames = [ds[first + i] for i in range(k)]
        np.testing.assert_allclose(np.stack([f["action"].numpy() for f in frames]), labels, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal([f["next.reward"].item() for f in frames],
                                      np.float32([r for _, r in v.lead_in]))
        own = ds[first + k]  # the segment's first own frame: its past is the rollout's, no pad
        assert not own["observation.state_is_pad"].any()
        np.testing.assert_array_equal(own["observation.state"][:k].numpy(),
                                      np.float32([o for o, _ in v.lead_in]))
        assert np.allclose(metas[e]["initial_state"], v.state)


def window_on(params, steps: int, seed: int = 0):
    """`steps` + 1 noiseless states of plant `params` under random commands (thrust within its
    limits, torque within a quarter of them, so the body rate and its gyroscopic term stay small)
    from a slow start near the port, and the `steps` commands."""
    from lerobot_ilsrd.envs import dynamics as dyn

    rng = np.random.default_rng(seed)
    plant = dyn.Plant(params, 0.1)
    states = [np.r_[5.0, -3.0, 2.0, 0.05, -0.02, 0.01, 1.0, 0, 0, 0, 0.01, -0.02, 0.01]]
    actions = rng.uniform(-1, 1, (steps, 6)) * np.r_[[0.2] * 3, [2.0] * 3]
    for a in actions:
        states.append(plant.step(states[-1], a))
    return np.array(states), actions


def window_input(policy, observed: np.ndarray, actions: np.ndarray):
    """(past, now, history input) of a window of observed states (k + 1, 13) and the commands (k, 6), normalised
    as the policy sees them: past (1, k, 13), now (1, 13), history (1, k, 20)."""
    norm_state = lambda x: (torch.tensor(x, dtype=torch.float32) - policy.state_mean) / (policy.state_std + 1e-8)  # noqa: E731
    past, now = norm_state(observed[:-1]).unsqueeze(0), norm_state(observed[-1:])
    history = policy.history_input(past, policy._norm_action(torch.tensor(actions, dtype=torch.float32)).unsqueeze(0),
                                   torch.zeros(1, len(actions), dtype=torch.bool), now)
    return past, now, history


@pytest.mark.parametrize("mismatch, expected", [
    ({}, [1.0] * 6),
    ({"mass_factor": 1.25, "thrust_gain": (0.5, 0.8, 1.2), "inertia_factor": (2.0, 1.0, 0.5)},
     [0.4, 0.64, 0.96, 0.5, 1.0, 2.0])])
def test_the_authority_estimate_recovers_the_true_plants_gain_per_axis(mismatch, expected):
    """The closed form: on a plant whose thrust gain g and mass factor m are known, with noiseless
    readings, the least-squares estimate over the window is g / m on each velocity axis and 1 / f
    (inertia factor) on each body rate, with a weak prior, up to the gyroscopic term the nominal
    model computes with the nominal inertia (~3e-3 on the rates here); the default prior pulls it
    towards 1, never past it."""
    from lerobot_ilsrd.envs import dynamics as dyn

    policy = ILSRDPolicy(config(history_steps=K * 40, history_encoding="authority", authority_prior_std=10.0),
                         dataset_stats=STATS)
    nominal = policy.nominal_plant
    states, actions = window_on(dyn.Mismatch(**mismatch).params(nominal), K * 40)
    past, now, history = window_input(policy, states, actions)
    gain = 1 + policy.authority_estimate(history, now)[0]
    assert (np.abs(gain.numpy() - expected) <= np.r_[[1e-3] * 3, [1e-2] * 3]).all(), gain
    default = ILSRDPolicy(config(history_steps=K * 40, history_encoding="authority"), dataset_stats=STATS)
    shrunk = 1 + default.authority_estimate(history, now)[0]
    assert ((shrunk - 1) * (gain - 1) >= 0).all() and ((shrunk - 1).abs() <= (gain - 1).abs() + 1e-6).all()
    # Pads and a window without commands carry no evidence: the prior, 1.
    pads = policy.history_input(past, torch.zeros(1, K * 40, 6), torch.ones(1, K * 40, dtype=torch.bool), now)
    assert not policy.authority_estimate(pads, now).any()


def authority_estimate_of(policy, observed: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """1 + the policy's authority estimate (6,) over a window of observed states (k + 1, 13) and the commands (k, 6)."""
    _, now, history = window_input(policy, observed, actions)
    return 1 + policy.authority_estimate(history, now)[0].numpy()


@pytest.mark.parametrize("scale", [0.0, 1.0, 10.0, 30.0])
def test_the_noise_level_reads_the_windows_sensor_noise(scale):
    """The oracle: readings of a known plant with Gaussian noise scale × SENSOR_NOISE_STD give a
    position residual variance scale² × 2σ² (two readings; the velocity noise adds dt²σ_v², 1e-4 of
    it): `noise_level` is scale² within sampling error over 400 pairs, and 1 (its floor) at and
    below the nominal noise."""
    from lerobot_ilsrd.envs import dynamics as dyn
    from lerobot_ilsrd.envs.task import SENSOR_NOISE_STD

    policy = ILSRDPolicy(config(history_steps=400, history_encoding="authority", authority_noise_estimate=True),
                         dataset_stats=STATS)
    states, actions = window_on(policy.nominal_plant, 400)
    observed = states + scale * np.array(SENSOR_NOISE_STD) * np.random.default_rng(1).standard_normal(states.shape)
    predicted = dyn.Plant(policy.nominal_plant, 0.1).step_batch(observed[:-1], actions)
    residual = torch.tensor(observed[1:, :3] - predicted[:, :3]).unsqueeze(0)
    level = policy.noise_level(residual, torch.ones(1, 400, 1, dtype=torch.float64)).item()
    assert level == pytest.approx(max(scale ** 2, 1.0), rel=0.2)
    assert policy.noise_level(residual, torch.zeros(1, 400, 1, dtype=torch.float64)).item() == 1.0  # no pair: the floor


def test_with_the_noise_estimate_commands_that_answer_sensor_noise_do_not_bias_the_authority():
    """The closed-loop bias the estimate removes: a PD hold at the port on readings with 10× the
    nominal noise commands against the noise, so the residual of the next reading correlates with the
    command and the nominal prior lets the estimate read a stronger plant than the true nominal one
    (ĝ > 1.1 on every thrust axis); weighted by the window's noise the prior keeps it at 1 (± 0.05),
    while on a weak plant under large commands (g = 0.5) both read the same."""
    from lerobot_ilsrd.envs import dynamics as dyn
    from lerobot_ilsrd.envs.task import SENSOR_NOISE_STD, TASK

    k = 50
    fixed, adaptive = (ILSRDPolicy(config(history_steps=k, history_encoding="authority", authority_noise_estimate=on),
                                   dataset_stats=STATS) for on in (False, True))
    plant, rng = dyn.Plant(fixed.nominal_plant, 0.1), np.random.default_rng(2)
    port, std = np.array(TASK.target_position), 10 * np.array(SENSOR_NOISE_STD)
    state = np.r_[port, [0.0] * 3, TASK.target_quaternion, [0.0] * 3]
    observed, actions = [state + std * rng.standard_normal(13)], []
    for _ in range(k):
        o = observed[-1]
        actions.append(np.r_[np.clip(-0.05 * (o[:3] - port) - 0.5 * o[3:6], -0.2, 0.2), [0.0] * 3])
        state = plant.step(state, actions[-1])
        observed.append(state + std * rng.standard_normal(13))
    observed, actions = np.array(observed), np.array(actions)
    assert (authority_estimate_of(fixed, observed, actions)[:3] > 1.1).all()
    assert np.abs(authority_estimate_of(adaptive, observed, actions)[:3] - 1).max() <= 0.05
    weak_states, weak_actions = window_on(dyn.Mismatch(thrust_gain=0.5).params(fixed.nominal_plant), k)
    assert np.allclose(authority_estimate_of(fixed, weak_states, weak_actions),
                       authority_estimate_of(adaptive, weak_states, weak_actions))


def rotation_matrix(angle_deg: float, axis) -> np.ndarray:
    """Rodrigues' formula: the rotation by angle_deg about axis (the oracle, not the quaternion code)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(angle_deg)
    return np.eye(3) + np.sin(a) * cross + (1 - np.cos(a)) * cross @ cross


TURNED = {"mass_factor": 1.25, "thrust_gain": 0.8, "thrust_misalignment_deg": 75.0, "thrust_misalignment_axis": (1.0, -2.0, 0.5)}


def test_the_thrust_response_estimate_recovers_a_turned_and_weakened_thruster_set():
    """The closed form: with noiseless readings of a plant whose thrusters are turned by 75° about
    a body axis, with gain g and mass factor m, the body-frame fit over the window is (g/m)·M, M
    the rotation (Rodrigues' formula), up to the attitude's turn within a step (~2e-3 rad here); the
    sums of two halves of the window give the same fit as the whole (the closed loop adds one
    step's sums at a time); pads carry no evidence (the prior, I)."""
    from lerobot_ilsrd.envs import dynamics as dyn

    k = 120
    policy = ILSRDPolicy(config(history_steps=k, history_encoding="authority", authority_prior_std=10.0,
                                thrust_compensation=True), dataset_stats=STATS)
    states, actions = window_on(dyn.Mismatch(**TURNED).params(policy.nominal_plant), k)
    past, now, history = window_input(policy, states, actions)
    expected = 0.8 / 1.25 * rotation_matrix(75.0, TURNED["thrust_misalignment_axis"])
    found = policy.thrust_response_estimate(history, now)[0].numpy()
    assert np.abs(found - expected).max() <= 5e-3, found
    halves = []
    for a, b in ((0, 60), (60, k)):
        _, end, window = window_input(policy, states[a:b + 1], actions[a:b])
        halves.append(policy.thrust_response_sums(window, end))
    summed = policy.thrust_response({key: halves[0][key] + halves[1][key] for key in halves[0]})[0].numpy()
    assert np.allclose(summed, found, atol=1e-6)
    pads = policy.history_input(past, torch.zeros(1, k, 6), torch.ones(1, k, dtype=torch.bool), now)
    assert torch.allclose(policy.thrust_response_estimate(pads, now)[0], torch.eye(3))


def test_compensated_thrust_is_realised_as_commanded_or_kept_in_direction_within_the_limits():
    """`compensate_thrust` at the true response: the true plant (dynamics.realised_thrust) turns
    the sent thrust into the commanded one; where that needs more than the thrust limit (a weak
    plant), the sent thrust keeps the direction of the exact inverse at the limit; the torque passes."""
    from lerobot_ilsrd.envs import dynamics as dyn

    policy = ILSRDPolicy(config(history_steps=2, thrust_compensation=True), dataset_stats=STATS)
    rng = np.random.default_rng(4)
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    state = np.r_[rng.standard_normal(6), q, rng.standard_normal(3) * 0.01]
    norm_state = ((torch.tensor(state, dtype=torch.float32) - policy.state_mean) / (policy.state_std + 1e-8))[None]
    for gain, command in ((1.0, [0.05, -0.08, 0.03]), (0.3, [0.15, -0.18, 0.1])):
        mismatch = {**TURNED, "mass_factor": 1.0, "thrust_gain": gain}
        params = dyn.Mismatch(**mismatch).params(policy.nominal_plant)
        response = torch.tensor(gain * rotation_matrix(75.0, TURNED["thrust_misalignment_axis"]), dtype=torch.float32)[None]
        action = torch.tensor([*command, 1.0, -2.0, 0.5], dtype=torch.float32)
        sent = policy._unnorm_action(policy.compensate_thrust(policy._norm_action(action)[None], norm_state, response))[0]
        realised = np.array(dyn.realised_thrust(q, sent[:3].double().numpy(), params))
        assert torch.allclose(sent[3:], action[3:], atol=1e-5)
        if gain == 1.0:
            assert np.allclose(realised, command, atol=1e-5)
        else:  # the inverse asks for more than 0.2 N/kg: the same direction, at the limit
            assert np.abs(sent[:3].numpy()).max() == pytest.approx(0.2, rel=1e-5)
            assert np.allclose(realised / np.linalg.norm(realised), np.array(command) / np.linalg.norm(command), atol=1e-5)
            assert np.linalg.norm(realised) < np.linalg.norm(command)


def test_in_closed_loop_thrust_compensation_learns_the_plant_and_the_network_keeps_its_own_commands():
    """On a turned thruster set without sensor noise, the closed loop's fit over every step since
    reset approaches (g/m)·M, the policy returns the compensated action and keeps the one it
    commanded in the history the network sees; reset() forgets the plant. (The untrained network's
    torques would spin the deputy past any attitude model: the loop flies its thrust alone.)"""
    torch.manual_seed(0)
    policy = ILSRDPolicy(config(history_steps=4, history_encoding="thrust_authority", thrust_compensation=True,
                                authority_prior_std=10.0), dataset_stats=STATS).eval()  # a weak prior: the fit alone
    seen = record_history(policy)
    env = gym.make("SpacecraftDocking-v0", **TURNED)
    start = np.r_[60.0, -40.0, 20.0, 0.1, 0.0, -0.1, 1.0, 0.0, 0.0, 0.0, 0.3, -0.2, 0.1]
    obs, _ = env.reset(seed=5, options={"initial_state": start})
    norm = lambda o: ((torch.tensor(o, dtype=torch.float32) - policy.state_mean) / (policy.state_std + 1e-8))[None]  # noqa: E731
    policy.reset()
    for _ in range(150):
        action = policy._unnorm_action(policy.select_action({"observation.state": norm(obs["agent_pos"])}))[0]
        obs, *_ = env.step(np.r_[action[:3].numpy(), [0.0] * 3])
    expected = 0.8 / 1.25 * rotation_matrix(75.0, TURNED["thrust_misalignment_axis"])
    assert np.abs(policy.thrust_response(policy._response_sums)[0].numpy() - expected).max() <= 0.02
    _, commanded, sent = policy._history[-1]
    assert not torch.allclose(commanded, sent) and torch.allclose(policy._norm_action(action)[None], sent, atol=1e-5)
    assert len(seen) == 150  # the network's history held the commanded actions: a pad-free window of them
    history = policy._closed_loop_history(norm(obs["agent_pos"]))
    assert torch.equal(history[0, -1, 13:19], commanded[0])
    policy.reset()
    assert not policy._response_sums and not policy._history


def test_thrust_compensation_without_a_history_is_refused_naming_the_field():
    with pytest.raises(ConfigFieldError, match="thrust_compensation.*history_steps=0"):
        config(thrust_compensation=True)
    with pytest.raises(ConfigFieldError, match="thrust_compensation"):
        config(thrust_compensation="yes")


def test_a_bad_history_encoding_is_refused_naming_the_field():
    with pytest.raises(ConfigFieldError, match="history_encoding must be one of"):
        config(history_steps=2, history_encoding="raw")
    with pytest.raises(ConfigFieldError, match="history_encoding 'authority' .* history_steps=0"):
        config(history_encoding="authority")
    with pytest.raises(ConfigFieldError, match="history_encoding 'authority' .* history_actions=False"):
        config(history_steps=2, history_encoding="authority", history_actions=False)
    with pytest.raises(ConfigFieldError, match="history_encoding 'thrust_authority' .* history_steps=0"):
        config(history_encoding="thrust_authority")
    with pytest.raises(ConfigFieldError, match="authority_prior_std"):
        config(history_steps=2, history_encoding="authority", authority_prior_std=0)
    with pytest.raises(ConfigFieldError, match="authority_noise_estimate"):
        config(history_steps=2, history_encoding="authority", authority_noise_estimate="yes")
    with pytest.raises(ConfigFieldError, match="authority_noise_estimate weighs .* got 'steps'"):
        config(history_steps=2, authority_noise_estimate=True)


def test_the_authority_check_finds_each_recorded_plant(tmp_path, capsys):
    """`python -m lerobot_ilsrd.benchmark.authority` on a real recording: plants of known gain and
    mass, noiseless readings, the PD expert's first steps: the estimate over the first window
    follows g/m per axis, pulled towards 1 by the prior where an axis saw little thrust, never past
    it; a bad window is refused."""
    from lerobot_ilsrd.benchmark import authority
    from lerobot_ilsrd.dataset_tools import record as rec

    root = tmp_path / "ds"
    rec.main(["--root", str(root), "--repo-id", REPO, "--num-episodes", "4", "--episode-steps", "60", "--expert", "pd",
              "--randomize", "thrust_gain=0.5:1.3", "mass_factor=0.8:1.5"])
    found, truth = authority.estimates(root, 40, "start")
    assert found.shape == truth.shape == (4, 6) and truth[:, :3].std() > 0.1
    pull, away = found[:, :3] - 1, truth[:, :3] - 1
    assert (pull * away > 0).all() and (np.abs(pull) <= np.abs(away) + 0.02).all()
    velocity = authority.summary(found, truth)[0]
    assert velocity["correlation"] > 0.9 and velocity["median_error"] < 0.03
    authority.main([str(root), "--window", "40"])
    assert f"velocity: 4 episodes, correlation {velocity['correlation']:.3f}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        authority.main([str(root), "--window", "0"])
    assert "--window must be >= 1, got 0" in capsys.readouterr().err
