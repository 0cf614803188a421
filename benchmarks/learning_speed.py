"""How fast does an agent learn? Evaluation curves against wall-clock training minutes.

For one env and a preset, ``--seeds`` runs train side by side (one process and one
torch thread each, at most one per usable core) for ``--minutes`` of training. Every
``--eval-every`` minutes of training each run is evaluated on ``--episodes`` distinct
deterministic episodes of a fresh env with reset noise; the evaluation's own time does
not count against the budget (``learn()`` stops at each point and continues after it,
and only time inside ``learn()`` counts). The hold pose, and optionally the simulator
as the model (ground truth), are evaluated on the same episodes as references.

Where the preset evaluates with other planner settings than it trains with (the
``cpu`` preset's ``evaluation_planner``), ``--as-trained`` also evaluates every
point with the training settings, as the row ``<row> as trained``: both ends of the
drop/rotation trade-off from the same models.

``--ablate`` repeats this for rows of :data:`ABLATIONS` (each the preset plus a few
keywords; ``--rows a,b`` selects some), one row at a time, same budget and seeds.

Outputs in ``--output`` (default ``runs/learning_speed/<env>``): ``points.csv`` (every
evaluation point), ``results.md``/``results.json`` (the final point per row, mean ±
std over seeds, beside the references), ``curves.png`` (the metrics against minutes
and env steps), ``reference.json`` (the cached reference rows) and one folder per run,
``<row>/seed<N>/``, with ``points.json``, ``config.yaml`` and the checkpoint
(``agent.zip``, ``replay_buffer.npz``). Rerun with the same arguments to continue a
killed run: finished points are reused and unfinished runs resume from their last
checkpoint (a larger ``--minutes`` extends finished runs). ``--first-seed F`` runs seeds
F..F+N-1, so a later seed of one row can train beside another row's in a second process
(rows within one process run one after the other); the report covers every seed in
the folder, including one kept as its ``points.json`` alone (``benchmarks/results/``
keeps them): that one reports but cannot train on.

``--steps N [--eval-every-steps M]`` budgets each run in env steps instead of minutes:
a wall-clock budget buys several times fewer steps on a CPU without AMX (float32) than
with it, so runs measured on different machines compare at equal steps, not at equal
minutes. Every point records the machine it was measured on (``results.md`` names it,
with the CPU's family and model where ``/proc/cpuinfo`` has them). Every point also
counts the training rollouts that ended since the point before (``train_rollouts``,
with their ``train_drop_free_fraction``, ``train_rotation_progress`` and
``train_length_mean``; random and MPC rollouts, not the restarted ones): when the
evaluation stalls, whether the rollouts it learns from still improve.

    python benchmarks/learning_speed.py [--env PTL-Baoding-Big-v0] [--preset cpu]
        [--minutes 30 [--eval-every 10] | --steps N [--eval-every-steps M]]
        [--episodes 10] [--seeds 2] [--first-seed 0] [--reset-noise 0.02]
        [--ground-truth-episodes 0] [--set KEY=VALUE ...] [--as-trained]
        [--ablate [--rows a,b]] [--output DIR]
"""

from __future__ import annotations

import argparse
import copy
import csv
import io
import json
import math
import os
import pathlib
import time
from typing import Any

import numpy as np

from ptl_agents import config as cfg
from ptl_agents import run_callbacks, run_folders, runs, side_by_side
from ptl_agents.evaluation import (
    COLUMNS,
    EVAL_SEED,
    HoldPosePolicy,
    evaluate_policy_row,
    format_table,
)
from ptl_agents.presets import evaluation_planner
from ptl_gym.envs.base import EPISODE_STEPS, usable_cores

#: A fresh fit of the whole buffer every 50th training (about every 15 minutes).
PERIODIC_REFIT: dict[str, Any] = {"fitting.refit_every": 50, "fitting.refit_epochs": 60}
#: Training plans with PDDM's oracle-probe N=200 instead of 700 and evaluates at 700:
#: on float32-only cores planning is 80 % of a step, so this buys steps per minute.
TRAINING_N_200: dict[str, Any] = {"planner.n_samples": 200, "evaluation_planner.n_samples": 700}
#: A partial reset every 10th training (about every 3 minutes): the weights move a fifth
#: of the way to a fresh initialization and train on as usual. It aims at what
#: ``periodic_refit`` showed (a warm model fits its buffer worse than a fresh one) without
#: the fresh fits' cost, 21 % of the steps on float32 cores (docs/results.md).
SHRINK_PERTURB: dict[str, Any] = {
    "experimental.shrink_perturb_every": 10,
    "experimental.shrink_perturb_mix": 0.2,
}
#: Half the preset's cap on one training's gradient steps (1,500). The fixed-data probe
#: of 2026-12-15 found more training of the warm model did nothing for the planner; with
#: N=200 in training the trainings are the larger share of a float32 step, so the cap
#: buys env steps instead.
HALF_TRAINING: dict[str, Any] = {"fitting.max_gradient_steps": 750}
#: Each ensemble member shuffles the data on its own: the members differ by more than
#: their initial weights. The fresh-fit probe of 2026-12-15 (one seed) was safer with it; the
#: evaluation planner's risk aversion ranks on the members' disagreement, and the drops
#: come from plans that leave the data where the members agree and are wrong.
INDEPENDENT_BATCHES: dict[str, Any] = {"fitting.member_batches": "independent"}
#: Gaussian noise of std 0.1 on the training rollouts' executed actions (the [-1, 1]
#: box). The executed action is MPPI's weighted mean, which varies little at a state,
#: while its candidates deviate by about 0.2 per coordinate (sigma 0.3 filtered at beta
#: 0.6): the noise puts data where the planner ranks, so the model can learn what an
#: action changes rather than what the planner usually does there.
ACTION_NOISE: dict[str, Any] = {"collection.action_noise": 0.1}
#: Twice that: the candidates' own deviation (about 0.2), the question being how far from
#: the executed mean the data must reach before the extra drops in training cost more.
LARGE_ACTION_NOISE: dict[str, Any] = {"collection.action_noise": 0.2}
#: ACTION_NOISE's std as Ornstein-Uhlenbeck noise correlated 0.8 from step to step (about
#: 5 steps, the planning horizon's scale): it moves the states off the planner's usual
#: paths, where white noise mostly varies the action at the same states.
CORRELATED_ACTION_NOISE: dict[str, Any] = {
    **ACTION_NOISE,
    "experimental.action_noise_correlation": 0.8,
}
#: The learned drop risk in training and evaluation planning.
DROP_RISK: dict[str, Any] = {"experimental.drop_risk_weight": 0.2}

#: Ablation rows: name -> keywords applied on top of the preset (and ``--set``). Each
#: row turns one lever off or on relative to the preset.
ABLATIONS: dict[str, dict[str, Any]] = {
    "preset": {},
    # the preset as it was before PDDM's pieces and known targets (2026-12-15)
    "pre_fidelity": {
        "planner.known_targets": False,
        "fitting.symmetry_augmentation": False,
        "fitting.train_noise": 0.0,
        "model.weight_init": "torch",
        "model.normalizer_update": "refit",
        "experimental.random_phase_in_steps": False,
    },
    # the preset's own sigma since its 20-minute ablation: kept so that runs under this
    # name (docs/results.md) resume and report as they were
    "sigma_0.3": {"planner.kwargs.sigma": 0.3},
    "no_known_targets": {"planner.known_targets": False},
    "no_symmetry": {"fitting.symmetry_augmentation": False},
    "no_train_noise": {"fitting.train_noise": 0.0},
    "torch_init": {"model.weight_init": "torch"},
    "refit_normalizer": {"model.normalizer_update": "refit"},
    "rollout_random_phase": {"experimental.random_phase_in_steps": False},
    "collection.random_steps_per_iteration": {"collection.random_steps_per_iteration": 30},
    "risk_averse": {"planner.risk_aversion": 1.0},
    "colored_noise": {"planner.kwargs.noise_exponent": 2.5},
    "include_mean": {"planner.kwargs.include_mean": True},
    "drop_risk": DROP_RISK,
    "loss_horizon_4": {"experimental.loss_horizon": 4},
    "independent_batches": INDEPENDENT_BATCHES,
    "periodic_refit": PERIODIC_REFIT,
    "training_n_200": TRAINING_N_200,
    # both levers that were ahead at 120 minutes: N=200 frees time the fresh fits use
    "training_n_200_refit": {**TRAINING_N_200, **PERIODIC_REFIT},
    # the learned drop risk on top of cpu_float32: can foresight of drops move the safe
    # planner's frontier (more rotation at the same drop-free) where more steps did not
    "training_n_200_drop_risk": {**TRAINING_N_200, **DROP_RISK},
    # the other way round: training explores as cpu_float32 does and fits the classifier
    # on its drops; only evaluation plans with the drop risk (2026-12-18: it stops nothing)
    "training_n_200_eval_drop_risk": {
        **TRAINING_N_200,
        "experimental.drop_risk_classifier": True,
        "experimental.evaluation_drop_risk_weight": DROP_RISK["experimental.drop_risk_weight"],
    },
    "shrink_perturb": SHRINK_PERTURB,
    # on cpu_float32: keeps its steps per minute where training_n_200_refit lost a fifth
    "training_n_200_shrink_perturb": {**TRAINING_N_200, **SHRINK_PERTURB},
    "half_training": HALF_TRAINING,
    # on cpu_float32: trades half of each training's gradient steps for env steps
    "training_n_200_half_training": {**TRAINING_N_200, **HALF_TRAINING},
    # on cpu_float32: a better model from the same data (more diverse members), where
    # three sources of more data at a weaker model stayed on the frontier (2026-12-18 to 2026-12-19)
    "training_n_200_independent_batches": {**TRAINING_N_200, **INDEPENDENT_BATCHES},
    # on top of that: executed-action noise, for data around the planner's candidates
    "training_n_200_independent_batches_action_noise": {
        **TRAINING_N_200,
        **INDEPENDENT_BATCHES,
        **ACTION_NOISE,
    },
    "training_n_200_independent_batches_action_noise_0.2": {
        **TRAINING_N_200,
        **INDEPENDENT_BATCHES,
        **LARGE_ACTION_NOISE,
    },
    "training_n_200_independent_batches_action_noise_ou": {
        **TRAINING_N_200,
        **INDEPENDENT_BATCHES,
        **CORRELATED_ACTION_NOISE,
    },
    # run under --preset cpu_float32: that preset as it is, plus a drop-risk classifier
    # fitted on its buffer and used by no planner in the run, so the same models can be
    # planned with and without it afterwards (2026-12-20: what stops the action-noise
    # models at kappa 15 is drops, and the eval-only drop risk of 2026-12-18 had none to stop)
    "experimental.drop_risk_classifier": {"experimental.drop_risk_classifier": True},
    # run under --preset cpu_float32: that row with the transitions within 5 steps of a
    # real drop weighted 5 times in the model's loss (2026-12-22: the classifier sees the
    # drops coming, and the model is least accurate in just those states)
    "pre_drop_weight_5": {
        "experimental.drop_risk_classifier": True,
        "experimental.pre_drop_weight": 5.0,
    },
    # run under --preset cpu_float32: six short rollouts per iteration restarted from the
    # states 3-8 steps before the training rollouts' real drops (2026-12-22: there a
    # recovery is among the candidates and the model ranks them badly; one-step weighting
    # of the few transitions it has there did not help, more of them may)
    "pre_drop_restarts_6": {
        "collection.pre_drop_restarts": 6,
        "collection.pre_drop_restart_steps": 10,
    },
    # run under --preset cpu_float32: that row with the restarts' actions noised at the
    # planner's sigma (0.3) instead of the training noise (0.1): other actions than the
    # plan from the same states, the contrast the model's ranking there needs
    "pre_drop_restarts_6_wide": {
        "collection.pre_drop_restarts": 6,
        "collection.pre_drop_restart_steps": 10,
        "collection.pre_drop_restart_noise": 0.3,
    },
    # run under --preset cpu_float32: pre_drop_restarts_6_wide, planning in training
    # and in evaluation toward targets that lead the balls by at most 0.5 rad (2026-12-22:
    # on that row's models, evaluation with that lead turned more at the same drops)
    "pre_drop_restarts_6_wide_lead_05": {
        "collection.pre_drop_restarts": 6,
        "collection.pre_drop_restart_steps": 10,
        "collection.pre_drop_restart_noise": 0.3,
        "planner.target_lead": 0.5,
    },
    # run under --preset cpu_float32: the training rollouts score candidates as its
    # evaluation planner does (risk aversion 1, kappa 15, the noise-free mean, lead
    # 0.5) at the training N=200 and with the action noise, so the data comes from the
    # states that evaluation visits (2026-12-22: the lead alone in training took 12-20 %
    # more env steps, on the same frontier at 80 minutes)
    "train_as_evaluated": {
        "planner.risk_aversion": 1.0,
        "planner.kwargs.kappa": 15.0,
        "planner.kwargs.include_mean": True,
        "planner.target_lead": 0.5,
    },
    # run under --preset cpu_float32: pre_drop_restarts_6 with the 4-step loss, so the
    # windows that start in pre-drop states train the open-loop predictions the
    # planner's ranking there uses (2026-12-22: one-step data in those states made
    # the one-step error smaller, not the ranking over the horizon)
    "pre_drop_restarts_6_loss_horizon_4": {
        "collection.pre_drop_restarts": 6,
        "collection.pre_drop_restart_steps": 10,
        "experimental.loss_horizon": 4,
    },
    # on bfloat16 cores (the `cpu` preset, N=700 in training): cpu_float32's training
    # levers and its evaluation kappa, with the fresh fits that turned most on AMX
    # (2026-12-15, one seed)
    "independent_batches_action_noise_refit": {
        **INDEPENDENT_BATCHES,
        **ACTION_NOISE,
        **PERIODIC_REFIT,
        "evaluation_planner.kwargs.kappa": 15.0,
    },
    # every row is evaluated with the preset's evaluation_planner; this one as trained
    "evaluate_as_trained": {"evaluation_planner": None},
    # risk-averse scoring with iCEM's colored noise and the noise-free mean: the best
    # planner combination on the 120-minute sigma-0.3 models (docs/results.md)
    "robust_planning": {
        "planner.risk_aversion": 1.0,
        "planner.kwargs.noise_exponent": 2.5,
        "planner.kwargs.include_mean": True,
    },
}

#: The evaluation metrics (the paper's table columns without time and data).
METRICS = tuple(c for c in COLUMNS if c not in ("training_time_min", "datapoints"))
TITLES = {
    "reward": "reward",
    "mean_final_score": "mean final score",
    "success_rate_reward": "SR_reward",
    "success_rate_score": "SR_score",
    "drop_free_fraction": "drop-free fraction",
    "rotation_progress": "rotation progress",
}
#: The training rollouts (random and MPC, not the restarted ones) that ended between a
#: point and the one before: are the rollouts it learns from getting better?
TRAINING_COLUMNS = ("train_rollouts", "train_drop_free_fraction", "train_rotation_progress",
                    "train_length_mean")  # fmt: skip
POINT_COLUMNS = ("row", "seed", "target_minutes", "training_minutes", "env_steps",
                 "n_trainings", "eval_seconds", "episodes", *METRICS, "reward_std",
                 "length_mean", "target_steps", *TRAINING_COLUMNS, "machine")  # fmt: skip
POINTS_FILE, REFERENCE_FILE = "points.json", "reference.json"
_EPS = 1e-9


# --- configuration ---------------------------------------------------------------------
def _apply(config: dict[str, Any], overrides: dict[str, Any]) -> None:
    """Set each dotted path (``planner.kwargs.sigma``) -> value, as ``--set`` does."""
    for key, value in overrides.items():
        cfg.set_path(config, key.split("."), copy.deepcopy(value))


def check_config(config: dict[str, Any]) -> dict[str, Any]:
    """The config checked by :func:`ptl_agents.config.validate` (every setting through
    its group's dataclass), with its groups complete."""
    cfg.validate(config)
    return cfg.normalized(config)


def row_configs(
    preset: str, overrides: list[str], rows: dict[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """One resolved config per row: the preset, ``--set`` overrides, then the row's keys.

    Every row is checked before anything trains, so a bad row fails at once.
    """
    base = cfg.resolve(preset)
    for text in overrides:
        cfg.set_path(base, *cfg.parse_override(text))
    configs, errors = {}, []
    for name, keys in rows.items():
        config = copy.deepcopy(base)
        try:
            _apply(config, keys)
            config = check_config(config)
        except cfg.ConfigError as err:
            errors.append(f"row {name!r}: {err}")
        configs[name] = config
    if errors:
        raise cfg.ConfigError("; ".join(errors) + " (select rows with --rows)")
    return configs


def targets(minutes: float, every: float) -> list[float]:
    """Training minutes of the evaluation points: every ``every`` minutes, and the budget."""
    count = max(1, math.ceil(minutes / every - _EPS))
    return [min(k * every, minutes) for k in range(1, count + 1)]


# --- evaluation ------------------------------------------------------------------------
def evaluate(policy: Any, env_id: str, episodes: int, reset_noise: float,
             seed: int = EVAL_SEED) -> dict[str, float]:  # fmt: skip
    """Metrics of ``policy`` over ``episodes`` deterministic episodes of a fresh env
    (:func:`ptl_agents.evaluation.evaluate_policy_row`; ``policy`` may be a function
    of the VecEnv), the env reset with ``reset_noise`` so the episodes start apart."""
    row = evaluate_policy_row(policy, env_id, episodes, seed, "", reset_noise)
    out = {m: row[m] for m in METRICS}
    out["reward_std"] = row["reward_episode_std"]
    out["length_mean"] = row["length_mean"]
    out["episodes"] = int(row["episodes"])
    return out


def _write_text(path: pathlib.Path, text: str) -> None:
    """Atomically: a kill mid-write keeps the previous file, and two processes reporting
    into one folder (``--first-seed``) leave one whole file, not a mix."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


def _write_json(path: pathlib.Path, data: Any) -> None:
    """Atomically, as :func:`_write_text`."""
    _write_text(path, json.dumps(data, indent=1) + "\n")


def run_identity(config: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    """What a run folder must match to be continued: a longer budget may extend a run,
    anything else must be what trained there."""
    return {**{k: v for k, v in settings.items() if k not in ("minutes", "steps")},
            "config": config}  # fmt: skip


def _grouped(settings: dict[str, Any]) -> dict[str, Any]:
    """A run identity with its config's groups complete (regrouped if flat)."""
    if not isinstance(settings.get("config"), dict):
        return settings
    try:
        config = cfg.normalized(settings["config"])
    except cfg.ConfigError:
        return settings
    return {**settings, "config": json.loads(json.dumps(config))}


def check_folder(path: pathlib.Path, same: dict[str, Any]) -> dict[str, Any] | None:
    """The stored state of a run folder (None if new); raises if it trained otherwise."""
    store = path / POINTS_FILE
    if not store.exists():
        return None
    state = json.loads(store.read_text())
    # Through JSON, so that tuples and lists compare as the stored file holds them; a
    # run stored before the settings groups (flat keys) compares grouped.
    same = json.loads(json.dumps(same))
    old, new = _grouped(state["settings"]), _grouped(same)
    diff = {k: (old.get(k), new.get(k)) for k in {*old, *new} if old.get(k) != new.get(k)}
    if "config" in diff:
        a, b = diff.pop("config")
        diff.update({f"config.{k}": (a.get(k), b.get(k)) for k in {*a, *b} if a.get(k) != b.get(k)})
    if diff:
        text = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in sorted(diff.items()))
        raise ValueError(f"{path} holds a run with other settings ({text}); use another "
                         f"--output or remove that folder")  # fmt: skip
    return state


def remaining_targets(path: pathlib.Path, state: dict[str, Any] | None,
                      settings: dict[str, Any]) -> list[float]:  # fmt: skip
    """The evaluation targets (minutes or env steps) of a run not reached yet.

    Raises ValueError where the folder has points but no checkpoint to train on from
    (e.g. its ``points.json`` was copied from ``benchmarks/results/``): a fresh agent
    would add its points after them as if it had trained on.
    """
    in_steps = "steps" in settings
    budget = (settings["steps"], settings["eval_every_steps"]) if in_steps else (
        settings["minutes"], settings["eval_every"])  # fmt: skip
    done = (state or {}).get("done_steps" if in_steps else "done_minutes", 0)
    todo = [t for t in targets(*budget) if t > done + _EPS]
    if todo and state and state["points"] and not (path / run_folders.AGENT_FILE).exists():
        unit = "env steps" if in_steps else "minutes"
        raise ValueError(f"{path} has points up to {done:g} {unit} but no checkpoint "
                         f"({run_folders.AGENT_FILE}) to train on from; keep its budget to report "
                         f"it, or remove the folder to start again")  # fmt: skip
    return todo


def run_seed(env_id: str, config: dict[str, Any], folder: str, settings: dict[str, Any],
             row: str) -> list[dict[str, Any]]:  # fmt: skip
    """Train one (row, seed) run to its budget with evaluation points; returns the points.

    Resumes from ``folder``: points already in ``points.json`` are kept, the agent comes
    from its last checkpoint. ``settings`` must match the folder's (``minutes`` or
    ``steps`` may grow).
    """
    import ptl_gym  # noqa: F401  (a fresh worker process must register the env ids)
    from ptl_agents.ptl import PTLAgent

    side_by_side.pin_one_thread()
    path = pathlib.Path(folder)
    store = path / POINTS_FILE
    same = run_identity(config, settings)
    state = check_folder(path, same)
    in_steps = "steps" in settings  # the budget in env steps, not wall-clock minutes
    done_key = "done_steps" if in_steps else "done_minutes"
    if state is None:
        cfg.save(config, path, command="learning_speed", env=env_id)
        state = {"settings": same, done_key: 0, "points": []}
        _write_json(store, state)
    todo = remaining_targets(path, state, settings)
    if not todo:
        return state["points"]
    if (path / run_folders.AGENT_FILE).exists():
        agent = runs._resume(path, env_id, config)
    else:
        agent = PTLAgent("MPCPolicy", env_id, seed=config["seed"], **cfg.agent_kwargs(config))
    machine = machine_description(agent)
    for target in todo:
        if in_steps:
            target = int(round(target))
            # learn(10**12) with a stop, not learn(left): SB3 would decay a learning
            # rate schedule over each segment instead of over the run.
            limit = run_callbacks.StepLimit(target) if agent.num_timesteps < target else None
        else:
            # The limit is what is left to the target, so an overshoot (a training runs
            # to its end past the deadline) is taken from the next segment, not added up.
            left = target - agent.training_seconds / 60.0
            # A checkpoint written after its segment but before its point is not
            # trained again.
            small = min(1.0 / 60.0, 0.05 * settings["eval_every"])
            # WallClockLimit counts the run's whole training time: its budget is the target
            limit = run_callbacks.WallClockLimit(target) if left > small else None
        if limit is not None:
            callbacks = [run_callbacks.IterationCheckpoint(path), limit]
            agent.learn(10**12, callback=callbacks, reset_num_timesteps=False)
            run_folders.save_run(agent, path)
        last_steps = state["points"][-1]["env_steps"] if state["points"] else 0
        if agent.num_timesteps > last_steps:  # else nothing new to evaluate
            totals = agent.training_episode_totals
            training = totals.since(state.get("training_totals"))
            state["training_totals"] = totals.as_dict()
            training_point = {
                "train_rollouts": int(training["episodes"]),
                "train_drop_free_fraction": training["drop_free_fraction"],
                "train_rotation_progress": training["rotation_progress"],
                "train_length_mean": training["length_mean"],
            }
            plannings = [(row, None)]
            drop_terms = ("evaluation_drop_risk_weight", "evaluation_drop_margin")
            evaluation = (agent.evaluation_planner,
                          {k: getattr(agent.experimental, k) for k in drop_terms})  # fmt: skip
            own = agent.policy.evaluation_scoring() != agent.policy.scoring()
            if settings.get("as_trained") and (evaluation[0] is not None or own):
                plannings.append((as_trained_row(row), evaluation))
            for label, restore in plannings:
                start = time.perf_counter()
                if restore is not None:  # plan as the training rollouts do, then put back
                    agent.set_planning(evaluation_planner=None,
                                       experimental=dict.fromkeys(drop_terms))  # fmt: skip
                try:
                    metrics = evaluate(agent, env_id, settings["episodes"],
                                       settings["reset_noise"])  # fmt: skip
                finally:
                    if restore is not None:
                        agent.set_planning(evaluation_planner=restore[0],
                                           experimental=restore[1])  # fmt: skip
                point = {"row": label, "seed": config["seed"],
                         "target_minutes": math.nan if in_steps else target,
                         "target_steps": target if in_steps else math.nan,
                         "training_minutes": agent.training_seconds / 60.0,
                         "env_steps": int(agent.num_timesteps),
                         "n_trainings": agent.n_trainings,
                         "eval_seconds": time.perf_counter() - start,
                         "episodes": settings["episodes"], **metrics, **training_point,
                         "machine": machine}  # fmt: skip
                state["points"].append(point)
                print(f"{label} seed {config['seed']}: {point['training_minutes']:.2f} min, "
                      f"{point['env_steps']} steps, reward {point['reward']:.1f}, score "
                      f"{point['mean_final_score']:.3f}, drop-free "
                      f"{point['drop_free_fraction']:.2f}, rotation "
                      f"{point['rotation_progress']:.2f}; training rollouts since the last "
                      f"point {point['train_rollouts']}, drop-free "
                      f"{point['train_drop_free_fraction']:.2f}, rotation "
                      f"{point['train_rotation_progress']:.2f}", flush=True)  # fmt: skip
        state[done_key] = target
        _write_json(store, state)
    return state["points"]


def machine_description(agent: Any) -> str:
    """The CPU (and GPU, where the agent runs on one), the usable cores and the compute
    dtype: wall-clock budgets buy different numbers of env steps on different machines
    (AMX bfloat16 against float32 alone is several times), so every point says where it
    was measured."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    fields: dict[str, str] = {}
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    cpu = fields.get("model name", cpu)
    if "cpu family" in fields and "model" in fields:
        # A virtual machine may name only the vendor's line ("AMD EPYC"), and two
        # generations of it ran the same run at about twice the speed of each other.
        cpu += f" (family {fields['cpu family']}, model {fields['model']})"
    device = torch.device(agent.device)
    gpu = f"{torch.cuda.get_device_name(device)}, " if device.type == "cuda" else ""
    return f"{gpu}{cpu}, {usable_cores()} usable cores, {agent.precision_description()}"


def point_target(point: dict[str, Any]) -> float:
    """The budget mark a point was evaluated at: its training minutes, or its env steps
    under ``--steps`` (points from before ``--steps`` have no ``target_steps``)."""
    minutes = float(point.get("target_minutes", math.nan))
    return minutes if math.isfinite(minutes) else float(point["target_steps"])


def as_trained_row(row: str) -> str:
    """The name of a row's points evaluated with its training planner (``--as-trained``)."""
    return f"{row} as trained"


def train_row(env_id: str, row: str, config: dict[str, Any], folder: pathlib.Path,
              seeds: list[int], settings: dict[str, Any], workers: int) -> None:  # fmt: skip
    """All seeds of one row side by side (in this process when there is one worker)."""
    tasks = [(env_id, {**config, "seed": s}, str(folder / row / f"seed{s}"), settings, row)
             for s in seeds]  # fmt: skip
    workers = max(1, min(workers, usable_cores(), len(tasks)))
    if workers == 1 and len(tasks) == 1:
        run_seed(*tasks[0])  # no worker process to start: the main one would only wait
    else:
        side_by_side.run_side_by_side(run_seed, tasks, workers)


def references(env_id: str, folder: pathlib.Path, args: argparse.Namespace,
               config: dict[str, Any], workers: int) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Hold pose (and ground truth) on the agents' episodes, cached in ``reference.json``."""
    from ptl_agents.ground_truth import GroundTruthPolicy

    path = folder / REFERENCE_FILE
    cache = json.loads(path.read_text()) if path.exists() else {}
    common = {"env": env_id, "episodes": args.episodes, "reset_noise": args.reset_noise,
              "eval_seed": EVAL_SEED}  # fmt: skip
    wanted: dict[str, tuple[dict[str, Any], Any]] = {}
    import gymnasium as gym

    action_dim = gym.make(env_id).action_space.shape[0]
    wanted["hold pose (zero action)"] = (common, HoldPosePolicy(action_dim))
    if args.ground_truth_episodes > 0:
        # the agents' evaluation planner (a one-member model has no risk term)
        training = config["planner"]
        planner = {"planner": training["kind"], "horizon": training["horizon"],
                   **evaluation_planner(config)}  # fmt: skip
        key = {**common, "episodes": args.ground_truth_episodes, **planner}

        def build(env: Any) -> GroundTruthPolicy:
            return GroundTruthPolicy(env, seed=0, n_threads=workers, **planner)

        wanted["ground truth (simulator as model)"] = (key, build)
    out = {}
    for label, (key, policy) in wanted.items():
        if cache.get(label, {}).get("key") != key:
            metrics = evaluate(policy, env_id, key["episodes"], args.reset_noise)
            cache[label] = {"key": key, "metrics": metrics}
            _write_json(path, cache)
        out[label] = cache[label]["metrics"]
    return out


# --- tables and plots ------------------------------------------------------------------
def read_points(folder: pathlib.Path, rows: list[str]) -> list[dict[str, Any]]:
    """Every evaluation point of the given rows, in row and seed order: all the seeds in
    the folder, also those another process (``--first-seed``) trained there."""
    points = []
    for row in rows:
        stores = (folder / row).glob(f"seed*/{POINTS_FILE}")
        for store in sorted(stores, key=lambda s: int(s.parent.name.removeprefix("seed"))):
            points.extend(json.loads(store.read_text())["points"])
    return points


def write_points_csv(points: list[dict[str, Any]], path: pathlib.Path) -> None:
    out = io.StringIO(newline="")
    writer = csv.DictWriter(out, fieldnames=list(POINT_COLUMNS), extrasaction="ignore")
    writer.writeheader()
    writer.writerows(points)
    _write_text(path, out.getvalue())


def table_rows(points: list[dict[str, Any]], rows: dict[str, str],
               reference: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:  # fmt: skip
    """Rows of :func:`~ptl_agents.evaluation.format_table`: each row's final point per seed
    (mean ± std over seeds), then the references (one evaluation each, std 0)."""
    table = []
    for row, label in rows.items():
        last: dict[int, dict[str, Any]] = {}
        for p in points:
            if p["row"] == row:
                last[p["seed"]] = p  # points are in training order: the last one stays
        if not last:
            continue
        finals = list(last.values())
        entry: dict[str, Any] = {"label": label, "seeds": len(finals)}
        for column in COLUMNS:
            key = {"training_time_min": "training_minutes", "datapoints": "env_steps"}.get(
                column, column
            )
            values = np.array([f[key] for f in finals], dtype=float)
            entry[column], entry[f"{column}_std"] = float(np.mean(values)), float(np.std(values))
        entry["episodes"] = float(sum(f["episodes"] for f in finals))
        entry["reward_episode_std"] = float(np.mean([f["reward_std"] for f in finals]))
        table.append(entry)
    for label, metrics in reference.items():
        entry = {"label": label, "seeds": 1}
        for column in COLUMNS:
            untrained = column in ("training_time_min", "datapoints")
            entry[column] = metrics.get(column, 0.0 if untrained else np.nan)
            entry[f"{column}_std"] = 0.0
        entry["episodes"] = float(metrics.get("episodes", np.nan))
        entry["reward_episode_std"] = float(metrics.get("reward_std", np.nan))
        table.append(entry)
    return table


def plotted_metrics(points: list[dict[str, Any]]) -> list[str]:
    """The metrics with a panel: a metric the env does not define (rotation progress on
    the cube) is NaN in every point and gets none."""
    defined = [m for m in METRICS if any(np.isfinite(float(p[m])) for p in points)]
    return defined or list(METRICS)


def plot(points: list[dict[str, Any]], rows: dict[str, str],
         reference: dict[str, dict[str, Any]], path: pathlib.Path, title: str) -> None:  # fmt: skip
    """The metrics against training minutes (top) and env steps (bottom): per seed thin,
    the mean over seeds thick, the references as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = plotted_metrics(points)
    fig, axes = plt.subplots(2, len(metrics), figsize=(3.9 * len(metrics), 6.8), squeeze=False)
    for index, (row, label) in enumerate(rows.items()):
        color = f"C{index}"
        mine = [p for p in points if p["row"] == row]
        by_target: dict[float, list[dict[str, Any]]] = {}
        for seed in sorted({p["seed"] for p in mine}):
            seed_points = [p for p in mine if p["seed"] == seed]
            for p in seed_points:
                by_target.setdefault(round(point_target(p), 9), []).append(p)
            for axis_row, x_key in enumerate(("training_minutes", "env_steps")):
                x = [p[x_key] for p in seed_points]
                for axis, metric in zip(axes[axis_row], metrics, strict=True):
                    axis.plot(x, [p[metric] for p in seed_points], color=color, lw=0.7, alpha=0.4)
        # Mean over the seeds that reached each point (the same targets for all seeds).
        groups = [by_target[t] for t in sorted(by_target)]
        for axis_row, x_key in enumerate(("training_minutes", "env_steps")):
            x = [np.mean([p[x_key] for p in g]) for g in groups]
            for axis, metric in zip(axes[axis_row], metrics, strict=True):
                y = [np.mean([p[metric] for p in g]) for g in groups]
                axis.plot(x, y, color=color, lw=2, marker="o", ms=3, label=label)
    styles = {"hold pose (zero action)": ("gray", "--"),
              "ground truth (simulator as model)": ("black", ":")}  # fmt: skip
    for label, values in reference.items():
        color, style = styles.get(label, ("gray", "-."))
        for axis_row in axes:
            for axis, metric in zip(axis_row, metrics, strict=True):
                if np.isfinite(values.get(metric, np.nan)):
                    axis.axhline(values[metric], color=color, ls=style, lw=1.2, label=label)
    for axis_row, x_label in zip(axes, ("training wall-clock minutes", "env steps"), strict=True):
        for axis, metric in zip(axis_row, metrics, strict=True):
            axis.set_xlabel(x_label)
            axis.set_ylabel(TITLES[metric])
            axis.set_title(TITLES[metric])
            axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- command line ----------------------------------------------------------------------
def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number > 0, got {text}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a whole number > 0, got {text}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument(
        "--minutes",
        type=_positive,
        default=None,
        help="training budget per run, wall-clock minutes (fractions allowed; default 30)",
    )
    parser.add_argument(
        "--eval-every",
        type=_positive,
        default=None,
        help="minutes of training between evaluation points (default 10)",
    )
    parser.add_argument(
        "--steps",
        type=_positive_int,
        default=None,
        help="budget per run in env steps instead of minutes: the same on any machine",
    )
    parser.add_argument(
        "--eval-every-steps",
        type=_positive_int,
        default=None,
        help="with --steps: env steps between evaluation points (default 10000)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument(
        "--seeds", type=int, default=2, help="runs per row (seeds F..F+N-1, F = --first-seed)"
    )
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="the first seed: a later seed can run beside another row's, in its own process",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="runs side by side (default: one per usable core)"
    )
    parser.add_argument(
        "--reset-noise",
        type=float,
        default=0.02,
        help="reset_noise_scale of the evaluation env (episodes start apart)",
    )
    parser.add_argument(
        "--ground-truth-episodes",
        type=int,
        default=0,
        help="episodes of the ground-truth reference (slow: 1-3 s a step "
        "at the paper's planner size); 0 skips it",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a preset key (repeatable)",
    )
    parser.add_argument(
        "--as-trained",
        action="store_true",
        help="also evaluate every point with the training planner (rows '<row> as "
        "trained'), where the preset evaluates with other settings",
    )
    parser.add_argument("--ablate", action="store_true", help="run the rows of ABLATIONS")
    parser.add_argument("--rows", default=None, help="comma-separated ABLATIONS rows")
    parser.add_argument("--output", type=pathlib.Path, default=None)  # fmt: skip
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.seeds < 1:
        parser.error("--episodes and --seeds must be >= 1")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.steps is not None:
        if args.minutes is not None or args.eval_every is not None:
            parser.error("--steps is the budget in env steps: leave out --minutes and "
                         "--eval-every (use --eval-every-steps)")  # fmt: skip
        if args.eval_every_steps is None:  # fixed, so a larger --steps extends a run
            args.eval_every_steps = 10_000
    else:
        if args.eval_every_steps is not None:
            parser.error("--eval-every-steps needs --steps")
        args.minutes = 30.0 if args.minutes is None else args.minutes
        args.eval_every = 10.0 if args.eval_every is None else args.eval_every
    if args.rows is not None and not args.ablate:
        parser.error("--rows selects ablation rows: add --ablate")
    return args


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Run the benchmark; returns the rows of the printed table."""
    import ptl_gym  # noqa: F401

    args = parse_args(argv)
    if args.ablate:
        names = list(ABLATIONS) if args.rows is None else args.rows.split(",")
        unknown = [n for n in names if n not in ABLATIONS]
        if unknown:
            raise SystemExit(f"unknown rows {unknown}; choose from {list(ABLATIONS)}")
        rows = {n: ABLATIONS[n] for n in names}
    else:
        rows = {"preset": {}}
    try:
        configs = row_configs(args.preset, args.overrides, rows)
    except cfg.ConfigError as err:
        raise SystemExit(f"error: {err}") from err
    folder = args.output or pathlib.Path("runs/learning_speed") / args.env
    folder.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    workers = max(1, min(args.workers or usable_cores(), usable_cores()))
    if args.steps is None:
        budget = {"minutes": args.minutes, "eval_every": args.eval_every}
        budget_text = f"{args.minutes:g} min of training"
    else:
        budget = {"steps": args.steps, "eval_every_steps": args.eval_every_steps}
        budget_text = f"{args.steps} env steps"
    settings = {"env": args.env, **budget, "episodes": args.episodes,
                "reset_noise": args.reset_noise, "eval_seed": EVAL_SEED}  # fmt: skip
    if args.as_trained:  # only then, so runs from before the option still continue
        settings["as_trained"] = True
    extra = "".join(f", {o}" for o in args.overrides)
    labels = {}
    for n in rows:
        labels[n] = f"{n} ({args.preset}{extra})" if n == "preset" else n
        if args.as_trained:
            labels[as_trained_row(n)] = f"{labels[n]}, as trained"
    try:  # every folder before any training: a mismatch found late would waste the others
        for name, config in configs.items():
            for seed in seeds:
                same = run_identity({**config, "seed": seed}, settings)
                run_folder = folder / name / f"seed{seed}"
                remaining_targets(run_folder, check_folder(run_folder, same), settings)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from err
    for name, config in configs.items():
        iteration = config["collection"]["rollouts_per_iteration"] * EPISODE_STEPS
        if args.steps is not None and args.eval_every_steps < iteration:
            print(f"warning: --eval-every-steps {args.eval_every_steps} is shorter than one "
                  f"MPC iteration of row {name} ({iteration} steps); every point stops "
                  f"the iteration it falls in, so the model trains less often than in one "
                  f"uninterrupted run", flush=True)  # fmt: skip
        print(f"row {name}: {rows[name] or 'the preset'}, {args.seeds} seeds, "
              f"{budget_text} each", flush=True)  # fmt: skip
        train_row(args.env, name, config, folder, seeds, settings, workers)
    reference = references(args.env, folder, args, next(iter(configs.values())), workers)
    points = read_points(folder, list(rows))  # a seed's folder holds both plannings
    n_seeds = len({p["seed"] for p in points})
    write_points_csv(points, folder / "points.csv")
    table = table_rows(points, labels, reference)
    caption = (f"{args.env}, preset {args.preset}{extra}: final point after {budget_text}, "
               f"mean ± std over {n_seeds} seeds (spread over seeds; "
               f"each seed {args.episodes} deterministic episodes, reset noise "
               f"{args.reset_noise:g}); references: one evaluation on the same start "
               f"states, std 0. training_time_min = minutes in learn(), datapoints = env "
               f"steps.")  # fmt: skip
    machines = sorted({p["machine"] for p in points if p.get("machine")})
    if any(not p.get("machine") for p in points):  # points from before it was recorded
        machines.append("not recorded")
    caption += f" Measured on: {'; '.join(machines)}."
    markdown = caption + "\n\n" + format_table(table) + "\n"
    _write_text(folder / "results.md", markdown)
    _write_json(folder / "results.json", table)
    plot(points, labels, reference, folder / "curves.png",
         f"{args.env}, preset {args.preset}{extra}: {n_seeds} seeds x {args.episodes} "
         f"episodes per point")  # fmt: skip
    print("\n" + markdown)
    print(f"points: {folder / 'points.csv'}, curves: {folder / 'curves.png'}")
    return table


if __name__ == "__main__":
    main()
