"""The paper's Table I as a plan of jobs and a results page: which job configs a cell needs, and what it gave.

Everything here is a pure function of arguments and already-loaded rows, so that the page can be rendered (and
tested) from stored jobs and evaluations without training anything; `vmc experiment table1` queues and runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ml.policies.representation_configs import representation_of

TASKS = ("reach_t", "reach_tr", "push_box", "push_plate")
METHODS = ("gt_3d", "gt_2d", "dd_2d", "dd_3d", "ae", "e2e")
# Methods that never look at a camera image (gt_3d, gt_2d): their demonstrations need not be rendered.
IMAGE_FREE = frozenset(m for m in METHODS if not representation_of(m).uses_camera_images)
# The paper (Florence et al., RA-L 2019), "Simulation tasks": push box needs an LSTM (a dynamic expert), an
# MLP suffices elsewhere.
PAPER_POLICY = {"push_box": "lstm"}
DEFAULT_POLICY = "mlp"
# The held-out loss keeps two demonstrations out of training; a run on fewer keeps at least one for training.
HELD_OUT = 2


@dataclass(frozen=True)
class TaskRecipe:
    """How a task's cells record and train by default: the settings its ground-truth gate was met with
    (docs/results/2026-12-18-push-tasks-imitable.md, 2026-12-24-push-plate-resting-expert-600-demonstrations.md).
    `cpu_policy` applies over the cpu preset only; the paper preset keeps the paper's schedules."""

    demos: int = 50
    to_time_limit: bool = False  # record each demonstration to the time limit, not only until the expert is done
    held_out: int = HELD_OUT
    cpu_policy: Mapping[str, Any] = field(default_factory=dict)
    cpu_descriptor_keypoints: Mapping[str, Any] = field(default_factory=dict)  # over dd_2d / dd_3d's fields


RECIPES: dict[str, TaskRecipe] = {
    # The LSTM unrolls 50-frame windows: optimizing the descriptor set through them ran at 0.4 steps/s on this
    # 2-core CPU (30k steps: about a day), a fixed set's keypoints are computed once per frame (76 steps/s);
    # dd_2d with the fixed set 94 % (docs/results/2026-12-24-table1-push-box.md).
    "push_box": TaskRecipe(
        cpu_policy={"steps": 30_000, "lr_decay_every": 10_000}, cpu_descriptor_keypoints={"descriptor_mode": "fixed"}
    ),
    # A fixed set 81.3 % pooled over three seeds against the optimized set's 56 % on the same descriptors (seed 0;
    # 71.3 % pooled on earlier ones): optimizing the set moves the keypoints the policy is learning to read; dd_3d
    # with it 84 % (seed 0) (docs/results/2026-12-25-reach-tr-sharpest-descriptors.md). The preset's 2 x 128 MLP
    # with dropout, 20k steps, ends short of the goal toward the demonstrations' middle (every translation failure);
    # 2 x 512 without dropout for 60k steps: dd_2d 86.7 % pooled over three seeds against 78 % for seed 0, the
    # failures left the yaw's (docs/results/2026-12-25-reach-tr-where-dd-2d-leaves-the-goal.md). On 200
    # demonstrations in one run: gt_2d 100 %, dd_2d 88 %, dd_3d 98 %, dd_2d's misses still the yaw
    # (docs/results/2026-12-25-table1-reach-tr-dd-3d-200-demonstrations.md).
    "reach_tr": TaskRecipe(
        cpu_policy={"mlp_hidden": 512, "mlp_dropout": 0.0, "steps": 60_000, "lr_decay_every": 15_000},
        cpu_descriptor_keypoints={"descriptor_mode": "fixed"},
    ),
    "push_plate": TaskRecipe(
        demos=600,
        to_time_limit=True,
        held_out=30,
        cpu_policy={"mlp_hidden": 512, "mlp_dropout": 0.0, "steps": 75_000, "lr_decay_every": 15_000},
    ),
}


STEPS_BY_RECIPE = "each task's recipe, else the preset's (the runs below list them)"


def recipe(task: str) -> TaskRecipe:
    """`task`'s recipe (the defaults: 50 demonstrations until done, the preset's policy settings)."""
    return RECIPES.get(task, TaskRecipe())


# Florence et al. 2019 (RA-L), Table I (success %, simulation); None where the paper reports no number.
PAPER_TABLE1: dict[str, dict[str, float | None]] = {
    "gt_3d": {"reach_t": 100.0, "reach_tr": 100.0, "push_box": 100.0, "push_plate": 90.5},
    "gt_2d": {"reach_t": 94.1, "reach_tr": 95.6, "push_box": 100.0, "push_plate": 92.0},
    "ae": {"reach_t": 8.1, "reach_tr": 61.1, "push_box": 31.0, "push_plate": 53.0},  # "Autoencoder, frozen"
    "e2e": {"reach_t": 43.0, "reach_tr": 32.2, "push_box": 100.0, "push_plate": 5.5},
    "dd_2d": {"reach_t": 94.1, "reach_tr": 97.8, "push_box": 100.0, "push_plate": 87.0},
    "dd_3d": {"reach_t": 100.0, "reach_tr": 100.0, "push_box": None, "push_plate": 98.0},
}
METHOD_LABELS = {
    "gt_3d": "GT 3D points",
    "gt_2d": "GT 2D image coords",
    "dd_2d": "DD 2D",
    "dd_3d": "DD 3D (RGB-D)",
    "ae": "Autoencoder, frozen",
    "e2e": "End-to-end",
}
TASK_LABELS = {"reach_t": "Reach T", "reach_tr": "Reach T+R", "push_box": "Push box", "push_plate": "Push plate"}


def parse_names(value: str | None, known: Sequence[str], flag: str) -> list[str]:
    """`a,b` -> ["a", "b"] (all of `known` when empty); an unknown name is an error naming the flag."""
    from server.errors import InvalidInputError

    names = [n.strip() for n in (value or "").split(",") if n.strip()] or list(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise InvalidInputError(flag, f"unknown {unknown}; choose from {','.join(known)}")
    return list(dict.fromkeys(names))  # in the order given, each once


def needs_descriptors(method: str) -> bool:
    """Whether `method`'s representation needs a trained descriptor network (a train_descriptors job)."""
    from ml.policies.representation_configs import representation_of

    return representation_of(method).needs_descriptors


def policy_kind(task: str) -> str:
    """The paper's policy type for `task`."""
    return PAPER_POLICY.get(task, DEFAULT_POLICY)


def demos_config(task: str, methods: Sequence[str], preset: str, demos: int | None, demo_seed: int) -> dict[str, Any]:
    """The task's generate_demos config (`demos` None: its recipe's count): rendered only when some method looks at
    images."""
    from sim.scenario import POLICY_RESOLUTION

    render = any(m not in IMAGE_FREE for m in methods)
    cooked = recipe(task)
    episodes = cooked.demos if demos is None else demos
    config: dict[str, Any] = {"task": task, "episodes": episodes, "split": "train", "seed": demo_seed, "render": render}
    if cooked.to_time_limit:
        config["to_time_limit"] = True
    if render and preset == "cpu":
        config["resolution"] = list(POLICY_RESOLUTION)  # the cpu presets' image size
    return config


def descriptor_config(task: str, preset: str, demos_job_id: int) -> dict[str, Any]:
    """The task's train_descriptors config, shared by its dd_* cells."""
    return {"task": task, "preset": preset, "demos_job_id": demos_job_id}


def policy_config(
    task: str,
    method: str,
    preset: str,
    seed: int,
    steps: int | None,
    demos: int | None,
    demos_job_id: int,
    descriptor_job_id: int | None,
) -> dict[str, Any]:
    """One cell's train_policy config with the paper's policy type and the task's recipe (`steps` over it)."""
    cooked = recipe(task)
    episodes = cooked.demos if demos is None else demos
    representation: str | dict[str, Any] = method
    if needs_descriptors(method) and preset == "cpu" and cooked.cpu_descriptor_keypoints:
        representation = {"kind": method, **cooked.cpu_descriptor_keypoints}
    config: dict[str, Any] = {
        "task": task,
        "representation": representation,
        "policy": policy_kind(task),
        "preset": preset,
        "seed": seed,
        "demos_job_id": demos_job_id,
        "held_out_episodes": max(0, min(cooked.held_out, episodes - 1)),
        **(cooked.cpu_policy if preset == "cpu" else {}),
    }
    if steps is not None:
        config["steps"] = steps
    if needs_descriptors(method):
        if isinstance(representation, dict):
            representation["descriptor_job_id"] = descriptor_job_id  # the nested form holds its own fields
        else:
            config["descriptor_job_id"] = descriptor_job_id
    return config


def evaluate_config(policy_job_id: int, rollouts: int, test_seed: int, shards: int) -> dict[str, Any]:
    """One cell's evaluate config on the test configurations of `test_seed`."""
    return {"policy_job_id": policy_job_id, "rollouts": rollouts, "seed": test_seed, "shards": shards}


@dataclass
class CellRun:
    """What one (task, method, seed) cell gave, read from its jobs and its evaluation."""

    task: str
    method: str
    seed: int
    policy_job_id: int
    evaluate_job_id: int
    demos: int | None = None
    steps: int | None = None
    evaluation_id: int | None = None
    successes: int = 0
    rollouts: int = 0
    success_rate: float | None = None
    success_map_artifact_id: int | None = None
    errors: list[str] = field(default_factory=list)


def cell_run(
    task: str,
    method: str,
    seed: int,
    demos_job: Any,
    policy_job: Any,
    evaluate_job: Any,
    evaluation: Any | None,
    evaluation_jobs: Sequence[Any] = (),
) -> CellRun:
    """A cell from its rows (jobs and evaluation as stored, or anything with the same attributes)."""
    demos_result = demos_job.result or {}
    policy_result = policy_job.result or {}
    run = CellRun(
        task,
        method,
        seed,
        policy_job.id,
        evaluate_job.id,
        demos=demos_result.get("episodes", (demos_job.config or {}).get("episodes")),
        steps=policy_result.get("steps", (policy_job.config or {}).get("steps")),
        errors=[
            f"job {j.id} ({j.kind}): {(j.error or str(j.status)).splitlines()[0][:160]}"
            for j in (demos_job, policy_job, evaluate_job, *evaluation_jobs)
            if _status(j) != "succeeded"
        ],
    )
    if evaluation is not None:
        config = evaluation.config or {}
        run.evaluation_id = evaluation.id
        run.successes = int(evaluation.success_count or 0)
        run.rollouts = int(evaluation.rollout_count or 0)
        run.success_rate = evaluation.success_rate
        run.success_map_artifact_id = config.get("success_map_png_artifact_id")
    return run


def _status(job: Any) -> str:
    status = job.status
    return str(getattr(status, "value", status))


@dataclass(frozen=True)
class Pooled:
    """One table cell: its seeds' rollouts pooled."""

    successes: int
    rollouts: int
    ci95: tuple[float, float] | None
    runs: list[CellRun]

    @property
    def rate(self) -> float | None:
        return self.successes / self.rollouts if self.rollouts else None


def pool(runs: Sequence[CellRun]) -> Pooled:
    """Pool the finished seeds of one (task, method) cell, with a 95 % Wilson interval over all their rollouts."""
    from ml.evaluation.intervals import wilson_interval

    done = [r for r in runs if r.success_rate is not None]
    successes, rollouts = sum(r.successes for r in done), sum(r.rollouts for r in done)
    ci = wilson_interval(successes, rollouts) if rollouts else None
    return Pooled(successes, rollouts, ci, list(runs))


def artifact_link(artifact_id: int) -> str:
    """The API route that serves an artifact's file."""
    return f"/api/v1/artifacts/{artifact_id}/download"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def table_cell(pooled: Pooled | None, paper: float | None) -> str:
    """`ours % [low-high] · N demos · map(s) · paper %` for one Markdown table cell."""
    paper_text = "paper -" if paper is None else f"paper {paper:.1f}"
    if pooled is None:
        return f"not run · {paper_text}"
    if pooled.rate is None:
        return f"**failed** · {paper_text}"
    assert pooled.ci95 is not None
    demos = sorted({r.demos for r in pooled.runs if r.demos is not None})
    maps = [
        f"[map s{r.seed}]({artifact_link(r.success_map_artifact_id)})"
        for r in pooled.runs
        if r.success_map_artifact_id is not None
    ]
    parts = [
        f"**{_pct(pooled.rate)}** [{_pct(pooled.ci95[0])}-{_pct(pooled.ci95[1])}]",
        f"{pooled.successes}/{pooled.rollouts}",
        f"{','.join(str(d) for d in demos) or '?'} demos",
        *maps,
        paper_text,
    ]
    return " · ".join(parts)


def table_markdown(runs: Sequence[CellRun], tasks: Sequence[str], methods: Sequence[str]) -> str:
    """The paper's layout: one row per method, one column per task, ours beside the paper's number."""
    by_cell: dict[tuple[str, str], list[CellRun]] = {}
    for r in runs:
        by_cell.setdefault((r.task, r.method), []).append(r)
    header = "| method | " + " | ".join(f"{TASK_LABELS.get(t, t)} (`{t}`)" for t in tasks) + " |"
    lines = [header, "|---|" + "---|" * len(tasks)]
    for method in methods:
        cells = []
        for task in tasks:
            found = by_cell.get((task, method))
            cells.append(table_cell(pool(found) if found else None, PAPER_TABLE1.get(method, {}).get(task)))
        lines.append(f"| {METHOD_LABELS.get(method, method)} (`{method}`) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_markdown(runs: Sequence[CellRun]) -> str:
    """Every (task, method, seed) run with its jobs, so that each number can be traced to its rows."""
    lines = [
        "| task | method | policy | seed | demos | steps | success | train_policy job | evaluate job | evaluation |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        success = "-" if r.success_rate is None else f"{r.successes}/{r.rollouts} ({_pct(r.success_rate)} %)"
        lines.append(
            f"| {r.task} | {r.method} | {policy_kind(r.task)} | {r.seed} | {r.demos if r.demos is not None else '-'} "
            f"| {r.steps if r.steps is not None else '-'} | {success} | {r.policy_job_id} | {r.evaluate_job_id} "
            f"| {r.evaluation_id if r.evaluation_id is not None else '-'} |"
        )
    return "\n".join(lines)


def render_page(runs: Sequence[CellRun], tasks: Sequence[str], methods: Sequence[str], meta: Mapping[str, Any]) -> str:
    """The results page: the table, how it was made (command, commit, date, seeds, machine speed) and every run."""
    failures = [f"- {r.task} / {r.method} / seed {r.seed}: {e}" for r in runs for e in r.errors]
    reference = meta.get("machine_reference_ms") or {}
    lines = [
        f"# Table I: {', '.join(methods)} on {', '.join(tasks)} ({meta.get('date', 'undated')})",
        "",
        "Success % over the test configurations with the task's disturbances, policy seeds pooled, 95 % Wilson "
        "interval in brackets, then successes/rollouts, demonstrations, each seed's success map and the paper's "
        "Table I number (Florence, Manuelli, Tedrake, RA-L 2019).",
        "",
        table_markdown(runs, tasks, methods),
        "",
        "## How it was made",
        "",
        f"- command: `{meta.get('command', '')}`",
        f"- commit: `{meta.get('commit', 'unknown')}`",
        f"- date: {meta.get('date', 'unknown')}",
        f"- preset: {meta.get('preset', '-')}; policy steps: {meta.get('steps') or STEPS_BY_RECIPE}",
        f"- demonstration seed: {meta.get('demo_seed')} (episode i uses seed + i); policy seeds: "
        f"{', '.join(str(s) for s in meta.get('seeds', []))}",
        f"- test seed: {meta.get('test_seed')} (test configuration i and its pushes use seed + i); "
        f"rollouts per run: {meta.get('rollouts')}",
        f"- machine_reference_ms: {reference.get('start', '-')} at start, {reference.get('end', '-')} at end "
        "(server/bench/machine.py)",
        "",
        "## Runs",
        "",
        runs_markdown(runs),
    ]
    if failures:
        lines += ["", "## Failed jobs", "", *failures]
    return "\n".join(lines) + "\n"
