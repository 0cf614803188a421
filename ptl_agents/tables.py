"""The paper's Tables I-IV as data, and how a preset scales their rows.

Each :class:`Experiment` is one table: its source and target tasks and its rows
(:class:`Row`: method, selection, MPC iterations and the paper's numbers).
:func:`scaled` gives a row's iterations under a preset; an equal-budget preset
(:data:`EQUAL_ITERATIONS`) gives every row the same, and a table then starts from the
shipped agent :data:`SHIPPED_SOURCES` names. Running a table is
:mod:`ptl_agents.experiments`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

#: Iterations of the paper's rows are multiplied by this per preset (at least 1).
#: The cpu variants scale as cpu does.
ITERATION_SCALE = {"paper": 1.0, "cpu": 0.1, "cpu_cube": 0.1, "cpu_float32": 0.1,
                   "cpu_competence": 0.1, "cpu_cube_competence": 0.1, "quick": 0.02,
                   "tiny": 0.01}  # fmt: skip
#: Presets under which every row gets the same MPC iterations, so the same target
#: budget of steps (the paper gives scratch 6x the transfer rows' iterations).
EQUAL_ITERATIONS = {"cpu_transfer": 5}
#: Presets under which every row trains for wall minutes instead of iterations, keeps a
#: snapshot every ``snapshot_minutes`` and is judged afterwards by its snapshots on
#: ``episodes`` held-out episodes (``eval_seed``): time to competence, the paper's
#: headline. A config's own ``minutes`` or ``snapshot_minutes`` replace these. A row's
#: seeds are also scored in pooled pairs at every ``pooled_every``-th snapshot, and at
#: the snapshots between that its time to competence depends on (a pooled progressive
#: agent plans with twice the columns, so its scoring costs twice as much).
_TO_COMPETENCE = {"minutes": 120.0, "snapshot_minutes": 10.0, "episodes": 20, "eval_seed": 2000,
                  "pooled_every": 2}  # fmt: skip
WALL_CLOCK_PROTOCOL = {"cpu_competence": _TO_COMPETENCE, "cpu_cube_competence": _TO_COMPETENCE}
#: The task (:func:`ptl_agents.competence.task_of`) each wall-clock preset's recipe was
#: made for: a table of the other task is refused under it.
WALL_CLOCK_TASK = {"cpu_competence": "baoding", "cpu_cube_competence": "cube"}
#: The shipped source agent (:mod:`ptl_agents.pretrained`) a table starts from under
#: an equal-budget or wall-clock preset, instead of training its own source.
SHIPPED_SOURCES = {"PTL-Baoding-Big-v0": "baoding-big", "PTL-Cube-Big-v0": "cube-big"}
#: The members of a shipped source a table's target is built on: each pools two runs of
#: 3 members, and a progressive target over all 6 plans and trains with 12 columns,
#: about five times slower per env step on Baoding-Small; members 0-2 are the first
#: run's, bit for bit, the source the transfer tables to competence measured.
SHIPPED_SOURCE_MEMBERS = {"baoding-big": (0, 1, 2), "cube-big": (0, 1, 2)}


def shipped_source_members(source: str | None, method: str) -> tuple[int, ...] | None:
    """The members of ``source`` a ``method`` target is built on: a shipped pooled
    source's first run (:data:`SHIPPED_SOURCE_MEMBERS`), all members (None) of any other
    source, and None for scratch, which builds its own network."""
    if source is None or method == "scratch":
        return None
    return SHIPPED_SOURCE_MEMBERS.get(source)


def members_text(members: Sequence[int]) -> str:
    """How the source members a target is built on read: ``"members 0,1,2"``."""
    return "members " + ",".join(map(str, members))


def source_label(source: str, members: Sequence[int] | None) -> str:
    """A source and the members a target is built on, as cells and logs name them:
    ``"baoding-big members 0,1,2"``, or the source alone for all its members."""
    return source if members is None else f"{source} {members_text(members)}"


PAPER_COLUMNS = ("reward", "score", "sr_reward_pct", "sr_score_pct", "hours", "datapoints")


@dataclass(frozen=True)
class Row:
    """One row of a table: how the target model is built and trained, and the paper's numbers."""

    label: str
    method: str
    selection: str
    iterations: int
    #: The paper's reward, score, SR_reward (%), SR_score (%), hours, datapoints.
    paper: tuple[str, str, float, float, float, int] | None = None


@dataclass(frozen=True)
class Experiment:
    """A table: the source task, the target task, the rows."""

    name: str
    title: str
    source_env: str
    target_env: str
    source_iterations: int
    rows: tuple[Row, ...] = field(default_factory=tuple)


BAODING_BIG, BAODING_SMALL = "PTL-Baoding-Big-v0", "PTL-Baoding-Small-v0"
EXPERIMENTS: dict[str, Experiment] = {
    "table1": Experiment("table1", "Baoding: two big balls to two small balls", BAODING_BIG,
                         BAODING_SMALL, 560, (
        Row("scratch", "scratch", "none", 300, ("-124.883 ± 65.948", "-0.062 ± 0.002", 76.7, 3.0, 31, 914034)),  # noqa: E501
        Row("finetune (no source data)", "finetune", "none", 50, ("-142.851 ± 30.345", "-0.064 ± 0.005", 73.3, 7.0, 2.7, 285046)),  # noqa: E501
        Row("finetune", "finetune", "priority", 50, ("-29.553 ± 5.078", "-0.023 ± 0.001", 95.0, 61.5, 3.5, 177664)),  # noqa: E501
        Row("pnn", "pnn", "priority", 50, ("-9.800 ± 6.112", "-0.015 ± 0.005", 98.8, 82.0, 4.4, 389001)),  # noqa: E501
        Row("pnn_v1", "pnn_v1", "priority", 50, ("-15.822 ± 10.152", "-0.013 ± 0.003", 97.6, 86.8, 4.1, 395945)),  # noqa: E501
        Row("ptl", "ptl", "priority", 50, ("-7.456 ± 2.035", "-0.010 ± 0.001", 99.2, 92.8, 4.7, 189797)),  # noqa: E501
    )),
    "table2": Experiment("table2", "Baoding: two big balls to one big and one small ball",
                         BAODING_BIG, "PTL-Baoding-BigSmall-v0", 560, (
        Row("scratch", "scratch", "none", 300, ("-117.527", "-0.064", 78.0, 1.0, 10, 747097)),
        Row("finetune", "finetune", "priority", 100, ("-61.926 ± 41.780", "-0.027 ± 0.006", 88.6, 64.8, 3.1, 735030)),  # noqa: E501
        Row("ptl", "ptl", "priority", 100, ("-31.160 ± 16.227", "-0.024 ± 0.005", 94.6, 65.8, 3.0, 751592)),  # noqa: E501
    )),
    "table3": Experiment("table3", "Cube: big cube to small cube", "PTL-Cube-Big-v0",
                         "PTL-Cube-Small-v0", 590, (
        Row("scratch 300", "scratch", "none", 300, ("-315.633 ± 47.151", "-0.390 ± 0.034", 68.6, 69.0, 6.5, 623944)),  # noqa: E501
        Row("scratch 600", "scratch", "none", 600, ("-290.449 ± 29.549", "-0.317 ± 0.029", 76.2, 76.0, 19.3, 1266063)),  # noqa: E501
        Row("finetune", "finetune", "priority", 100, ("-327.020 ± 45.184", "-0.388 ± 0.049", 71.6, 69.4, 9, 935888)),  # noqa: E501
        Row("ptl (no source data)", "ptl", "none", 100, ("-281.960 ± 31.900", "-0.291 ± 0.036", 78.0, 78.0, 19.3, 613799)),  # noqa: E501
        Row("ptl", "ptl", "priority", 100, ("-273.641 ± 30.018", "-0.301 ± 0.060", 78.2, 77.8, 12.5, 1286745)),  # noqa: E501
    )),
    "table4": Experiment("table4", "Selection ablation, Baoding big to small balls",
                         BAODING_BIG, BAODING_SMALL, 560, (
        Row("finetune, none", "finetune", "none", 50, ("-142.851 ± 30.345", "-0.064 ± 0.005", 73.3, 7.0, 2.7, 285046)),  # noqa: E501
        Row("finetune, uniform", "finetune", "uniform", 50, ("-36.260 ± 18.789", "-0.019 ± 0.003", 93.6, 73.8, 3.5, 175366)),  # noqa: E501
        Row("finetune, priority", "finetune", "priority", 50, ("-29.553 ± 5.078", "-0.023 ± 0.001", 95.0, 61.5, 3.5, 177664)),  # noqa: E501
        Row("ptl, none", "ptl", "none", 50, ("-17.819 ± 4.456", "-0.019 ± 0.006", 97.25, 73.5, 20.3, 624110)),  # noqa: E501
        Row("ptl, uniform", "ptl", "uniform", 50, ("-26.043 ± 17.233", "-0.014 ± 0.003", 95.0, 85.0, 4.3, 185982)),  # noqa: E501
        Row("ptl, priority", "ptl", "priority", 50, ("-7.456 ± 2.035", "-0.010 ± 0.001", 99.2, 92.8, 4.7, 189797)),  # noqa: E501
    )),
}  # fmt: skip


def wall_clock(config: dict) -> dict | None:
    """The wall-clock protocol of a resolved config (its own minutes first), or None."""
    protocol = WALL_CLOCK_PROTOCOL.get(config.get("preset", ""))
    if protocol is None:
        return None
    own = {k: config[k] for k in ("minutes", "snapshot_minutes") if config.get(k)}
    return {**protocol, **own}


def scaled(iterations: int, preset: str, every_row: int | None = None) -> int:
    """A row's iteration count under a preset (``every_row``: the same for all rows)."""
    if every_row is not None:
        return every_row
    if preset in EQUAL_ITERATIONS:
        return EQUAL_ITERATIONS[preset]
    return max(1, round(iterations * ITERATION_SCALE.get(preset, 1.0)))
