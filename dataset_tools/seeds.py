"""The env seed ranges of every role, disjoint by construction (checked at import).

A seed picks an episode's start state (and its noise streams), so a number reported on test
seeds means something only if no recording, DAgger rollout or choice (validation) ever used
them. Every command that takes a first seed checks that all of its seeds lie in its role's
range (`check`).

| role | range | used by |
|---|---|---|
| record | 0 – 19,999 | demonstrations from the paper's start distribution (`ilsrd-record --seed`) |
| paper_starts | 20,000 – 20,999 | the paper protocol's fixed start states |
| validation | 100,000 – 199,999 | every choice: presets, levers, DAgger's per-round scores |
| test | 300,000 – 399,999 | reported numbers only (the benchmark's `heldout` default) |
| dagger | 500,000 – 599,999 | DAgger's policy rollouts |
| coverage | 1,000,000 – 1,999,999 | coverage episodes' start states |
| paper_runs | 2,000,000 – 2,999,999 | the paper protocol's runs (noise streams) |
"""

from __future__ import annotations

from itertools import combinations

SEED_RANGES: dict[str, range] = {
    "record": range(0, 20_000),
    "paper_starts": range(20_000, 21_000),
    "validation": range(100_000, 200_000),
    "test": range(300_000, 400_000),
    "dagger": range(500_000, 600_000),
    "coverage": range(1_000_000, 2_000_000),
    "paper_runs": range(2_000_000, 3_000_000),
}


def _assert_disjoint(ranges: dict[str, range]) -> None:
    for (a, ra), (b, rb) in combinations(ranges.items(), 2):
        if ra.start < rb.stop and rb.start < ra.stop:
            raise AssertionError(f"seed ranges {a} {ra} and {b} {rb} overlap")


_assert_disjoint(SEED_RANGES)


def first(role: str) -> int:
    return SEED_RANGES[role].start


def check(role: str, seed: int, count: int, what: str = "--seed") -> None:
    """ValueError unless seeds seed … seed+count−1 all lie in `role`'s range."""
    r = SEED_RANGES[role]
    if count > 0 and not (seed in r and seed + count - 1 in r):
        raise ValueError(f"{what} {seed} with {count} episode(s) leaves the {role} seed range "
                         f"[{r.start}, {r.stop - 1}] (seed ranges are disjoint by role: see lerobot_ilsrd.dataset_tools.seeds)")


def role_of(seed: int) -> str | None:
    """The role whose range holds `seed`, or None."""
    return next((role for role, r in SEED_RANGES.items() if seed in r), None)
