"""The lerobot-train presets, installed as package data `lerobot_ilsrd.configs` (see `lerobot_ilsrd.presets`)."""
