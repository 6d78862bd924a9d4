"""Registering this project's LeRobot types without importing LeRobot (or torch) up front.

`import lerobot_ilsrd` must make LeRobot know the policy types `ilsrd` and `vanilla_bc`, the env
type `spacecraft_docking` and the processor step `ilsrd_clip_action`, while the physics
(`lerobot_ilsrd.envs.dynamics`, `.task`, `.docking_env`) stays importable without LeRobot and
torch (seconds of import time). A registration is a side effect of importing the module that
defines the class, and it needs the LeRobot module holding the registry; so each of our
registering modules (`REGISTRANTS`) is imported once that LeRobot module is loaded:

* at once, by `install()`, if it is already loaded (LeRobot's plugin loader, which its CLIs call
  from `main()`, imports `lerobot_policy_ilsrd`, hence us, after LeRobot);
* otherwise by a `sys.meta_path` finder, when the import that loads it has finished.

"Finished" is the outermost import of a `lerobot.*` or `lerobot_ilsrd.*` module, not the registry
module itself: when `lerobot.configs.policies` has executed, `lerobot.configs` is still
half-initialised (its `__init__` stands at the line importing `.policies`), and so may be one of
our own modules that imports LeRobot (`policies.common`, which our config modules import). The
finder gives every such module a loader that counts how many of them are executing and
registers when the outermost has run; our registering modules import only LeRobot, our own
modules and libraries that import neither, so nothing they need is then half-initialised. The
module gets its own loader back once executed, and the finder leaves `sys.meta_path` once every
registry has been served.
"""

from __future__ import annotations

import importlib
import sys

REGISTRANTS = {  # LeRobot module holding a registry -> our modules that register into it
    "lerobot.configs.policies": (
        "lerobot_ilsrd.policies.ilsrd.configuration_ilsrd",
        "lerobot_ilsrd.policies.vanilla_bc.configuration_vanilla_bc",
    ),
    "lerobot.envs.configs": ("lerobot_ilsrd.envs.lerobot_env",),
    "lerobot.processor.pipeline": ("lerobot_ilsrd.policies.ilsrd.processor_ilsrd",),
}
_pending = dict(REGISTRANTS)
_executing = 0  # lerobot.* / lerobot_ilsrd.* modules executing now, through _CountingLoader


def _register_loaded() -> None:
    """Import our registering modules for every LeRobot registry now loaded (those imports may
    load further registries: hence the loop)."""
    while loaded := [r for r in _pending if r in sys.modules]:
        for name in _pending.pop(loaded[0]):
            importlib.import_module(name)
    if not _pending and _FINDER in sys.meta_path:
        sys.meta_path.remove(_FINDER)


class _CountingLoader:
    """A module's own loader, counting executions; the outermost one registers what it loaded."""

    def __init__(self, loader):
        self.loader = loader

    def __getattr__(self, name):  # create_module, get_resource_reader, get_source, ...
        return getattr(self.loader, name)

    def exec_module(self, module) -> None:
        global _executing
        _executing += 1
        try:
            self.loader.exec_module(module)
            if _executing == 1:
                _register_loaded()
        finally:
            _executing -= 1
            module.__loader__ = module.__spec__.loader = self.loader


class _Finder:
    """Finds `lerobot.*` / `lerobot_ilsrd.*` modules through the other finders, counting loader."""

    def find_spec(self, name, path, target=None):
        if name.partition(".")[0] not in ("lerobot", "lerobot_ilsrd"):
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _CountingLoader(spec.loader)
                return spec
        return None


_FINDER = _Finder()


def install() -> None:
    """Register into the LeRobot registries already loaded; the others when LeRobot loads them."""
    _register_loaded()
    if _pending and _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
