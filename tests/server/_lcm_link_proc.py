"""The arm over LCM across processes: `vmc robot sim-driver`, the arm client and `vmc robot jog`, over UDP multicast.

    unshare -n bash -c "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec python _lcm_link_proc.py"

Run inside a private network namespace (loopback only), so no packet leaves the machine. Prints one JSON object.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np
from pydrake.lcm import DrakeLcm

from sim.lcm.iiwa_arm import ArmFault, IiwaArm

URL = "udpm://239.255.76.67:7667?ttl=0"


def _drive(lcm: DrakeLcm, arm: IiwaArm, target: np.ndarray | None, seconds: float) -> int:
    """Command `target` (the measured position, i.e. hold, when None) for `seconds`; returns the commands sent."""
    sent = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        lcm.HandleSubscriptions(10)
        if arm.status is not None and arm.command(target if target is not None else arm.measured) is not None:
            sent += 1
    return sent


def main() -> None:
    command = [sys.executable, "-m", "server.cli", "robot", "sim-driver", "--lcm-url", URL]
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert driver.stdout is not None
    report: dict[str, object] = {"driver_started": json.loads(driver.stdout.readline())}
    try:
        lcm = DrakeLcm(URL)
        arm = IiwaArm(lcm)
        deadline = time.monotonic() + 60
        while arm.status is None and time.monotonic() < deadline:
            lcm.HandleSubscriptions(100)
        start = arm.measured
        target = start + np.deg2rad([0, 0, 0, 0, 0, 0, 10.0])
        report["holding_commands"] = _drive(lcm, arm, start, 0.6)
        report["moving_commands"] = _drive(lcm, arm, target, 1.5)
        report["joint7_moved_deg"] = float(np.rad2deg(arm.measured[6] - start[6]))
        jog = [sys.executable, "-m", "server.cli", "robot", "jog", "--lcm-url", URL, "--dx", "0.05", "--dyaw", "5"]
        jogged = subprocess.run(jog, capture_output=True, text=True, timeout=120)
        report["jog"] = json.loads(jogged.stdout.strip().splitlines()[-1]) if jogged.returncode == 0 else jogged.stderr
        refused = [sys.executable, "-m", "server.cli", "robot", "jog", "--lcm-url", URL, "--dz", "0.5"]
        too_far = subprocess.run(refused, capture_output=True, text=True, timeout=120)
        report["too_far"] = {"returncode": too_far.returncode, "stderr": too_far.stderr[-500:]}
        for fingers in ("--close", "--open"):
            gripped = subprocess.run([*jog[:7], fingers], capture_output=True, text=True, timeout=120)
            out = gripped.stdout.strip().splitlines()
            report[fingers] = json.loads(out[-1]) if gripped.returncode == 0 else gripped.stderr
        driver.terminate()
        report["driver_stopped"] = json.loads(driver.communicate(timeout=30)[0].strip().splitlines()[-1])
        try:
            _drive(lcm, arm, target, 0.2)
            report["fault"] = None
        except ArmFault as exc:
            report["fault"] = str(exc)
        bench = [sys.executable, "-m", "server.cli", "bench", "robot", "--sim-driver", "--no-store", "--lcm-url", URL]
        bench += ["--robot-seconds", "0.5", "--loop-steps", "5"]
        benched = subprocess.run(bench, capture_output=True, text=True, timeout=120)
        lines = benched.stdout.strip().splitlines()
        report["bench"] = json.loads(lines[-1]) if benched.returncode == 0 else benched.stderr
    finally:
        if driver.poll() is None:
            driver.kill()
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
