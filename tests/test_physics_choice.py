"""noslip_iterations=0 (our default) behaves like the Adroit default of 20 on these tasks."""

import dataclasses

import numpy as np
import pytest
from conftest import random_actions

from ptl_gym.envs.baoding import BaodingEnv
from ptl_gym.envs.cube import CubeEnv
from ptl_gym.hand import DEFAULT_PHYSICS

ADROIT_NOSLIP = dataclasses.replace(DEFAULT_PHYSICS, noslip_iterations=20)


def _episode(env, actions) -> tuple[int, np.ndarray]:
    env.reset(seed=0)
    obs = None
    for t, a in enumerate(actions):
        obs, _, terminated, _, _ = env.step(a)
        if terminated:
            return t, obs
    return len(actions), obs


@pytest.mark.parametrize("make", [BaodingEnv, CubeEnv])
def test_noslip_off_keeps_rest_and_random_behaviour(make):
    # measured (DESIGN.md) with targets written as mapped: without PDDM's rate limit,
    # random actions drop the objects within a few steps, which is what is compared here
    ours = make(command_rate_limit=None)
    adroit = make(physics=ADROIT_NOSLIP, command_rate_limit=None)
    assert ours.model.opt.noslip_iterations == 0 and adroit.model.opt.noslip_iterations == 20
    still = np.zeros((100, 24))
    for env in (ours, adroit):
        start = env.reset(seed=0)[0]
        steps, end = _episode(env, still)
        assert steps == 100  # both hold the rest pose for 10 s
        assert np.abs(end[24:27] - start[24:27]).max() < 0.005
    drops_ours, drops_adroit = [], []
    for seed in range(4):
        actions = random_actions(40, seed=seed)
        drops_ours.append(_episode(ours, actions)[0])
        drops_adroit.append(_episode(adroit, actions)[0])
    # random actions drop the objects within a few steps either way
    assert max(drops_ours) < 40 and max(drops_adroit) < 40
    assert abs(np.mean(drops_ours) - np.mean(drops_adroit)) <= 5
