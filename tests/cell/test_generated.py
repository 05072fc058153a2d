"""Property test: any valid generated floor completes on the in-process tier with every invariant.

33 generated scenarios (fabcore/generate.py): 30 fixed cases spanning 2-8 robots, 3-8 machines and 1-6 orders
of up to 2 parts each (slow tier: each takes one to several minutes of wall time), and three small ones with
one part per order in the fast tier — two fixed and one drawn at random per session. The random one's
generator seed is in its test id (``random-s<SEED>-...``, shown by ``pytest -v`` and in every failure);
rerun it with ``MICROFAB_GEN_SEED=<SEED>``.

Each must complete with ``assert_cell_ok`` (tests/cell/conftest.py): not timed out, no agent died, every
order done and the run's invariants (deploy/invariants.py), no robot-robot contact, minimum separation ≥ δ.
Known failures of the robots on these floors are marked ``xfail(strict=True)`` with what was seen, so that a
fix shows up as an unexpected pass.
"""

from __future__ import annotations

import os
import random

import pytest

from fabcore.generate import GenerateParams, generate_scenario
from tests.cell.conftest import assert_cell_ok, run_cell

ROBOTS = (2, 3, 4, 5, 6, 7, 8)


def fixed_case(i: int) -> GenerateParams:
    """Case i of 30: robots cycle through 2..8, machines through 3..8, orders through 1..6; seed 100 + i."""
    return GenerateParams(robots=ROBOTS[i % 7], machines=3 + (i * 5) % 6, orders=1 + i % 6, seed=100 + i)


def _id(p: GenerateParams) -> str:
    return f"r{p.robots}-m{p.machines}-o{p.orders}-s{p.seed}-q{p.max_quantity}"


# Seen on the in-process tier (2-core machine, shared), reason per case index.
KNOWN_FAILURES: dict[int, str] = {}

# CI runs the first CI_CASES of the 30 (its time budget: each case takes minutes on 2 cores); all 30 run with
# MICROFAB_PROPERTY_ALL=1 (the soak: about an hour).
CI_CASES = 10
ALL_CASES = os.environ.get("MICROFAB_PROPERTY_ALL") == "1"
SLOW_CASES = [
    pytest.param(fixed_case(i), id=f"case{i}-{_id(fixed_case(i))}",
                 marks=[pytest.mark.slow, *([pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[i])]
                                            if i in KNOWN_FAILURES else []),
                        *([] if ALL_CASES or i < CI_CASES else
                          [pytest.mark.skip(reason="soak case: set MICROFAB_PROPERTY_ALL=1 to run all 30")])])
    for i in range(30)
]

_env_seed = os.environ.get("MICROFAB_GEN_SEED")
RANDOM_SEED = int(_env_seed) if _env_seed else random.SystemRandom().randrange(1_000_000)
_rng = random.Random(RANDOM_SEED)
RANDOM_CASE = GenerateParams(robots=_rng.randint(2, 3), machines=_rng.randint(3, 4), orders=_rng.randint(1, 2),
                             seed=RANDOM_SEED, max_quantity=1)

FAST_CASES = [
    pytest.param(GenerateParams(robots=2, machines=3, orders=1, seed=1, max_quantity=1), id="fast-r2-m3-o1-s1-q1"),
    pytest.param(GenerateParams(robots=3, machines=4, orders=2, seed=2, max_quantity=1), id="fast-r3-m4-o2-s2-q1"),
    pytest.param(RANDOM_CASE, id=f"random-s{RANDOM_SEED}-{_id(RANDOM_CASE)}"),
]


def _check(params: GenerateParams, *, timeout_s: float) -> None:
    scenario = generate_scenario(params)
    res = run_cell(scenario, timeout_s=timeout_s)
    assert_cell_ok(res)


@pytest.mark.timeout(700)  # run_cell's own bound is 600 s
@pytest.mark.parametrize("params", FAST_CASES)
def test_small_generated_floor_completes(params: GenerateParams) -> None:
    _check(params, timeout_s=600.0)


@pytest.mark.timeout(1900)  # run_cell's own bound is 1800 s (8 robots, 6 orders on a shared 2-core machine)
@pytest.mark.parametrize("params", SLOW_CASES)
def test_generated_floor_completes(params: GenerateParams) -> None:
    _check(params, timeout_s=1800.0)


def test_the_cases_span_the_sizes() -> None:
    ps = [fixed_case(i) for i in range(30)]
    assert {p.robots for p in ps} == set(range(2, 9))
    assert {p.machines for p in ps} == set(range(3, 9))
    assert {p.orders for p in ps} == set(range(1, 7))
    assert len({_id(p) for p in ps}) == 30
