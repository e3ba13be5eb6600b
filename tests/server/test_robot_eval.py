"""`vmc eval --robot lcm`: a trained image policy on the real station over LCM, against the simulated drivers in this
process (`memq://`), the operator's answers scripted. Labelled episodes become an evaluation's rollouts as they end
(recorded without ground truth); `q` stops and keeps what ran; Ctrl-C ends one episode; a stale status ends one as a
fault and re-arming goes on; a ground-truth policy, or one whose camera the station lacks, is refused before any
command."""

from __future__ import annotations

import json
import os
import shutil
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from ml.evaluation.robot_rollouts import RobotRefusal
from server.cli.robot_eval import Operator, evaluate_on_robot
from server.db.engine import Database
from server.db.models import Episode, EpisodeSource, Evaluation, Job, JobStatus, Rollout
from server.services import artifacts as artifact_service
from server.services.robot_evaluations import RobotEvaluateConfig, suggested_starts
from server.settings import Settings
from sim.episode_reader import EpisodeReader
from sim.lcm.station import LcmStation
from sim.recorder import GROUND_TRUTH
from sim.scenario import Scenario, scenario_for_task
from sim.simulation import CameraFrame
from sim.station import CameraSpec, camera_spec
from tests.lcm_rig import Rig
from tests.vmc_in_process import vmc

pytestmark = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the robot's path, not SQL

TASK = "reach_tr"
RESOLUTION = (64, 48)
TIME_LIMIT_S = 0.5  # 5 policy steps at 10 Hz


@dataclass(frozen=True)
class Trained:
    e2e: Path  # an image policy (end-to-end feature points)
    gt_2d: Path  # a ground-truth policy
    frames: dict[str, CameraFrame]  # a recorded frame of each camera, what the station's cameras show
    cameras: list[CameraSpec]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    """Two short expert demonstrations at 64 x 48 and two policies trained on them for a few steps (seconds)."""
    from ml.policies.config import PolicyTrainingConfig
    from ml.policies.training import train_policy
    from sim.episodes import run_episode
    from sim.experts import expert_for
    from sim.simulation import StationSim
    from sim.task_runtime import configurations

    folder = tmp_path_factory.mktemp("robot_eval")
    scenario = _short(scenario_for_task(TASK).with_resolution(*RESOLUTION), 0.6)
    sim = StationSim(scenario)
    expert = expert_for(scenario.task, scenario.object_nominal_W)
    paths = []
    for i, config in enumerate(configurations(scenario.task, "train", 0, 2)):
        run_episode(sim, config, expert, seed=i, record_to=folder / f"demo_{i}.zarr", stop_when_done=False)
        paths.append(folder / f"demo_{i}.zarr")
    policies = {}
    for kind in ("e2e", "gt_2d"):
        cfg = PolicyTrainingConfig(
            task=TASK, representation=kind, steps=3, batch_size=4, held_out_episodes=0, device="cpu"
        )
        policies[kind] = Path(train_policy(cfg, paths, [], folder / kind)["model_path"])
    reader = EpisodeReader(paths[0])
    frames = {
        c.name: CameraFrame(
            reader.array(f"cameras/{c.name}/rgb")[0], reader.array(f"cameras/{c.name}/depth_mm")[0], None
        )
        for c in scenario.cameras
    }
    return Trained(policies["e2e"], policies["gt_2d"], frames, [camera_spec(c) for c in scenario.cameras])


def _short(scenario: Scenario, time_limit_s: float) -> Scenario:
    return scenario.model_copy(update={"task": scenario.task.model_copy(update={"time_limit_s": time_limit_s})})


@dataclass
class Robot:
    """The simulated drivers (`rig`) as the evaluation opens them: the cameras show the recorded frames with
    `specs`, the task's time limit shortened."""

    rig: Rig
    frames: dict[str, CameraFrame]
    specs: list[CameraSpec]

    def open(self, scenario: Scenario) -> LcmStation:
        short = _short(scenario, TIME_LIMIT_S)
        return self.rig.station(short, cameras=lambda: dict(self.frames), camera_specs=self.specs)


class Script:
    """The operator's answers in order: a string, or a callable run at that prompt that returns one."""

    def __init__(self, *answers: str | Callable[[], str]) -> None:
        self.answers = list(answers)
        self.prompts: list[str] = []
        self.said: list[str] = []
        self.operator = Operator(self._ask, self.said.append)

    def _ask(self, prompt: str) -> str:
        self.prompts.append(prompt)
        assert self.answers, f"no answer scripted for {prompt!r}"
        answer = self.answers.pop(0)
        return answer() if callable(answer) else answer


def _policy_job(settings: Settings, db: Database, policy: Path) -> int:
    """A succeeded train_policy job with its policy artifact, as the job registers it."""
    import torch

    from ml.policies.config import PolicyTrainingConfig

    config = torch.load(policy, map_location="cpu", weights_only=True)["config"]
    method = PolicyTrainingConfig.model_validate(config).method
    with db.write() as s:
        job = Job(kind="train_policy", config=config, status=JobStatus.succeeded)
        s.add(job)
        s.flush()
        path = settings.data_dir / "jobs" / str(job.id) / "policy.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(policy, path)
        meta = {"config": config, "method": method, "train_episode_ids": []}
        artifact_service.register(s, settings.data_dir, path, "policy", job_id=job.id, meta=meta)
        return job.id


def _evaluate(settings: Settings, db: Database, drivers: Robot, script: Script, job: int, episodes: int) -> dict:
    config = RobotEvaluateConfig(policy_job_id=job, episodes=episodes)
    return evaluate_on_robot(settings, db, config, script.operator, open_station=drivers.open)["summary"]


def _rollouts(db: Database) -> list[Rollout]:
    with db.read() as s:
        rows = list(s.scalars(select(Rollout).order_by(Rollout.index)))
        s.expunge_all()
    return rows


@pytest.fixture
def drivers(trained: Trained) -> Robot:
    return Robot(Rig(cameras=False), trained.frames, trained.cameras)


def test_two_labelled_episodes_are_an_evaluation_with_their_rollouts_and_recordings(
    settings: Settings, db: Database, trained: Trained, drivers: Robot
) -> None:
    job = _policy_job(settings, db, trained.e2e)
    counted: list[int] = []

    def second_start() -> str:
        with db.read() as s:  # the first episode is stored before the second starts
            counted.extend(e.rollout_count for e in s.scalars(select(Evaluation)))
        drivers.rig.later(30, lambda: os.kill(os.getpid(), signal.SIGINT))  # the operator's Ctrl-C, mid-episode
        return ""

    script = Script("", "y", second_start, "n")
    summary = _evaluate(settings, db, drivers, script, job, episodes=2)

    assert summary["rollouts"] == 2 and summary["successes"] == 1 and summary["status"] == "done"
    assert counted == [1]
    starts = suggested_starts(TASK, 1000, 2)
    x, y = 0.6 + starts[0][1].x, starts[0][1].y
    assert f"x {x:.3f} m, y {y:.3f} m" in script.prompts[0] and "sugar_box" in script.prompts[0]
    assert "(time_limit)" in script.prompts[1] and "(stopped)" in script.prompts[3]
    rows = _rollouts(db)
    assert [r.success for r in rows] == [True, False]
    assert [r.termination for r in rows] == ["time_limit", "stopped"]
    assert [(r.object_x, r.object_y, r.object_yaw_deg) for r in rows] == [(c.x, c.y, c.yaw_deg) for _, c, _ in starts]
    assert all(r.translation_error_m is None and r.rotation_error_deg is None for r in rows)
    with db.read() as s:
        (evaluation,) = s.scalars(select(Evaluation))
        assert evaluation.method == "e2e/mlp" and evaluation.job_id is None
        assert evaluation.rollout_count == 2 and evaluation.success_count == 1 and evaluation.success_rate == 0.5
        config = evaluation.config
        assert config["robot"] == "lcm" and config["episodes"] == 2 and config["policy_job_id"] == job
        assert config["policy_artifact_id"] == evaluation.policy_artifact_id and config["status"] == "done"
        recorded = {e.id: e for e in s.scalars(select(Episode).where(Episode.source == EpisodeSource.policy))}
        assert [recorded[r.episode_id].success for r in rows if r.episode_id is not None] == [True, False]
        stores = [settings.data_dir / recorded[r.episode_id].store_path for r in rows if r.episode_id is not None]
    first, second = (EpisodeReader(p) for p in stores)
    assert len(first) == 5 and 1 <= len(second) < 5  # to the time limit; cut short by Ctrl-C
    assert first.attrs["success"] is True and first.attrs["termination"] == "time_limit"
    assert first.attrs["robot"] == "lcm" and first.attrs["source"] == "rollout"
    assert not any(key.startswith(GROUND_TRUTH) for key in first.keys())  # noqa: SIM118 (the reader's arrays)
    assert first.array("cameras/left/rgb").shape == (5, 48, 64, 3)
    assert first.array("policy/keypoints").shape[0] == 5
    hand = first.array("X_WE")[:, :3, 3]
    assert np.linalg.norm(hand[-1] - hand[0]) > 0.002  # the policy moved the arm, through the driver


def test_q_at_the_second_start_stops_and_keeps_the_first_episode(
    settings: Settings, db: Database, trained: Trained, drivers: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Through `vmc eval --robot lcm` at the terminal (its input scripted, the robot the simulated drivers)."""
    job = _policy_job(settings, db, trained.e2e)
    script = Script("", "maybe", "y", "q")
    monkeypatch.setattr("builtins.input", script._ask)
    monkeypatch.setattr("server.robot_station.open_lcm_station", lambda settings, scenario: drivers.open(scenario))
    ran = vmc(settings, "eval", "--robot", "lcm", "--policy-job", str(job), "--episodes", "3")
    assert ran.returncode == 0, ran.stderr[-2000:]
    printed = json.loads(ran.stdout.strip().splitlines()[-1])
    summary = printed["summary"]
    assert summary["rollouts"] == 1 and summary["successes"] == 1 and summary["status"] == "stopped"
    assert [e["termination"] for e in printed["episodes"]] == ["time_limit"]
    assert "answer y (success) or n (failure)" in ran.stdout  # "maybe" asked again
    assert len(script.prompts) == 4 and script.prompts[3].startswith("episode 2/3: put the sugar_box")
    assert [(r.index, r.success) for r in _rollouts(db)] == [(0, True)]
    with db.read() as s:
        (evaluation,) = s.scalars(select(Evaluation))
        assert evaluation.config["status"] == "stopped" and evaluation.rollout_count == 1


def test_a_stale_status_ends_the_episode_as_a_fault_and_rearming_goes_on(
    settings: Settings, db: Database, trained: Trained, drivers: Robot
) -> None:
    job = _policy_job(settings, db, trained.e2e)

    def start_and_stall() -> str:
        arm = drivers.rig.arm_driver
        drivers.rig.later(30, lambda: arm.stall(0.2) if arm is not None else None)  # a cable pulled mid-episode
        return ""

    def statuses_again() -> str:
        drivers.rig.run(0.3)
        return "y"

    script = Script(start_and_stall, "n", "y", statuses_again, "", "y")
    summary = _evaluate(settings, db, drivers, script, job, episodes=2)

    first, second = _rollouts(db)
    assert first.termination.startswith("fault: ") and "ms old" in first.termination and not first.success
    assert second.termination == "time_limit" and second.success
    assert summary["rollouts"] == 2 and summary["status"] == "done"
    assert any(p.startswith("fault: ") and "re-arm" in p for p in script.prompts)
    assert any(m.startswith("cannot re-arm yet") for m in script.said) and "re-armed" in script.said


def test_a_ground_truth_policy_is_refused_before_anything_is_commanded(
    settings: Settings, db: Database, trained: Trained, drivers: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    job = _policy_job(settings, db, trained.gt_2d)
    with pytest.raises(RobotRefusal, match="a real robot has no ground truth") as refused:
        _evaluate(settings, db, drivers, Script(), job, episodes=2)
    assert "gt_2d" in str(refused.value) and "e2e" in str(refused.value) and "dd_2d" in str(refused.value)
    # The command line says the same, gives 2 and never opens the robot (here: the simulated drivers).
    monkeypatch.setattr("server.robot_station.open_lcm_station", lambda settings, scenario: drivers.open(scenario))
    ran = vmc(settings, "eval", "--robot", "lcm", "--policy-job", str(job), "--episodes", "2")
    assert ran.returncode == 2 and "no ground truth" in ran.stderr
    assert drivers.rig.opened == 0 and drivers.rig.commands == 0
    with db.read() as s:
        assert list(s.scalars(select(Evaluation))) == []


def test_a_policy_whose_camera_the_station_lacks_is_refused_naming_it(
    settings: Settings, db: Database, trained: Trained
) -> None:
    job = _policy_job(settings, db, trained.e2e)
    right_only = Robot(Rig(cameras=False), trained.frames, [c for c in trained.cameras if c.name == "right"])
    with pytest.raises(RobotRefusal, match=r"camera 'left' \(64x48\): not among the station's cameras") as refused:
        _evaluate(settings, db, right_only, Script(), job, episodes=1)
    assert "the station's cameras: right (64x48)" in str(refused.value)
    small = [CameraSpec(c.name, c.K, c.X_WC, 32, 24) for c in trained.cameras]
    with pytest.raises(RobotRefusal, match="camera 'left' at 64x48: the station's is 32x24"):
        _evaluate(settings, db, Robot(Rig(cameras=False), trained.frames, small), Script(), job, episodes=1)
    assert right_only.rig.commands == 0
    with db.read() as s:
        assert list(s.scalars(select(Evaluation))) == []


def test_the_simulated_evaluation_refuses_the_robots_flags(settings: Settings, db: Database) -> None:
    ran = vmc(settings, "eval", "--policy-job", "1", "--episodes", "2")
    assert ran.returncode == 2 and "--episodes and --lcm-url go with --robot lcm" in ran.stderr
    ran = vmc(settings, "eval", "--robot", "lcm", "--policy-job", "1", "--rollouts", "3")
    assert ran.returncode == 2 and "--rollouts: the simulated evaluation's" in ran.stderr
