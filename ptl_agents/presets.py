"""Named presets: grouped keyword dicts for :class:`~ptl_agents.PTLAgent`.

Each preset is a dict of the agent's keywords: the top-level ones (``learning_rate``,
``batch_size``, ``precision``, ...) and one dict per settings group (``model``,
``fitting``, ``planner``, ``evaluation_planner``, ``collection``; see
:mod:`ptl_agents.settings`), holding the fields the preset sets; the others take
their defaults. ``evaluation_planner`` overlays ``planner``.

``PAPER`` is the paper's (and PDDM's) setting, meant for a GPU or a cluster, in
float32. The others shrink it for 2 CPU cores; ``QUICK`` and ``CPU`` plan and
train in bfloat16 where the CPU multiplies it natively (``precision="auto"``):

- ``QUICK``: a smoke test of the whole pipeline in a couple of minutes; it shows
  that everything runs, not that anything is learned.
- ``CPU``: about an hour of learning on Baoding on 2 cores.
- ``CPU_FLOAT32``: ``CPU`` in float32 with the levers that made the Baoding source competent.
- ``CPU_CUBE``: ``CPU_FLOAT32`` with narrower planner noise, for the cube tasks.
- ``TINY``: seconds, for tests and CI.

Use them as ``PTLAgent("MPCPolicy", env, **get_preset("quick"), seed=0)`` (a copy,
which :func:`with_settings` updates group by group) and pair each with its suggested
budget from :data:`TOTAL_TIMESTEPS`. This module imports nothing heavy: the ``ptl``
command reads it at start.
"""

from __future__ import annotations

import copy
from typing import Any

PAPER: dict[str, Any] = {
    "learning_rate": 1e-3,
    "batch_size": 512,
    "precision": "float32",
    "model": {"ensemble_size": 3, "net_arch": [250, 250]},
    "fitting": {"n_epochs": 40, "reinitialize_model": True},
    "planner": {
        "kind": "mppi",
        "horizon": 7,
        "n_samples": 700,
        "kwargs": {"kappa": 20.0, "sigma": 0.9, "beta": 0.6},
        # the paper's PDDM scores the model's predicted targets
        "known_targets": False,
    },
    # evaluation plans as training does
    "evaluation_planner": None,
    "collection": {
        "n_random_rollouts": 100,
        "random_rollout_length": 30,
        "rollouts_per_iteration": 30,
    },  # fmt: skip
}


def with_settings(preset: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """A copy of ``preset`` with ``changes``: a group's dict updates that group's fields
    (its ``kwargs`` key by key), anything else replaces the key."""
    merged = copy.deepcopy(preset)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            group = merged[key]
            for name, item in value.items():
                if name in ("kwargs", "exploration_kwargs") and isinstance(item, dict):
                    group[name] = {**group.get(name, {}), **item}
                else:
                    group[name] = item
        else:
            merged[key] = copy.deepcopy(value)
    return merged


QUICK: dict[str, Any] = with_settings(
    PAPER,
    # bfloat16 matmuls where the CPU has them natively (AMX, AVX512-BF16), else float32
    precision="auto",
    fitting={"n_initial_epochs": 20, "n_epochs": 10, "reinitialize_model": False},
    # the kwargs as CPU's (below): the shipped source was trained with them, and the
    # demo plans with them
    planner={"horizon": 5, "n_samples": 200, "kwargs": {"sigma": 0.3}, "known_targets": True},
    collection={"n_random_rollouts": 10, "rollouts_per_iteration": 3},
)

CPU: dict[str, Any] = with_settings(
    PAPER,
    precision="auto",
    # Training time grows with the data; the cap keeps an iteration's training near
    # the time of its rollouts (about 15 s here) late in the run.
    fitting={
        "n_initial_epochs": 40,
        "n_epochs": 20,
        "max_gradient_steps": 1500,
        "reinitialize_model": False,
    },  # fmt: skip
    # PDDM's sigma 0.9 explores further than an early model can foresee: at 20 minutes
    # on Baoding-Big, sigma 0.3 held the balls in 30 % of evaluation episodes against
    # 15 % (2 seeds each; benchmarks/learning_speed.py --ablate, docs/results.md).
    planner={"kwargs": {"sigma": 0.3}, "known_targets": True},
    # Evaluation plans safer than training explores: on the two 120-minute Baoding-Big
    # models a lower kappa (an average over more candidates: smaller, surer moves),
    # risk aversion 1 and the noise-free mean kept all 40 episodes (0.55 as trained)
    # and beat the hold pose's reward, at less rotation (docs/results.md).
    evaluation_planner={"risk_aversion": 1.0, "kwargs": {"kappa": 10.0, "include_mean": True}},
    collection={"n_random_rollouts": 30, "rollouts_per_iteration": 6},
)


#: The ``cpu`` agent for CPUs that compute in float32 (no AMX or AVX512-BF16). There
#: planning is about 80 % of a ``cpu`` step, so training plans with N=200 candidates
#: instead of 700 (1.4 times the env steps in 120 minutes on 2 AVX2 cores); each
#: ensemble member shuffles its own minibatches; the training rollouts' actions get
#: Gaussian noise of std 0.1, which nearly doubled the rotation of both 120-minute seeds
#: (0.28 and 0.23 against 0.14 and 0.14; std 0.2 drops more in training and takes fewer
#: steps). Evaluation plans as ``cpu`` does at N=700 but with kappa 15, chosen on
#: held-out episodes: rotation 0.37-0.45 where kappa 10 gave 0.23-0.29, and the
#: paper's RT in 65-80 % of the episodes, at 0.80-0.90 drop-free against 0.90-1.00, so
#: the mean reward is lower (a drop costs about -500; docs/results.md, "Exploration
#: noise on the executed actions" and "The noise's size, and the evaluation kappa
#: chosen on held-out episodes"; benchmarks/results/2026-12-20_action_noise_size).
#: Since 2026-12-22 it also restarts six short training rollouts per iteration from the
#: states before real drops (noise std 0.3 on them), and evaluates toward Baoding
#: targets that lead the balls by at most 0.5 rad (``target_lead``, chosen on the
#: benchmark episodes): on the two 120-minute models trained so the lead turned them
#: 0.02-0.17 more at about as many kept episodes, and one of them met the Baoding bar
#: (rotation >= 0.5 at >= 0.8 drop-free) on both held-out sets
#: (benchmarks/results/2026-12-22_target_lead). The restarts alone did not beat the
#: preset (benchmarks/results/2026-12-22_pre_drop_restarts and
#: 2026-12-22_restart_noise): they are here because the only models measured with the
#: lead were trained with them.
CPU_FLOAT32: dict[str, Any] = with_settings(
    CPU,
    precision="float32",
    fitting={"member_batches": "independent"},
    planner={"n_samples": 200},
    evaluation_planner={"n_samples": 700, "kwargs": {"kappa": 15.0}, "target_lead": 0.5},
    collection={
        "action_noise": 0.1,
        "pre_drop_restarts": 6,
        "pre_drop_restart_steps": 10,
        "pre_drop_restart_noise": 0.3,
    },  # fmt: skip
)

#: The ``cpu_float32`` recipe for the cube, with the cube's own planner noise: MPPI
#: sigma 0.15 in training and evaluation. On Cube-Big (40 minutes, 2 seeds, float32 on
#: 2 AVX2 cores) sigma 0.15 dropped the cube in 25 % of the evaluation episodes against
#: sigma 0.3's 65 %, at the same mean final score (docs/experiments/cube.md;
#: benchmarks/results/2026-12-18_cube_big_sigma015_40min). Since 2026-12-24 it carries
#: over what made the Baoding-Big source competent (``cpu_float32``: float32, N=200 in
#: training, independent member batches, action noise 0.1, pre-drop restarts,
#: evaluation at N=700); the targets' lead is Baoding's and is off. Evaluation keeps
#: ``cpu``'s kappa 10, chosen on the cube (docs/experiments/cube.md).
CPU_CUBE: dict[str, Any] = with_settings(
    CPU_FLOAT32,
    planner={"kwargs": {"sigma": 0.15}},
    evaluation_planner={"kwargs": {"kappa": 10.0}, "target_lead": None},
)

#: The ``cpu`` agent for the transfer tables at CPU scale: ``ptl experiment table1
#: --preset cpu_transfer`` gives every row the same target iterations and transfers
#: from the shipped ``baoding-big`` source instead of training one (see
#: :data:`ptl_agents.tables.EQUAL_ITERATIONS`).
CPU_TRANSFER: dict[str, Any] = copy.deepcopy(CPU)

#: The ``cpu_float32`` agent for the transfer tables to competence: ``ptl experiment
#: table1 --preset cpu_competence`` trains every row for 120 wall minutes from the
#: shipped ``baoding-big`` (trained with ``cpu_float32``), keeps a snapshot every 10
#: minutes and scores the snapshots afterwards on 20 held-out episodes (see
#: :data:`ptl_agents.tables.WALL_CLOCK_PROTOCOL`).
CPU_COMPETENCE: dict[str, Any] = copy.deepcopy(CPU_FLOAT32)

#: The ``cpu_cube`` agent under the same wall-clock protocol, for the cube's table:
#: ``ptl experiment table3 --preset cpu_cube_competence`` transfers from the shipped
#: ``cube-big`` (trained with ``cpu_cube``) to Cube-Small.
CPU_CUBE_COMPETENCE: dict[str, Any] = copy.deepcopy(CPU_CUBE)

#: For tests and CI: tiny networks and few samples; runs in seconds, learns nothing.
TINY: dict[str, Any] = with_settings(
    PAPER,
    batch_size=64,
    model={"ensemble_size": 2, "net_arch": [16, 16]},
    fitting={"n_epochs": 2, "reinitialize_model": False},
    planner={"horizon": 2, "n_samples": 16},
    collection={"n_random_rollouts": 2, "random_rollout_length": 5, "rollouts_per_iteration": 1},
)

PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "quick": QUICK,
    "cpu": CPU,
    "cpu_transfer": CPU_TRANSFER,
    "cpu_competence": CPU_COMPETENCE,
    "cpu_cube_competence": CPU_CUBE_COMPETENCE,
    "cpu_cube": CPU_CUBE,
    "cpu_float32": CPU_FLOAT32,
    "tiny": TINY,
}

#: Suggested ``total_timesteps`` per preset for 100-step tasks (random phase included).
TOTAL_TIMESTEPS: dict[str, int] = {
    "quick": 10 * 30 + 15 * 3 * 100,
    "cpu": 30 * 30 + 150 * 6 * 100,
    "cpu_transfer": 30 * 30 + 5 * 6 * 100,
    # an upper bound: the protocol's wall-clock minutes end the run
    "cpu_competence": 10**8,
    "cpu_cube_competence": 10**8,
    "cpu_cube": 30 * 30 + 150 * 6 * 100,
    "cpu_float32": 30 * 30 + 150 * 6 * 100,
    "paper": 100 * 30 + 300 * 30 * 100,
    "tiny": 2 * 5 + 2 * 100,
}


def evaluation_planner(settings: dict[str, Any]) -> dict[str, Any]:
    """``n_samples``, ``planner_kwargs`` and, where there is one, ``target_lead`` that
    ``deterministic=True`` plans with, given a preset's or config's keys (its
    ``evaluation_planner`` overlaid on its ``planner``), as
    :class:`~ptl_agents.GroundTruthPolicy` takes them. ``target_lead`` is absent
    without a lead, so what is keyed on these settings without one stays as it was."""
    planner = settings.get("planner") or {}
    overlay = settings.get("evaluation_planner") or {}
    found = {
        "n_samples": overlay.get("n_samples", planner.get("n_samples", 700)),
        "planner_kwargs": {**planner.get("kwargs", {}), **overlay.get("kwargs", {})},
    }
    lead = overlay.get("target_lead", planner.get("target_lead"))  # None: the task's
    if lead is not None:
        found["target_lead"] = lead
    return found


def get_preset(name: str) -> dict[str, Any]:
    """A copy of a preset's keywords (so callers may edit it)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[name])
