"""The expert taking over a learner's collision: through the real env and MPC, against the
physics of braking (a collision the box of thrust bounds can still stop is saved, one it cannot is not)."""

import json
import math

import numpy as np
import pytest

from lerobot_ilsrd.benchmark import rescue
from lerobot_ilsrd.envs.task import TASK


@pytest.fixture(scope="module")
def head_on_crash(tmp_path_factory):
    """An evaluation folder with one episode that flies straight at the chief's centre along +x at
    1 m/s from 10 m, commanding nothing, into the keep-out sphere."""
    out = tmp_path_factory.mktemp("crash")
    t = np.arange(0, 91)  # 9 s: from 10 m to 1.0 m
    states = np.zeros((len(t), 13))
    states[:, 0], states[:, 3], states[:, 6] = 10.0 - 0.1 * t, -1.0, 1.0
    (out / "trajectories").mkdir()
    np.savez_compressed(out / "trajectories" / "crash.npz", states=states, observations=states,
                        actions=np.zeros((len(t) - 1, 6)))
    row = {"key": "k", "protocol": "heldout", "env_kwargs": {}, "seed": 100000, "controller": "ilsrd",
           "status": "crashed", "trajectory": "trajectories/crash.npz", "metrics": {"collided": True}}
    (out / "episodes.jsonl").write_text(json.dumps(row) + "\n")
    return out


def test_the_expert_saves_what_the_thrust_box_can_stop_and_not_what_it_cannot(head_on_crash):
    bound = math.hypot(*TASK.max_thrust)  # the box's diagonal, the most braking along r̂
    rows = {r["before_s"]: r for r in rescue.rescues([head_on_crash], [3.0, 0.3], max_steps=400)}
    saved, lost = rows[3.0], rows[0.3]
    # 3 s out: 4 m from the centre at 1 m/s, stopping short of 1 m takes 1/6 N/kg, within the box.
    assert saved["distance"] == pytest.approx(4.0) and saved["needed"] == pytest.approx(1 / 6)
    assert saved["expert_status"] != "crashed" and saved["expert_closest"] > TASK.keep_out_radius
    assert saved["learner_braking"] == 0.0 and saved["expert_braking"] > 1 / 6
    # 0.3 s out: 1.3 m at 1 m/s takes 1/0.6 N/kg, far beyond it: nothing saves it.
    assert lost["needed"] > bound and lost["expert_status"] == "crashed"
