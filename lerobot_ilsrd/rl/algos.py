"""SAC and D4PG on one stable-baselines3 machinery: the algorithm table (`ALGOS`), the training
entry (`train`, with progress bar, episode log, checkpoints and resume) and the loader
(`load_controller`).

A run's `OUTPUT_DIR` holds `final_model.zip`, `config.json`, `episodes.csv` (`EpisodeLog`),
SB3's `sb3/from_<step>/progress.csv` (losses and the like, one row per finished episode) and
`checkpoints/<algo>_<step>.zip` with the latest `replay_buffer.pkl`. Every `.zip` carries
`ilsrd_meta` (algorithm, physical action bounds, whether privileged), which SB3 saves and
restores with the model's other attributes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm import tqdm

from . import d4pg, sac
from .config import OffPolicyConfig
from .wrappers import ActorController, EpisodeLog, action_limits, make_env

REPLAY_BUFFER = "replay_buffer.pkl"
FINAL = "final_model.zip"


@dataclass(frozen=True)
class Algo:
    """One row of the algorithm table: the SB3 class, its settings and their presets, and the
    policy of the asymmetric (privileged-critic) variant (None: the algorithm has none)."""

    cls: type[OffPolicyAlgorithm]
    config: type[OffPolicyConfig]
    presets: dict[str, OffPolicyConfig]
    privileged_policy: type | None = None


ALGOS: dict[str, Algo] = {
    "sac": Algo(SAC, sac.SACConfig, sac.PRESETS, sac.PrivilegedSACPolicy),
    "d4pg": Algo(d4pg.D4PG, d4pg.D4PGConfig, d4pg.PRESETS),
}


class _Progress(BaseCallback):
    """tqdm bar, episode log and a checkpoint each `every` env steps (`<algo>_<steps>.zip` and
    the replay buffer, overwritten: only the latest is kept). Runs after each vector env step,
    before that step's transitions are stored and its gradient updates (as SB3's own
    `CheckpointCallback`)."""

    def __init__(self, algo: str, total: int, checkpoint_dir: Path, every: int, log: EpisodeLog):
        super().__init__()
        self.algo, self.total, self.dir, self.every, self.log = algo, total, checkpoint_dir, every, log

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", desc=self.algo, mininterval=1.0)

    def _on_step(self) -> bool:
        n = self.training_env.num_envs
        self.bar.update(n)
        for info, done in zip(self.locals["infos"], self.locals["dones"]):
            if done:
                self.log.add(self.num_timesteps, float(info["episode"]["r"]), int(info["episode"]["l"]),
                             info["status"])
                self.bar.set_postfix(self.log.summary(), refresh=False)
        if self.num_timesteps // self.every > (self.num_timesteps - n) // self.every:
            self.model.save(self.dir / f"{self.algo}_{self.num_timesteps:09d}.zip")
            self.model.save_replay_buffer(self.dir / REPLAY_BUFFER)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _end_stored_episodes(buffer: ReplayBuffer) -> None:
    """Mark each env's last stored transition, unless terminal, as a time-limit truncation: a
    resumed run starts fresh episodes, so no n-step window may run on from it into them (it
    bootstraps from its own next observation instead). No effect on 1-step targets."""
    if buffer.full or buffer.pos > 0:
        last = buffer.pos - 1
        buffer.timeouts[last] = np.logical_or(buffer.timeouts[last], np.logical_not(buffer.dones[last]))


def train(algo: str, cfg: OffPolicyConfig, output_dir: str | Path, seed: int, obs_noise_std: float | list[float] = 0.0,
          asymmetric: bool = False, resume: bool = False) -> Path:
    """Train `algo` (a key of `ALGOS`) from scratch or, with `resume`, on from the latest
    checkpoint in `output_dir` (its networks, optimisers, step count and replay buffer; new
    episodes) up to `cfg.total_steps` env steps, and return the path of `final_model.zip`.
    `obs_noise_std`: std of the sensor noise (env units); `asymmetric`: the privileged critic."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {algo!r}")
    spec = ALGOS[algo]
    if not isinstance(cfg, spec.config):
        raise TypeError(f"cfg for {algo!r} must be a {spec.config.__name__}, got {type(cfg).__name__}")
    if asymmetric and spec.privileged_policy is None:
        raise ValueError(f"asymmetric=True: {algo} has no privileged critic")
    output_dir = Path(output_dir)
    ckpt_dir = output_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    if any(ckpt_dir.glob(f"{algo}_*.pt")):
        raise ValueError(f"{ckpt_dir} holds .pt checkpoints of the former hand-written D4PG trainer, which can no "
                         "longer be resumed; train into a new output_dir (--output-dir)")
    latest = max(ckpt_dir.glob(f"{algo}_*.zip"), default=None)
    if latest is not None and not resume:
        raise FileExistsError(f"{ckpt_dir} already holds checkpoints; pass resume=True (--resume) to continue")
    venv = DummyVecEnv([partial(make_env, obs_noise_std, asymmetric, cfg.max_episode_steps)] * cfg.num_envs)
    if latest is not None:
        model = spec.cls.load(latest, env=venv, device="cpu")
        model.load_replay_buffer(ckpt_dir / REPLAY_BUFFER)
        if model.replay_buffer.n_envs != cfg.num_envs:
            raise ValueError(f"{type(cfg).__name__}.num_envs={cfg.num_envs}, but {latest} was trained with "
                             f"{model.replay_buffer.n_envs} envs")
        _end_stored_episodes(model.replay_buffer)
        model._last_obs = None  # the saved env state is gone: start fresh episodes
        model.set_random_seed(seed + model.num_timesteps)
    else:
        model = spec.cls(spec.privileged_policy if asymmetric else "MlpPolicy", venv, seed=seed, device="cpu",
                         **cfg.sb3_kwargs())
        low, high = action_limits(venv.envs[0])
        model.ilsrd_meta = {"algo": algo, "action_low": low, "action_high": high, "privileged": asymmetric}
    model.set_logger(configure(str(output_dir / "sb3" / f"from_{model.num_timesteps:09d}"), ["csv"]))
    (output_dir / "config.json").write_text(json.dumps(
        {"algo": algo, "seed": seed, "obs_noise_std": obs_noise_std, "asymmetric": asymmetric, "config": asdict(cfg),
         **model.ilsrd_meta}, indent=2))
    log = EpisodeLog(output_dir / "episodes.csv")
    try:
        if cfg.total_steps > model.num_timesteps:
            model.learn(cfg.total_steps - model.num_timesteps, log_interval=1, reset_num_timesteps=False,
                        callback=_Progress(algo, cfg.total_steps, ckpt_dir, cfg.checkpoint_every, log))
    finally:
        log.close()
        model.logger.close()
        venv.close()
    model.save(output_dir / FINAL)
    return output_dir / FINAL


def load_controller(path: str | Path) -> ActorController:
    """A benchmark `Controller` from a SAC or D4PG `.zip` (a final model or a checkpoint), acting
    deterministically: SAC the tanh of its mean action, D4PG its actor without noise."""
    from ..controllers.registry import checkpoint_type

    algo = checkpoint_type(Path(path))
    if algo not in ALGOS:
        raise ValueError(f"{path} is a {algo!r} checkpoint, not one of {sorted(ALGOS)}")
    model = ALGOS[algo].cls.load(path, device="cpu")
    meta = getattr(model, "ilsrd_meta", None)
    if meta is None:
        raise ValueError(f"{path} is a stable-baselines3 {algo} model without ilsrd_meta (its physical action bounds): "
                         "not one trained by lerobot_ilsrd.rl")

    def actor(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    return ActorController(actor, meta["action_low"], meta["action_high"], meta["privileged"])
