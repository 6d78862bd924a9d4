"""What importing costs and registers, each case in a fresh interpreter: the physics without
torch or LeRobot; LeRobot's registries knowing our types whichever is imported first."""

import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import ENV


def interpret(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=ENV, capture_output=True, text=True,
                          timeout=300)


def assert_ran(out: subprocess.CompletedProcess) -> None:
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]


def python(code: str) -> None:
    assert_ran(interpret(code))


POLICIES = textwrap.dedent("""
    from lerobot.configs.policies import PreTrainedConfig
    assert PreTrainedConfig.get_choice_class("ilsrd").__name__ == "ILSRDConfig"
    assert PreTrainedConfig.get_choice_class("vanilla_bc").__name__ == "VanillaBCConfig"
""")
ENVS = textwrap.dedent("""
    from lerobot.envs.configs import EnvConfig
    assert EnvConfig.get_choice_class("spacecraft_docking").__name__ == "SpacecraftDockingEnvConfig"
""")
STEPS = textwrap.dedent("""
    from lerobot.processor import ProcessorStepRegistry
    assert ProcessorStepRegistry.get("ilsrd_clip_action").__name__ == "ClipActionProcessorStep"
""")
SETTLED = textwrap.dedent("""
    import sys
    from lerobot_ilsrd import _registration
    assert not _registration._pending and _registration._FINDER not in sys.meta_path
    assert not [m for m in list(sys.modules.values()) if type(getattr(m, "__loader__", None)).__name__ == "_CountingLoader"]
""")


@pytest.mark.parametrize("module", ["lerobot_ilsrd", "lerobot_ilsrd.envs.dynamics", "lerobot_ilsrd.envs.task",
                                    "lerobot_ilsrd.envs.docking_env"])
def test_the_package_and_the_physics_import_without_torch_or_lerobot(module):
    python(f"""
        import sys, {module}
        assert not {{"torch", "lerobot"}} & set(sys.modules), sorted({{"torch", "lerobot"}} & set(sys.modules))
    """)


def test_every_envs_module_but_lerobot_env_imports_without_torch_or_lerobot():
    python("""
        import pkgutil, sys
        import lerobot_ilsrd.envs as envs
        for module in pkgutil.iter_modules(envs.__path__):
            if module.name != "lerobot_env":
                __import__(f"lerobot_ilsrd.envs.{module.name}")
        assert not {"torch", "lerobot"} & set(sys.modules), sorted({"torch", "lerobot"} & set(sys.modules))
    """)


IMPORT_ORDERS = [
    ("import lerobot_ilsrd", POLICIES + ENVS + STEPS),
    ("import lerobot_ilsrd", ENVS + STEPS + POLICIES),
    ("import lerobot_ilsrd", STEPS + POLICIES + ENVS),
    ("import lerobot_ilsrd; import lerobot; from lerobot.configs import PreTrainedConfig", POLICIES + ENVS + STEPS),
    # LeRobot first, in part or whole (its plugin loader imports us after LeRobot)
    ("import lerobot.configs; import lerobot_ilsrd", POLICIES + ENVS + STEPS),
    ("import lerobot.processor; import lerobot_ilsrd", ENVS + POLICIES + STEPS),
    ("from lerobot.configs.policies import PreTrainedConfig; from lerobot.envs.configs import EnvConfig\n"
     "from lerobot.processor import ProcessorStepRegistry; import lerobot_ilsrd", POLICIES + ENVS + STEPS),
    ("import lerobot_policy_ilsrd", POLICIES + ENVS + STEPS),
    # our modules that import LeRobot first: they are half-initialised while LeRobot loads
    ("import lerobot_ilsrd.policies.common", POLICIES + ENVS + STEPS),
    ("import lerobot_ilsrd.envs.lerobot_env", STEPS + POLICIES + ENVS),
    ("import lerobot_ilsrd.policies.ilsrd.processor_ilsrd", ENVS + POLICIES + STEPS),
    ("import lerobot_ilsrd.policies.vanilla_bc.modeling_vanilla_bc", POLICIES + ENVS + STEPS),
    ("import lerobot_ilsrd; from lerobot.policies.factory import get_policy_class, make_policy",
     POLICIES + ENVS + STEPS + "assert get_policy_class('ilsrd').__name__ == 'ILSRDPolicy'\n"),
]


@pytest.fixture(scope="module")
def import_orders():
    """Each order's interpreter, run two at a time (one per core) as soon as the first case asks:
    every one imports LeRobot and torch, which is most of this file's time."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        yield {case: pool.submit(interpret, case[0] + "\n" + case[1] + SETTLED) for case in IMPORT_ORDERS}


@pytest.mark.parametrize("before, after", IMPORT_ORDERS)
def test_lerobot_knows_our_types_whichever_is_imported_first(before, after, import_orders):
    assert_ran(import_orders[before, after].result())


def test_gym_make_after_import_lerobot_ilsrd_needs_neither_lerobot_nor_torch():
    python("""
        import sys
        from importlib.resources import files
        import gymnasium as gym
        import lerobot_ilsrd
        env = gym.make("SpacecraftDocking-v0")
        env.reset(seed=0)
        env.step(env.action_space.sample())
        assert files("lerobot_ilsrd.configs").joinpath("ilsrd_cpu.json").is_file()  # through the counting loader
        assert not {"torch", "lerobot"} & set(sys.modules), sorted({"torch", "lerobot"} & set(sys.modules))
    """)
