"""Spacecraft docking physics, environment and metrics (installed as `lerobot_ilsrd.envs`). Every
module but `lerobot_env` (LeRobot's env config) imports neither torch nor LeRobot."""
