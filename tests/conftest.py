import importlib.util
import os
import pathlib
import sys
import types

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import ptl_gym  # noqa: E402,F401

ALL_IDS = list(ptl_gym.ENV_IDS)
SIZED_IDS = list(ptl_gym.SIZED_ENV_IDS)


BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> types.ModuleType:
    """A script of benchmarks/ as a module (benchmarks/ is no package), registered in
    ``sys.modules`` under its name, where its dataclasses look their module up."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def tiny_source(folder: pathlib.Path) -> pathlib.Path:
    """A run folder (``folder/source_run``) of a tiny Baoding-Big agent and its buffer,
    to transfer from."""
    from ptl_agents import PTLAgent
    from ptl_agents.presets import TINY

    source = folder / "source_run"
    agent = PTLAgent("MPCPolicy", "PTL-Baoding-Big-v0", seed=0, device="cpu", **TINY)
    agent.learn(total_timesteps=30)
    agent.save(source / "agent.zip")
    agent.save_replay_buffer(source / "replay_buffer.npz")
    return source


def random_actions(n: int, seed: int = 0, scale: float = 1.0) -> np.ndarray:
    """A fixed sequence of uniform actions in [-scale, scale]."""
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 24)).astype(np.float32)


def rollout(env: gym.Env, actions: np.ndarray, seed: int = 0):
    """Observations, actions, rewards, terminations and infos of one rollout."""
    obs, _ = env.reset(seed=seed)
    obs_list, rewards, terms, infos = [obs], [], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        obs_list.append(obs)
        rewards.append(r)
        terms.append(term)
        infos.append(info)
        if term or trunc:
            break
    return np.array(obs_list), actions[: len(rewards)], np.array(rewards), np.array(terms), infos


@pytest.fixture(params=SIZED_IDS)
def env_id(request) -> str:
    return request.param
