"""How far ahead does an agent's drop-risk classifier see a drop coming?

The dynamics model of a 120-minute Baoding agent foresees few drops more than a step or
two ahead, so the planner walks into them. This probe measures the learned drop risk
(:mod:`ptl_agents.drop_risk`) on real states instead of predicted ones:

- **On the buffer's held-out trajectories** (every tenth, which no fit trains on): for
  each k = 0..``--max-steps``, the states exactly k steps before a real drop (k = 0 is
  the dropped state itself) against the safe states (in a trajectory that did not
  drop, or more than ``--max-steps`` before its drop): the AUC (the chance that such a
  state scores above a safe one; 0.5 is blind), the mean risk, and the share above
  ``--threshold``; the safe states' share above it is the false-alarm rate.
- **The dynamics model beside it, on the same states**: ``model_sees_drop``, the share
  of ensemble members that, rolled open-loop from the state with the actions that were
  really taken next, predict the drop (the task's termination on a predicted state)
  by the step it happened (k >= 1; for the safe states, a predicted drop within the
  planning horizon: the model's false alarms), and ``model_error``, the model's
  one-step error (eq. 7, normalized, the members' mean) on the transition into the
  state: a model-side lever such as ``pre_drop_weight`` is read in these two columns.
- **On evaluation episodes** (``--episodes K``, 0: none): the agent plans with its
  evaluation planner (and, with ``--plan experimental.evaluation_drop_risk_weight=w``,
  with the risk), and the classifier scores every real state it meets; per episode,
  whether and when it dropped, and the first step and the number of steps above the
  threshold.

- **Was there a recovery?** (``--recovery-states K`` with ``--episodes``, 0: off): each
  evaluation episode that dropped is replayed (the same episode: same start, same
  planner noise) and at each of its last K states before the drop ``--candidates``
  sequences are drawn as the evaluation planner draws them and scored by the model
  and by the simulator from the env's exact state: the share of them that truly keep
  the balls over the horizon (``true_safe``: is a recovery among the candidates?),
  the share the model thinks safe (no member predicts a drop), the share of the model's
  best tenth that truly drops, and whether MPPI's plan (the candidates weighted with
  the evaluation kappa) truly drops within the horizon under the model's scores and
  under the true returns. Read by k steps before the drop: where the true returns
  still find a safe plan and the model's do not, the model is what fails; where no
  candidate is safe, the planner acted too late or searched too narrowly.

An agent without a classifier gets one fitted on its buffer first
(:meth:`~ptl_agents.PTLAgent.fit_drop_risk`, ``--fit-steps``); ``--refit`` fits a new
one for an agent that has one. The agent file is not changed.

    python benchmarks/drop_foresight.py AGENT_OR_RUN_FOLDER [--buffer PATH]
        [--fit-steps 20000] [--lookahead 5] [--refit] [--max-steps 8] [--threshold 0.5]
        [--episodes 0] [--eval-seed 2000]
        [--plan experimental.evaluation_drop_risk_weight=W]
        [--recovery-states 0] [--candidates 200]
        [--env PTL-Baoding-Big-v0] [--threads 1] [--output DIR]

Outputs in ``--output`` (default: ``drop_foresight/`` beside the agent): ``foresight.md``
and ``foresight.csv`` (the held-out table), ``episodes.md`` and ``episodes.csv``, and
``episodes_summary.md`` / ``.csv`` (their means, the drops flagged 3 or more steps before
their last state, the safe episodes with a false alarm); with ``--recovery-states``,
``recovery.md`` / ``.csv`` (one line per replayed state) and ``recovery_summary.md`` /
``.csv`` (their means per k steps before the drop).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
from typing import Any

import numpy as np
import torch

from ptl_agents import PTLAgent
from ptl_agents.cli import planning_overrides
from ptl_agents.config import ConfigError
from ptl_agents.drop_risk import steps_to_drop
from ptl_agents.evaluation import apply_planning, policy_episodes
from ptl_agents.fitting import held_out_rows, successor_index, transition_windows
from ptl_agents.ground_truth import GroundTruthPolicy, ranking_quality
from ptl_agents.planners import make_planner, mppi_weights, split_reward
from ptl_agents.policies import warm_start_means


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a positive scores above a negative), ties counted half (Mann-Whitney U / n m)."""
    positive, negative = np.asarray(positive).ravel(), np.asarray(negative).ravel()
    if positive.size == 0 or negative.size == 0:
        return float("nan")
    scores = np.r_[positive, negative]
    values, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    first_rank = np.cumsum(counts) - counts  # 0-based rank of each distinct value's first
    average_rank = first_rank + (counts - 1) / 2.0
    ranks = average_rank[inverse]
    u = ranks[: positive.size].sum() - positive.size * (positive.size - 1) / 2.0
    return float(u / (positive.size * negative.size))


def _mean(values: np.ndarray) -> float:
    """The mean of the finite values, NaN if there are none."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def foresight_table(
    risk: np.ndarray,
    steps_left: np.ndarray,
    max_steps: int,
    threshold: float,
    per_state: dict[str, np.ndarray] | None = None,
) -> list[dict[str, Any]]:
    """One row per k = 0..max_steps steps before a drop, and one for the safe states.

    ``per_state`` adds a column per name: the mean of its finite values in the row.
    """
    risk, steps_left = np.asarray(risk).ravel(), np.asarray(steps_left).ravel()
    safe = (steps_left < 0) | (steps_left > max_steps)
    extra = {name: np.asarray(v, dtype=float).ravel() for name, v in (per_state or {}).items()}
    groups = [(k, steps_left == k) for k in range(max_steps + 1)] + [("safe", safe)]
    rows = []
    for k, members in groups:
        chosen = risk[members]
        rows.append({
            "steps_before_drop": k,
            "states": int(chosen.size),
            "auc_vs_safe": float("nan") if k == "safe" else auc(chosen, risk[safe]),
            "mean_risk": float(chosen.mean()) if chosen.size else float("nan"),
            "above_threshold": float((chosen > threshold).mean()) if chosen.size else float("nan"),
            **{name: _mean(values[members]) for name, values in extra.items()},
        })  # fmt: skip
    return rows


@torch.no_grad()
def predicted_drops(
    dynamics: Any, reward_fn: Any, obs: torch.Tensor, actions: torch.Tensor
) -> torch.Tensor:
    """Whether each member's prediction has dropped (the task's termination) by each step,
    (H, E, B, N), for sequences ``actions`` (B, N, H, A) from ``obs`` (B, obs_dim)."""
    predicted = dynamics.rollout(obs, actions)  # (H + 1, E, B, N, obs)
    steps = actions.permute(2, 0, 1, 3).unsqueeze(1).expand(-1, predicted.shape[1], -1, -1, -1)
    _, terminated = split_reward(reward_fn(predicted[:-1], steps, predicted[1:]))
    return terminated.cumsum(0) > 0


@torch.no_grad()
def model_sees_drop(
    dynamics: Any,
    reward_fn: Any,
    obs: np.ndarray,
    actions: np.ndarray,
    successor: np.ndarray,
    steps_left: np.ndarray,
    max_steps: int,
    horizon: int,
) -> np.ndarray:
    """Per transition, the share of members that foresee what follows the state it led to.

    From each transition's next state (``obs`` of its ``successor``) the model rolls
    open-loop with the actions really taken after it. A transition ``steps_left`` = k
    in 1..``max_steps`` steps before a drop: the share of members whose prediction has
    terminated by the k-th step (when the real one did). A safe one (no drop within
    ``max_steps``): the share predicting a termination within ``horizon`` steps (or
    the trajectory's end, if sooner): a false alarm (with ``max_steps`` below
    ``horizon``, some of those alarms are real drops further ahead). NaN where nothing
    follows (k = 0, a trajectory's last transition).
    """
    steps_left = np.asarray(steps_left)
    safe = (steps_left < 0) | (steps_left > max_steps)
    result = np.full(steps_left.shape[0], np.nan)
    measured = (successor >= 0) & (safe | ((steps_left >= 1) & (steps_left <= max_steps)))
    if not measured.any():
        return result
    length = max(max_steps, horizon)
    starts = torch.as_tensor(successor[measured])
    rows, valid = transition_windows(torch.as_tensor(successor), starts, length)
    window_actions = torch.as_tensor(actions, dtype=torch.float32)[rows]  # (W, B, A)
    start_obs = torch.as_tensor(obs, dtype=torch.float32)[starts]
    sequences = window_actions.permute(1, 0, 2).unsqueeze(1)  # (B, 1, W, A)
    dropped_by = predicted_drops(dynamics, reward_fn, start_obs, sequences)[..., 0]  # (W, E, B)
    # the step by which a drop counts: the real one's, or the horizon's / window's end
    left = torch.as_tensor(steps_left[measured])
    window_length = valid.sum(dim=0)
    by = torch.where(torch.as_tensor(safe[measured]), window_length.clamp(max=horizon), left)
    seen = dropped_by.gather(0, (by - 1).view(1, 1, -1).expand(1, dropped_by.shape[1], -1))
    result[measured] = seen[0].float().mean(dim=0).numpy()
    return result


@torch.no_grad()
def one_step_error(
    dynamics: Any, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray
) -> np.ndarray:
    """Per transition, eq. 7's normalized squared error, the mean over dims and members."""
    obs_t, act_t, next_t = (torch.as_tensor(x, dtype=torch.float32)
                            for x in (obs, actions, next_obs))  # fmt: skip
    errors = []
    for chunk in torch.split(torch.arange(obs_t.shape[0]), 4096):
        target = dynamics.normalizer.normalize_delta(next_t[chunk] - obs_t[chunk])
        predicted = dynamics.normalized_delta(obs_t[chunk], act_t[chunk]).float()
        errors.append(((predicted - target) ** 2).mean(dim=-1).mean(dim=0))
    return torch.cat(errors).numpy() if errors else np.zeros(0)


def held_out_foresight(agent: PTLAgent, max_steps: int, threshold: float) -> list[dict[str, Any]]:
    """:func:`foresight_table` on the held-out trajectories of the agent's buffer; the
    risk of a transition is the classifier's on the state it led to (as it is trained)."""
    data = agent.replay_buffer.transitions()
    held_out = held_out_rows(data["trajectory"])
    if not held_out.any():
        raise RuntimeError("the buffer has no held-out trajectory (every tenth) to measure on")
    rows = int(held_out.sum())
    left = steps_to_drop(data["done"], data["trajectory"])[held_out]
    obs, actions, states = (data[k][held_out].reshape(rows, -1)
                            for k in ("obs", "action", "next_obs"))  # fmt: skip
    risk = agent.policy.drop_risk(torch.as_tensor(states, dtype=torch.float32)).numpy()
    policy = agent.policy
    successor = successor_index(data["trajectory"][held_out], data["step"][held_out])
    model = {
        "model_sees_drop": model_sees_drop(policy.dynamics, policy.reward_fn, obs, actions,
                                           successor, left, max_steps, policy.horizon),
        "model_error": one_step_error(policy.dynamics, obs, actions, states),
    }  # fmt: skip
    return foresight_table(risk, left, max_steps, threshold, model)


class _RiskRecorder:
    """The agent as a policy that also records the classifier's risk of each real state."""

    def __init__(self, agent: PTLAgent) -> None:
        self.agent, self.policy, self.risk = agent, agent.policy, []

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        observed = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        self.risk.append(float(self.agent.policy.drop_risk(observed)[0]))
        return self.agent.predict(obs, state=state, episode_start=episode_start,
                                  deterministic=deterministic)  # fmt: skip


def episode_foresight(
    agent: PTLAgent, env_id: str, n_episodes: int, eval_seed: int, threshold: float
) -> list[dict[str, Any]]:
    """Per evaluation episode: its length, drop and rotation, and where the risk of the
    real states it met rose above ``threshold`` (the last state before a drop is the
    one its final action was chosen in)."""
    recorder = _RiskRecorder(agent)
    episodes, _, _ = policy_episodes(recorder, env_id, n_episodes, eval_seed)
    rows, start = [], 0
    for i, episode in enumerate(episodes):
        risk = np.asarray(recorder.risk[start : start + episode.length])
        start += episode.length
        flagged = np.flatnonzero(risk > threshold)
        rows.append({
            "episode": i,
            "length": episode.length,
            "dropped": bool(episode.dropped),
            "reward": episode.total_reward,
            "mean_final_score": episode.mean_final_score,
            "rotation_progress": episode.rotation_progress,
            "first_flagged_step": int(flagged[0]) if flagged.size else -1,
            "flagged_steps": int(flagged.size),
            "max_risk": float(risk.max()),
        })  # fmt: skip
    return rows


class _RecoveryRecorder:
    """The agent as a policy that, at chosen steps of its episode, scores candidate
    sequences with its model and with the simulator from the env's exact state."""

    def __init__(self, agent: PTLAgent, env: Any, steps: set[int], n_candidates: int,
                 seed: int, threads: int) -> None:  # fmt: skip
        self.agent, self.policy, self.steps = agent, agent.policy, steps
        self.step, self.records = 0, []
        policy = agent.policy
        self.kwargs, self.scoring = policy.evaluation_planner_kwargs(), policy.evaluation_scoring()
        self.sampler = make_planner(policy.planner_name, policy.action_dim, policy.horizon,
                                    n_candidates, seed, **self.kwargs)  # fmt: skip
        self.oracle = GroundTruthPolicy(env, horizon=policy.horizon, n_samples=n_candidates,
                                        n_threads=threads)  # fmt: skip
        self.generator = torch.Generator().manual_seed(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        if self.step in self.steps:
            self.records.append({"step": self.step, **self._score(obs, state, episode_start)})
        self.step += 1
        return self.agent.predict(obs, state=state, episode_start=episode_start,
                                  deterministic=deterministic)  # fmt: skip

    def _score(self, obs: Any, state: Any, episode_start: Any) -> dict[str, float]:
        policy = self.policy
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        mean = warm_start_means(state, episode_start, 1, policy.horizon, policy.action_dim)
        candidates, _ = self.sampler.sample(torch.as_tensor(mean), self.generator)
        true, drops = self.oracle.returns_and_drops(obs_t, candidates)
        scores = policy.predicted_returns(obs_t, candidates, **self.scoring)[0]
        model_drops = predicted_drops(policy.dynamics, policy.reward_fn, obs_t, candidates)
        kappa = float(self.kwargs.get("kappa", 1.0))
        plans = torch.stack([
            torch.einsum("n,nha->ha", mppi_weights(scores.double(), kappa),
                         candidates[0].double()),
            torch.einsum("n,nha->ha", mppi_weights(true[0].double(), kappa),
                         candidates[0].double()),
        ]).float()[None]  # fmt: skip
        _, plan_drops = self.oracle.returns_and_drops(obs_t, plans)
        quality = ranking_quality(scores, true[0], drops[0])
        return {
            "risk": float(policy.drop_risk(obs_t)[0]) if policy.drop_risk is not None
            else float("nan"),
            "true_safe": float((~drops[0]).double().mean()),
            "model_safe": float((~model_drops[-1, :, 0].any(dim=0)).double().mean()),
            "model_top_tenth_drops": quality["top_tenth_drops"],
            "rank_correlation": quality["rank_correlation"],
            "model_plan_drops": float(plan_drops[0, 0]),
            "true_plan_drops": float(plan_drops[0, 1]),
        }  # fmt: skip


def recovery_states(
    agent: PTLAgent,
    env_id: str,
    episodes: list[dict[str, Any]],
    eval_seed: int,
    before: int,
    n_candidates: int,
    threads: int,
) -> list[dict[str, Any]]:
    """One row per state in the last ``before`` steps of each dropped episode of
    :func:`episode_foresight`'s ``episodes``, replayed: the candidates' true and
    predicted safety there (see the module's text). ``steps_before_drop`` k = 1 is the
    state whose action dropped the balls."""
    rows = []
    for episode in episodes:
        if not episode["dropped"]:
            continue
        length = episode["length"]
        steps = set(range(max(0, length - before), length))

        def recorder(env: Any, steps: set[int] = steps, index: int = episode["episode"]):
            return _RecoveryRecorder(agent, env, steps, n_candidates, eval_seed + index, threads)

        replayed, _, policy = policy_episodes(recorder, env_id, 1, eval_seed,
                                              first_episode=episode["episode"])  # fmt: skip
        if replayed[0].length != length:
            raise RuntimeError(f"episode {episode['episode']} replayed with length "
                               f"{replayed[0].length}, not {length}: not reproducible")  # fmt: skip
        for record in policy.records:
            rows.append({"episode": episode["episode"],
                         "steps_before_drop": length - record["step"], **record})  # fmt: skip
    return rows


RECOVERY_MEASURES = ("risk", "true_safe", "model_safe", "model_top_tenth_drops",
                     "rank_correlation", "model_plan_drops", "true_plan_drops")  # fmt: skip


def recovery_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The means of :func:`recovery_states`' measures per k steps before the drop."""
    summary = []
    for k in sorted({row["steps_before_drop"] for row in rows}):
        chosen = [row for row in rows if row["steps_before_drop"] == k]
        summary.append({
            "steps_before_drop": k,
            "states": len(chosen),
            **{m: _mean(np.array([row[m] for row in chosen], dtype=float))
               for m in RECOVERY_MEASURES},
        })  # fmt: skip
    return summary


def episode_summary(rows: list[dict[str, Any]], lead: int = 3) -> dict[str, Any]:
    """The episodes' means (as ``ptl evaluate`` reports them), the drops flagged at least
    ``lead`` steps before their last state, and the safe episodes with a false alarm."""
    dropped = [r for r in rows if r["dropped"]]
    safe = [r for r in rows if not r["dropped"]]
    return {
        "episodes": len(rows),
        "reward": float(np.mean([r["reward"] for r in rows])),
        "mean_final_score": float(np.nanmean([r["mean_final_score"] for r in rows])),
        "drop_free_fraction": len(safe) / len(rows),
        "rotation_progress": float(np.nanmean([r["rotation_progress"] for r in rows])),
        "drops": len(dropped),
        f"drops_flagged_{lead}_steps_ahead": sum(
            0 <= r["first_flagged_step"] <= r["length"] - 1 - lead for r in dropped
        ),
        "safe_episodes_with_a_flag": sum(r["flagged_steps"] > 0 for r in safe),
    }


def _write(rows: list[dict[str, Any]], path: pathlib.Path, title: str) -> None:
    keys = list(rows[0])
    with open(path.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)

    def cell(value: Any) -> str:
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    lines = [f"# {title}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(cell(row[k]) for k in keys) + " |" for row in rows]
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> dict[str, list[dict[str, Any]]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent", type=pathlib.Path, help="agent.zip, or a run folder with one")
    parser.add_argument(
        "--buffer",
        type=pathlib.Path,
        default=None,
        help="its replay buffer (default: replay_buffer.npz beside it)",
    )
    parser.add_argument("--fit-steps", type=int, default=20_000)
    parser.add_argument(
        "--lookahead",
        type=int,
        default=None,
        help="the fitted classifier's lookahead (default: the agent's, 5)",
    )
    parser.add_argument(
        "--refit", action="store_true", help="fit a new classifier even if the agent has one"
    )
    parser.add_argument("--max-steps", type=int, default=8)
    parser.add_argument("--threshold", type=float, default=0.5)
    parser.add_argument("--episodes", type=int, default=0)
    parser.add_argument("--eval-seed", type=int, default=2000)
    parser.add_argument(
        "--plan",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="plan with this setting, as ptl evaluate --plan (repeatable)",
    )
    parser.add_argument(
        "--recovery-states",
        type=int,
        default=0,
        help="with --episodes: replay each dropped episode and score its last K states",
    )
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--env", default="PTL-Baoding-Big-v0")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--output", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    if args.max_steps < 0 or not 0 < args.threshold < 1 or args.episodes < 0:
        parser.error("--max-steps must be >= 0, --threshold in (0, 1), --episodes >= 0")
    if args.recovery_states < 0 or args.candidates < 2:
        parser.error("--recovery-states must be >= 0 and --candidates >= 2")
    if args.recovery_states and not args.episodes:
        parser.error("--recovery-states needs --episodes (the episodes whose drops it replays)")
    try:
        planning = planning_overrides(args.plan)
    except ConfigError as error:
        parser.error(str(error))
    torch.set_num_threads(args.threads)
    path = args.agent / "agent.zip" if args.agent.is_dir() else args.agent
    buffer = args.buffer or path.with_name("replay_buffer.npz")
    agent = PTLAgent.load(path, device="cpu")
    if not buffer.exists():
        parser.error(f"no replay buffer at {buffer} (pass --buffer)")
    agent.load_replay_buffer(buffer)
    fitted = agent.policy.drop_risk is None or args.refit
    if fitted:
        agent.fit_drop_risk(args.fit_steps, lookahead=args.lookahead)
    apply_planning(agent, planning)
    output = args.output or path.with_name("drop_foresight")
    output.mkdir(parents=True, exist_ok=True)
    source = f"{path} ({'a classifier fitted here' if fitted else 'its own classifier'})"
    held_out = held_out_foresight(agent, args.max_steps, args.threshold)
    _write(held_out, output / "foresight", f"Drop foresight on held-out trajectories: {source}")
    print((output / "foresight.md").read_text())
    results = {"held_out": held_out, "episodes": []}
    if args.episodes:
        episodes = episode_foresight(agent, args.env, args.episodes, args.eval_seed,
                                     args.threshold)  # fmt: skip
        _write(episodes, output / "episodes",
               f"Risk of the real states in {args.episodes} episodes (evaluation seed "
               f"{args.eval_seed}, planning {planning or 'the agent'}): {source}")  # fmt: skip
        print((output / "episodes.md").read_text())
        summary = episode_summary(episodes)
        _write([summary], output / "episodes_summary", "Summary of the episodes")
        print((output / "episodes_summary.md").read_text())
        results["episodes"] = episodes
        if args.recovery_states:
            states = recovery_states(agent, args.env, episodes, args.eval_seed,
                                     args.recovery_states, args.candidates,
                                     args.threads)  # fmt: skip
            if not states:
                print("no episode dropped: no drop to replay")
                results["recovery"] = []
                return results
            _write(states, output / "recovery",
                   f"Candidates at the last {args.recovery_states} states before each drop "
                   f"({args.candidates} candidates, model and simulator): {source}")  # fmt: skip
            summary = recovery_summary(states)
            _write(
                summary,
                output / "recovery_summary",
                "Recovery by steps before the drop (means over the replayed states)",
            )
            print((output / "recovery_summary.md").read_text())
            results["recovery"] = states
    return results


if __name__ == "__main__":
    main()
