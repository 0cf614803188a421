"""``ptl demo``: source, PTL and scratch transfer, evaluation, curves and video, end to end."""

from __future__ import annotations

import argparse
import pathlib
import time

from ptl_agents.cli.checks import _at_least
from ptl_agents.cli.evaluate import _print_table
from ptl_agents.cli.options import _config_options, _resolve, _run_options

#: MPC iterations of each demo stage: the quick preset's budget was sized for 15
#: iterations of 100-step rollouts, and counting steps instead let agents that drop
#: early run about 12 times as many trainings.
DEMO_ITERATIONS = 15
DEMO_NOTE = (
    "The quick preset shows the pipeline end to end; it is far too small to reproduce the "
    "paper's numbers (its source agent took 110 GPU-hours). See docs/agent.md for presets."
)

#: The shipped source the demo transfers from, and the shipped transferred agent it shows.
DEMO_SOURCE, DEMO_TARGET = "baoding-big", "baoding-small"


def add_command(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``ptl demo`` and its options to ``sub``, with ``common``'s (``--debug``)."""
    demo = sub.add_parser(
        "demo", parents=[common], help="the pipeline end to end on the quick preset"
    )
    demo.add_argument("--output", type=pathlib.Path, default=pathlib.Path("outputs/demo"),
                      help="folder for everything the demo writes")  # fmt: skip
    demo.add_argument("--eval-episodes", type=int, default=5, help="evaluation rollouts")
    _run_options(demo)
    _config_options(demo)


def cmd_demo(args: argparse.Namespace) -> None:
    """``ptl demo``: source, PTL and scratch transfer, evaluation, curves, video, end to end."""
    import ptl_gym  # noqa: F401  (registers the env ids)
    from ptl_agents.evaluation import (
        HOLD_POSE_LABEL,
        caption,
        evaluate_agents,
        verdict,
        write_results,
    )
    from ptl_agents.runs import buffer_file, plot_curves, render_video, train_run, transfer_run
    from ptl_agents.tables import members_text, shipped_source_members

    config = _resolve(args)
    _at_least(args, "eval-episodes")
    out = args.output
    source_env, target_env = "PTL-Baoding-Big-v0", "PTL-Baoding-Small-v0"
    start = time.perf_counter()
    iterations = DEMO_ITERATIONS
    shipped, why_not = demo_source(config)
    if shipped is not None:
        print(f"[1/5] the shipped source agent {shipped!r} (trained on {source_env}; "
              f"`ptl pretrained` says how)")  # fmt: skip
        source_agent: str | pathlib.Path = shipped
    else:
        print(f"[1/5] training a source agent on {source_env} (preset {config['preset']}, "
              f"{iterations} iterations; {why_not})")  # fmt: skip
        train_run(source_env, config, out / "source", progress_bar=True,
                  overwrite=args.overwrite, log=print, iterations=iterations)  # fmt: skip
        source_agent = out / "source" / "agent.zip"
    runs = {}
    for step, (name, method, selection) in enumerate(
        (("ptl", "ptl", "priority"), ("scratch", "scratch", "none")), start=2
    ):
        print(f"[{step}/5] {name} on {target_env}, same target budget "
              f"({iterations} iterations)")  # fmt: skip
        buffer = None  # a shipped agent's buffer comes with its name
        if shipped is None and selection != "none":
            buffer = buffer_file(out / "source")
        # PTL on the shipped source's first run, as the transfer tables: 6 columns, not 12
        members = shipped_source_members(shipped, method)
        runs[name] = transfer_run(source_agent, target_env, config, out / name,
                                  method=method, selection=selection, source_buffer=buffer,
                                  progress_bar=True, overwrite=args.overwrite,
                                  log=print, iterations=iterations,
                                  source_members=members)  # fmt: skip
    print("[4/5] evaluating both beside the hold pose, the source zero-shot and the shipped "
          f"{DEMO_TARGET!r} (if any)")  # fmt: skip
    from ptl_agents.pretrained import pretrained_files, read_registry

    rows = []
    for name, agent in runs.items():
        rows += evaluate_agents([agent], target_env, args.eval_episodes, label=name,
                                include_hold_pose=name == "scratch", progress_bar=True)  # fmt: skip
    shown = {"source zero-shot": pretrained_files(shipped)["agent"] if shipped else source_agent}
    if DEMO_TARGET in read_registry():
        shown[f"shipped {DEMO_TARGET}"] = pretrained_files(DEMO_TARGET)["agent"]
    for label, path in shown.items():
        rows += evaluate_agents([path], target_env, args.eval_episodes, label=label,
                                include_hold_pose=False, progress_bar=True)  # fmt: skip
    origin = f"the shipped agent {shipped!r}" if shipped else f"trained here on {source_env}"
    first_run = shipped_source_members(shipped, "ptl")
    if first_run is not None:
        origin += f" (PTL on its first run's {members_text(first_run)}; zero-shot: all its members)"
    details = (f"Preset {config['preset']}, {iterations} iterations per run, seed "
               f"{config['seed']}; source: {origin}.")  # fmt: skip
    write_results(rows, out, "results", caption(rows, target_env, details))
    hold = next(r for r in rows if r["label"] == HOLD_POSE_LABEL)
    plot_curves({name: out / name for name in runs}, out / "curves.png",
                references={"hold pose": hold})  # fmt: skip
    # The shipped transferred agent is the one that learned the task; the live run's few
    # iterations show the pipeline, and mostly drop the balls.
    filmed, filmed_name = runs["ptl"], "ptl"
    if f"shipped {DEMO_TARGET}" in shown:
        filmed, filmed_name = shown[f"shipped {DEMO_TARGET}"], DEMO_TARGET
    print(f"[5/5] rendering the transferred agent ({filmed_name})")
    video = out / f"{filmed_name}.mp4"
    frames = render_video(filmed, target_env, video, steps=100, progress_bar=True)
    if frames < 101:  # the episode ended early: the balls dropped
        early = out / f"{filmed_name}-dropped-at-step-{frames - 1}.mp4"
        video.replace(early)
        video = early
    _print_table(rows)
    print()
    for line in verdict(rows):
        print(line)
    minutes = (time.perf_counter() - start) / 60
    print(f"\ndone in {minutes:.1f} min. Everything is in {out}/:")
    print(f"  results.md, results.csv   the table (reward, score, success rates, drop-free, "
          f"rotation) with its caption\n  curves.png                training-rollout reward, "
          f"score and drop-free fraction per iteration, hold pose dashed\n"
          f"  {video.name:<25} the transferred agent ({filmed_name}) on {target_env}\n"
          f"  {'' if shipped else 'source/, '}ptl/, scratch/   runs (agent.zip, config.yaml, "
          f"progress.csv, "
          f"TensorBoard: tensorboard --logdir {out})")  # fmt: skip
    print(DEMO_NOTE)


def demo_source(config: dict) -> tuple[str | None, str]:
    """The shipped source the demo transfers from (or None) and, if None, why.

    A transfer takes the source's network whatever the preset's (the scratch
    baseline keeps the preset's), so any registered ``DEMO_SOURCE`` serves.
    """
    from ptl_agents.pretrained import read_registry

    del config
    if DEMO_SOURCE not in read_registry():
        return None, f"no shipped {DEMO_SOURCE!r} agent"
    return DEMO_SOURCE, ""
