"""Entry module for LeRobot's plugin loader (distribution `lerobot_policy_ilsrd`), which LeRobot's
CLIs call after importing LeRobot: `import lerobot_ilsrd` then registers the env, env config,
policies and processor step at once (see `lerobot_ilsrd._registration`); and speeds up LeRobot's
delta-timestamp queries for `lerobot-train` (see `lerobot_ilsrd.dataset_tools.column_cache`)."""

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.dataset_tools import column_cache

column_cache.install()
