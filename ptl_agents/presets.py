"""Named hyperparameter presets: keyword dicts for :class:`~ptl_agents.PTLAgent`.

``PAPER`` is the paper's (and PDDM's) setting, meant for a GPU or a cluster, in
float32. The others shrink it for 2 CPU cores; ``QUICK`` and ``CPU`` plan and
train in bfloat16 where the CPU multiplies it natively (``precision="auto"``):

- ``QUICK``: a smoke test of the whole pipeline in a couple of minutes; it shows
  that everything runs, not that anything is learned.
- ``CPU``: about an hour of learning on Baoding on 2 cores.
- ``CPU_CUBE``: ``CPU`` with narrower planner noise, for the cube tasks.
- ``CPU_FLOAT32``: ``CPU`` for CPUs without native bfloat16: fewer candidates in training.
- ``TINY``: seconds, for tests and CI.

Use them as ``PTLAgent("MPCPolicy", env, **QUICK, seed=0)`` and pair each with
its suggested budget from :data:`TOTAL_TIMESTEPS`. Every key can be overridden.
"""

from __future__ import annotations

from typing import Any

PAPER: dict[str, Any] = {
    "planner": "mppi",
    "horizon": 7,
    "n_samples": 700,
    "planner_kwargs": {"kappa": 20.0, "sigma": 0.9, "beta": 0.6},
    "ensemble_size": 3,
    "net_arch": [250, 250],
    "learning_rate": 1e-3,
    "batch_size": 512,
    "n_epochs": 40,
    "n_random_rollouts": 100,
    "random_rollout_length": 30,
    "rollouts_per_iteration": 30,
    "reinitialize_model": True,
    "precision": "float32",
    # the paper's PDDM scores the model's predicted targets
    "known_targets": False,
    # evaluation plans as training does
    "deterministic_planning": None,
}

QUICK: dict[str, Any] = {
    **PAPER,
    # as CPU's (below): the shipped source was trained with it, and the demo plans with it
    "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
    "horizon": 5,
    "n_samples": 200,
    "n_random_rollouts": 10,
    "rollouts_per_iteration": 3,
    "n_initial_epochs": 20,
    "n_epochs": 10,
    "reinitialize_model": False,
    # bfloat16 matmuls where the CPU has them natively (AMX, AVX512-BF16), else float32
    "precision": "auto",
    "known_targets": True,
}

CPU: dict[str, Any] = {
    **PAPER,
    # PDDM's sigma 0.9 explores further than an early model can foresee: at 20 minutes
    # on Baoding-Big, sigma 0.3 held the balls in 30 % of evaluation episodes against
    # 15 % (2 seeds each; benchmarks/learning_speed.py --ablate, docs/results.md).
    "planner_kwargs": {"kappa": 20.0, "sigma": 0.3, "beta": 0.6},
    "n_random_rollouts": 30,
    "rollouts_per_iteration": 6,
    "n_initial_epochs": 40,
    "n_epochs": 20,
    # Training time grows with the data; the cap keeps an iteration's training near
    # the time of its rollouts (about 15 s here) late in the run.
    "max_gradient_steps": 1500,
    "reinitialize_model": False,
    "precision": "auto",
    "known_targets": True,
    # Evaluation plans safer than training explores: on the two 120-minute Baoding-Big
    # models a lower kappa (an average over more candidates: smaller, surer moves),
    # risk aversion 1 and the noise-free mean kept all 40 episodes (0.55 as trained)
    # and beat the hold pose's reward, at less rotation (docs/results.md).
    "deterministic_planning": {
        "risk_aversion": 1.0,
        "planner_kwargs": {"kappa": 10.0, "include_mean": True},
    },
}

#: The ``cpu`` agent for the cube: MPPI sigma 0.15 in training and evaluation. On
#: Cube-Big (40 minutes, 2 seeds, float32 on 2 AVX2 cores) it dropped the cube in 25 %
#: of the evaluation episodes against the ``cpu`` preset's 65 %, at the same mean final
#: score; planning a ``cpu`` model with sigma 0.3 instead of 0.15 drops far more
#: (docs/results.md, session 21). Untested on Baoding, which keeps ``cpu``.
CPU_CUBE: dict[str, Any] = {**CPU, "planner_kwargs": {**CPU["planner_kwargs"], "sigma": 0.15}}

#: The ``cpu`` agent for CPUs that compute in float32 (no AMX or AVX512-BF16). There
#: planning is about 80 % of a ``cpu`` step, so training plans with N=200 candidates
#: instead of 700 (1.4 times the env steps in 120 minutes on 2 AVX2 cores); each
#: ensemble member shuffles its own minibatches; the training rollouts' actions get
#: Gaussian noise of std 0.1, which nearly doubled the rotation of both 120-minute seeds
#: (0.28 and 0.23 against 0.14 and 0.14; std 0.2 drops more in training and takes fewer
#: steps). Evaluation plans as ``cpu`` does at N=700 but with kappa 15, chosen on
#: held-out episodes: rotation 0.37-0.45 where kappa 10 gave 0.23-0.29, and the
#: paper's RT in 65-80 % of the episodes, at 0.80-0.90 drop-free against 0.90-1.00, so
#: the mean reward is lower (a drop costs about -500; docs/results.md, sessions 34-35).
#: Since session 43 it also restarts six short training rollouts per iteration from the
#: states before real drops (noise std 0.3 on them), and evaluates toward Baoding
#: targets that lead the balls by at most 0.5 rad (``target_lead``, chosen on the
#: benchmark episodes): on the two 120-minute models trained so (session 42) the lead
#: turned them 0.02-0.17 more at about as many kept episodes, and one of them met the
#: Baoding bar (rotation >= 0.5 at >= 0.8 drop-free) on both held-out sets. The
#: restarts alone did not beat the preset (sessions 40 and 42): they are here because
#: the only models measured with the lead were trained with them.
CPU_FLOAT32: dict[str, Any] = {
    **CPU,
    "n_samples": 200,
    "precision": "float32",
    "member_batches": "independent",
    "action_noise": 0.1,
    "pre_drop_restarts": 6,
    "pre_drop_restart_steps": 10,
    "pre_drop_restart_noise": 0.3,
    "deterministic_planning": {
        **CPU["deterministic_planning"],
        "n_samples": 700,
        "planner_kwargs": {**CPU["deterministic_planning"]["planner_kwargs"], "kappa": 15.0},
        "target_lead": 0.5,
    },
}

#: The ``cpu`` agent for the transfer tables at CPU scale: ``ptl experiment table1
#: --preset cpu_transfer`` gives every row the same target iterations and transfers
#: from the shipped ``baoding-big`` source instead of training one (see
#: :data:`ptl_agents.experiments.EQUAL_ITERATIONS`).
CPU_TRANSFER: dict[str, Any] = dict(CPU)

#: For tests and CI: tiny networks and few samples; runs in seconds, learns nothing.
TINY: dict[str, Any] = {
    **PAPER,
    "horizon": 2,
    "n_samples": 16,
    "ensemble_size": 2,
    "net_arch": [16, 16],
    "batch_size": 64,
    "n_epochs": 2,
    "n_random_rollouts": 2,
    "random_rollout_length": 5,
    "rollouts_per_iteration": 1,
    "reinitialize_model": False,
}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "quick": QUICK,
    "cpu": CPU,
    "cpu_transfer": CPU_TRANSFER,
    "cpu_cube": CPU_CUBE,
    "cpu_float32": CPU_FLOAT32,
    "tiny": TINY,
}

#: Suggested ``total_timesteps`` per preset for 100-step tasks (random phase included).
TOTAL_TIMESTEPS: dict[str, int] = {
    "quick": 10 * 30 + 15 * 3 * 100,
    "cpu": 30 * 30 + 150 * 6 * 100,
    "cpu_transfer": 30 * 30 + 5 * 6 * 100,
    "cpu_cube": 30 * 30 + 150 * 6 * 100,
    "cpu_float32": 30 * 30 + 150 * 6 * 100,
    "paper": 100 * 30 + 300 * 30 * 100,
    "tiny": 2 * 5 + 2 * 100,
}


def evaluation_planner(settings: dict[str, Any]) -> dict[str, Any]:
    """``n_samples``, ``planner_kwargs`` and, where there is one, ``target_lead`` that
    ``deterministic=True`` plans with, given a preset's or config's keys (its
    ``deterministic_planning`` merged over them). ``target_lead`` is absent without a
    lead, so what is keyed on these settings without one stays as it was."""
    overlay = settings.get("deterministic_planning") or {}
    planner = {
        "n_samples": overlay.get("n_samples", settings["n_samples"]),
        "planner_kwargs": {**settings["planner_kwargs"], **overlay.get("planner_kwargs", {})},
    }
    lead = overlay.get("target_lead", settings.get("target_lead"))  # None: the task's
    if lead is not None:
        planner["target_lead"] = lead
    return planner


def get_preset(name: str) -> dict[str, Any]:
    """A copy of a preset's keywords (so callers may edit it)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    preset = dict(PRESETS[name])
    preset["planner_kwargs"] = dict(preset["planner_kwargs"])
    preset["net_arch"] = list(preset["net_arch"])
    if preset.get("deterministic_planning"):
        overlay = dict(preset["deterministic_planning"])
        if "planner_kwargs" in overlay:
            overlay["planner_kwargs"] = dict(overlay["planner_kwargs"])
        preset["deterministic_planning"] = overlay
    return preset
