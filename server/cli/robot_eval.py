"""`vmc eval --robot lcm`: a trained policy on the real arm, episode by episode, with an operator at the robot.

Not a job: someone must put the object where each episode starts, watch it and say whether it succeeded, so the
episodes run in this process. Before each one the operator is shown where the object goes (the task's test
configuration, as the simulated evaluation would use) and presses Enter (`q` stops, keeping the episodes done);
the policy then runs until the task's time limit or Ctrl-C (which ends that episode only), and the operator labels
it y/n. A station fault ends the episode and asks whether to re-arm and go on. Every labelled episode is a rollout
row at once; a JSON summary is printed at the end.

The prompts go through an `Operator` (an input and an output callable: the terminal, or a script in tests), and the
station through `open_station` (default: `server.robot_station.open_lcm_station`).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any, Literal

from server.cli.common import check_device, config_from, open_db, settings_from
from server.settings import Settings

if TYPE_CHECKING:
    from ml.evaluation.robot_rollouts import RobotEpisode
    from ml.policies.runtime import Policy
    from server.db.engine import Database
    from server.services.robot_evaluations import RobotEvaluateConfig, RobotPolicy
    from sim.robot import Robot
    from sim.scenario import Scenario
    from sim.task_runtime import ObjectConfig

SIM_ONLY = ("rollouts", "shards", "disturbances")  # `vmc eval` fields of the simulated evaluation alone


class Operator:
    """The person at the robot, through `ask` (prints a prompt, returns the answer: `input`) and `say` (`print`)."""

    def __init__(self, ask: Callable[[str], str] | None = None, say: Callable[[str], None] | None = None) -> None:
        self.ask: Callable[[str], str] = ask or input
        self.say: Callable[[str], None] = say or (lambda line: print(line, flush=True))

    def _answer(self, prompt: str) -> str | None:
        """The answer, lower-cased; None when the input ends or is interrupted (Ctrl-C, Ctrl-D)."""
        try:
            return self.ask(prompt).strip().lower()
        except (EOFError, KeyboardInterrupt):
            return None

    def ready(self, index: int, total: int, config: ObjectConfig, scenario: Scenario) -> bool:
        """Whether episode `index` may start (Enter), with the object placed where it is asked; False: stop here."""
        nx, ny, _ = scenario.object_nominal_W
        place = (
            f"episode {index + 1}/{total}: put the {scenario.task.object} at x {nx + config.x:.3f} m, "
            f"y {ny + config.y:.3f} m, yaw {config.yaw_deg:+.1f} deg (robot base frame; {config.x:+.3f}, "
            f"{config.y:+.3f} m from the task's nominal point), then press Enter to run the policy (q: stop here) "
        )
        while True:
            answer = self._answer(place)
            if answer is None or answer == "q":
                return False
            if answer == "":
                return True
            self.say("press Enter to start the episode, or q to stop the evaluation here")

    def label(self, index: int, termination: str) -> bool:
        """The operator's judgement of episode `index`: y (success) or n; anything else asks again."""
        while True:
            answer = self._answer(f"episode {index + 1} ended ({termination}): did it succeed? [y/n] ")
            if answer is None:
                raise KeyboardInterrupt("the episode was not labelled")
            if answer in ("y", "yes", "n", "no"):
                return answer.startswith("y")
            self.say("answer y (success) or n (failure)")

    def rearm(self, robot: Robot, fault: str) -> bool:
        """After a fault: whether to re-arm and go on (y, tried again while it cannot be re-armed yet) or stop."""
        from sim.lcm.iiwa_arm import ArmFault

        while True:
            answer = self._answer(f"{fault}. Make the robot safe: re-arm it and go on with the next episode? [y/n] ")
            if answer is None or answer in ("n", "no"):
                return False
            if answer not in ("y", "yes"):
                self.say("answer y (re-arm and go on) or n (stop the evaluation here)")
                continue
            try:
                robot.rearm()
            except ArmFault as exc:
                self.say(f"cannot re-arm yet: {exc}")
                continue
            self.say("re-armed")
            return True


class CtrlCStops:
    """While inside, the first Ctrl-C asks the running episode to stop after its current step (`requested`) rather
    than raising; `release` (or leaving) puts Ctrl-C back as it was. Outside the main thread it does nothing."""

    def __init__(self) -> None:
        self._stop = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> CtrlCStops:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
            self._installed = True
        return self

    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        self._stop = True
        self.release()  # a second Ctrl-C interrupts as usual

    def requested(self) -> bool:
        return self._stop

    def release(self) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False

    def __exit__(self, *exc: object) -> None:
        self.release()


def evaluate_on_robot(
    settings: Settings,
    db: Database,
    config: RobotEvaluateConfig,
    operator: Operator,
    open_station: Callable[[Scenario], Robot] | None = None,
) -> dict[str, Any]:
    """Run the evaluation `config` describes on the robot `open_station` connects (default: the real one over LCM,
    as the settings say); returns the summary. RobotRefusal, before anything is commanded, for a policy that needs
    ground truth or a camera the station lacks."""
    from ml.evaluation.robot_rollouts import check_policy, check_robot
    from ml.evaluation.rollouts import rollout_scenario
    from ml.policies.runtime import load_policy
    from server.robot_station import open_lcm_station
    from server.services import robot_evaluations as robot_evals

    chosen = robot_evals.resolve_policy(db, settings.data_dir, config)
    policy = load_policy(chosen.path, check_device(config.device, settings), config.precision)
    check_policy(policy)  # before the robot is even connected
    starts = robot_evals.suggested_starts(chosen.task, config.seed, config.episodes)
    scenario = rollout_scenario(policy, chosen.task, disturbances=False)
    robot = open_station(scenario) if open_station is not None else open_lcm_station(settings, scenario)
    try:
        check_robot(robot, policy, starts[0][1])
        evaluation_id = robot_evals.create(db, chosen, config)
        operator.say(f"evaluation {evaluation_id}: {chosen.method} on {chosen.task}, {len(starts)} episodes")
        episodes: list[RobotEpisode] = []
        status: Literal["done", "stopped"] = "stopped"
        try:
            _run_episodes(settings, db, evaluation_id, chosen, config.record, policy, robot, starts, operator, episodes)
            status = "done" if len(episodes) == len(starts) else "stopped"
        except KeyboardInterrupt:  # at a prompt: the operator ends the evaluation there
            operator.say(f"stopped: the {len(episodes)} labelled episode(s) are kept")
        finally:
            summary = robot_evals.finish(db, evaluation_id, status)
    finally:
        robot.close()
    return {"robot": "lcm", "summary": summary, "episodes": [e.as_dict() for e in episodes]}


def _run_episodes(
    settings: Settings,
    db: Database,
    evaluation_id: int,
    chosen: RobotPolicy,
    record: bool,
    policy: Policy,
    robot: Robot,
    starts: list[tuple[int, ObjectConfig, int]],
    operator: Operator,
    done: list[RobotEpisode],
) -> None:
    """The episodes, each stored as it is labelled (into `done` too), until all ran or the operator stops."""
    from ml.evaluation.robot_rollouts import FAULT, recording_attrs, run_robot_episode
    from server.services import robot_evaluations as robot_evals

    attrs = recording_attrs(robot, chosen.path.name, policy)  # the file's name only: viewers see episodes
    i = 0
    while i < len(starts):
        index, start, seed = starts[i]
        if not operator.ready(index, len(starts), start, robot.scenario):
            return
        path = robot_evals.record_path(settings.data_dir, chosen.task, evaluation_id, index) if record else None
        with CtrlCStops() as ctrl_c:

            def label(termination: str, ctrl_c: CtrlCStops = ctrl_c, index: int = index) -> bool:
                ctrl_c.release()
                return operator.label(index, termination)

            episode = run_robot_episode(
                robot,
                policy,
                start,
                index=index,
                seed=seed,
                label=label,
                stop_requested=ctrl_c.requested,
                record_to=path,
                attrs=attrs,
            )
        if episode.ran:
            robot_evals.store_episode(db, evaluation_id, episode)
            done.append(episode)
            successes = sum(e.success for e in done)
            outcome = "success" if episode.success else "failure"
            operator.say(
                f"episode {index + 1}: {outcome} ({episode.termination}, {episode.steps} steps, "
                f"{episode.time_s:.1f} s); {successes}/{len(done)} successes so far"
            )
            i += 1
        else:
            operator.say(f"episode {index + 1} did not start ({episode.termination}): it runs again")
        if episode.termination.startswith(FAULT) and not operator.rearm(robot, episode.termination):
            return


def robot_config(args: argparse.Namespace) -> RobotEvaluateConfig:
    """The robot evaluation's config from `vmc eval`'s flags; the simulation's own flags are refused."""
    from server.cli_flags import EVAL_FLAGS
    from server.services.robot_evaluations import RobotEvaluateConfig

    config = config_from(args, EVAL_FLAGS)
    given = [EVAL_FLAGS.get(k) or f"--{k}" for k in SIM_ONLY if k in config]
    if given:
        raise SystemExit(f"{', '.join(given)}: the simulated evaluation's; on the robot, --episodes K says how many")
    if args.episodes is not None:
        config["episodes"] = args.episodes
    return RobotEvaluateConfig.model_validate(config)


def cmd_robot_eval(args: argparse.Namespace) -> int:
    """`vmc eval --robot lcm`: prints the summary as JSON; a refused policy or camera setup prints why and gives 2."""
    from ml.evaluation.robot_rollouts import RobotRefusal
    from ml.policies.runtime import PolicyFileError
    from server.robot_station import CameraSetupError

    config = robot_config(args)
    settings = settings_from(args)
    db = open_db(settings)
    try:
        summary = evaluate_on_robot(settings, db, config, Operator())
    except (RobotRefusal, PolicyFileError, CameraSetupError) as exc:
        print(f"vmc: error: {exc}", file=sys.stderr)
        return 2
    except TimeoutError as exc:  # no driver on the bus
        print(f"vmc: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(summary, default=str))
    return 0


def add_robot_flags(p: argparse.ArgumentParser) -> None:
    """`vmc eval`'s choice of robot and the real robot's own flags."""
    robot_help = (
        "where the policy runs: sim (default) queues rollouts in the Drake simulation; lcm runs it on the real arm "
        "here, an operator placing the object and labelling each episode"
    )
    p.add_argument("--robot", choices=["sim", "lcm"], help=robot_help)
    p.add_argument("--episodes", type=int, metavar="K", help="with --robot lcm: how many episodes (default 10)")
    p.add_argument("--lcm-url", help="with --robot lcm: the drivers' LCM URL (VMC_LCM_URL)")
