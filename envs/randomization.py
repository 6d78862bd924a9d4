"""Per-episode randomisation of `SpacecraftDocking-v0`'s true plant and sensor (the env's
``randomize`` kwarg): uniform ranges (low, high) by quantity, or a preset's name (`PRESETS`).

| key | what one episode draws | fixed kwarg it replaces |
|---|---|---|
| ``mass_factor`` | true / nominal mass | ``mass_factor`` |
| ``inertia_factor`` | true / nominal principal moment, one draw per body axis | ``inertia_factor`` |
| ``thrust_gain`` | realised / commanded thrust, one draw per LVLH axis | ``thrust_gain`` |
| ``thrust_misalignment_deg`` | misalignment angle (deg, range within [0, 180]) about an axis uniform on the sphere | ``thrust_misalignment_deg``, ``thrust_misalignment_axis`` |
| ``noise_scale`` | s ≥ 0: sensor noise std s · `task.SENSOR_NOISE_STD` (1 cm, 1 mm/s, 5e-4, 5e-4 rad/s at 1) | ``obs_noise_std`` |

Keys left out keep their fixed kwarg's value; a randomised quantity's fixed kwarg must be left
at its default (refused otherwise: no value is silently dropped). The draw comes from the env's
``np_random`` right after the start state (so a seed gives the same start with randomisation on
or off, and the same plant every time), always 12 variates in the order of the table (so
changing one range leaves the other quantities' draws as they were).
"""

from __future__ import annotations

import numpy as np

from . import checks
from . import dynamics as dyn
from .task import SENSOR_NOISE_STD

# key: keyword arguments of `checks.interval` for its range
RANGES = {
    "mass_factor": {"minimum": 0.0, "strict": True},
    "inertia_factor": {"minimum": 0.0, "strict": True},
    "thrust_gain": {"minimum": 0.0, "strict": True},
    "thrust_misalignment_deg": {"minimum": 0.0, "maximum": 180.0},
    "noise_scale": {"minimum": 0.0},
}
# "mild": a well-characterised deputy (±10 % mass and inertia, up to 10 % thrust lost, 2° of
# misalignment, up to the nominal sensor noise); "wide": a poorly known one (±20 %, up to 30 %
# lost, 10°, up to 3× the noise), inside the range of the benchmark's sweeps (`benchmark.sweep`);
# "authority": a deputy whose thrust authority is in doubt (mass and inertia halved to doubled,
# 40-130 % of the thrust, up to 60° of misalignment, up to 3× the noise), out to the widened
# sweep's far levels (the DAgger ranges of `make demo-authority`).
PRESETS = {
    "mild": {"mass_factor": (0.9, 1.1), "inertia_factor": (0.9, 1.1), "thrust_gain": (0.9, 1.0),
             "thrust_misalignment_deg": (0.0, 2.0), "noise_scale": (0.0, 1.0)},
    "wide": {"mass_factor": (0.8, 1.2), "inertia_factor": (0.8, 1.2), "thrust_gain": (0.7, 1.0),
             "thrust_misalignment_deg": (0.0, 10.0), "noise_scale": (0.0, 3.0)},
    "authority": {"mass_factor": (0.5, 2.0), "inertia_factor": (0.5, 2.0), "thrust_gain": (0.4, 1.3),
                  "thrust_misalignment_deg": (0.0, 60.0), "noise_scale": (0.0, 3.0)},
}


def ranges(randomize) -> dict[str, tuple[float, float]]:
    """The validated ranges of a ``randomize`` value: a dict {key: (low, high)}, a preset's name,
    or None / {} (no randomisation: an empty dict). ValueError naming the bad key or range."""
    if randomize is None:
        return {}
    if isinstance(randomize, str):
        return dict(PRESETS[checks.choice("randomize (a preset name)", randomize, PRESETS)])
    if not isinstance(randomize, dict):
        raise ValueError(f"randomize must be a dict of ranges or a preset name {tuple(PRESETS)}, got {randomize!r}")
    return {checks.choice("randomize key", key, RANGES): checks.interval(f"randomize[{key!r}]", value, **RANGES[key])
            for key, value in randomize.items()}


def check_fixed(spans: dict, fixed: dyn.Mismatch, obs_noise_std: np.ndarray) -> None:
    """ValueError if a randomised quantity's fixed kwarg is not at its default."""
    default = dyn.Mismatch()
    set_ = {"mass_factor": fixed.mass_factor != default.mass_factor,
            "inertia_factor": fixed.inertia_factor != default.inertia_factor,
            "thrust_gain": fixed.thrust_gain != default.thrust_gain,
            "thrust_misalignment_deg": fixed.thrust_misalignment_deg != 0
            or fixed.thrust_misalignment_axis != default.thrust_misalignment_axis,
            "noise_scale": bool(np.any(obs_noise_std != 0))}
    for key in spans:
        if set_[key]:
            kwarg = {"noise_scale": "obs_noise_std", "thrust_misalignment_deg": "thrust_misalignment_deg/_axis"}.get(key, key)
            raise ValueError(f"randomize[{key!r}] draws what {kwarg} fixes, and {kwarg} is set too: pass one of them")


def draw(rng: np.random.Generator, spans: dict, fixed: dyn.Mismatch,
         obs_noise_std: np.ndarray) -> tuple[dyn.Mismatch, np.ndarray]:
    """One episode's (mismatch, sensor noise std (13)): the randomised quantities drawn from `rng`
    (12 variates whatever `spans` holds), the others `fixed` / `obs_noise_std`."""
    u = rng.random(9)
    axis = rng.standard_normal(3)

    def uniform(key, i, size=None):
        lo, hi = spans[key]
        return lo + (hi - lo) * (u[i] if size is None else u[i:i + size])

    out = fixed.as_dict()
    for key, i, size in (("mass_factor", 0, None), ("inertia_factor", 1, 3), ("thrust_gain", 4, 3),
                         ("thrust_misalignment_deg", 7, None)):
        if key in spans:
            out[key] = uniform(key, i, size)
    if "thrust_misalignment_deg" in spans:
        out["thrust_misalignment_axis"] = axis / np.linalg.norm(axis)
    if "noise_scale" in spans:
        obs_noise_std = uniform("noise_scale", 8) * np.asarray(SENSOR_NOISE_STD)
    return dyn.Mismatch(**out), obs_noise_std


def largest_noise(spans: dict, obs_noise_std: np.ndarray) -> np.ndarray:
    """The largest sensor noise std (13) an episode can have: what the safety filter's margins assume."""
    return spans["noise_scale"][1] * np.asarray(SENSOR_NOISE_STD) if "noise_scale" in spans else obs_noise_std
