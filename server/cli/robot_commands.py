"""`vmc robot sim-driver`: the real arm's LCM interface without a robot (a simulated Drake iiwa driver)."""

from __future__ import annotations

import argparse
import json
import signal
import threading
from typing import Any

from server.cli.common import add_group, add_verb, settings_from


def cmd_robot_sim_driver(args: argparse.Namespace) -> int:
    """Run the simulated driver on the configured LCM bus until SIGINT / SIGTERM, or until it aborts as the real
    driver would; prints one JSON line when it stops."""
    import numpy as np
    from pydrake.lcm import DrakeLcm

    from sim.lcm.sim_driver import SimulatedIiwaDriver
    from sim.scenario import Scenario

    settings = settings_from(args)
    lcm = DrakeLcm(settings.lcm_url)
    q0 = np.deg2rad(Scenario.model_fields["q0_deg"].default)  # the station's home configuration
    driver = SimulatedIiwaDriver(lcm, q0, suffix=settings.lcm_channel_suffix)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    started = {"driver": "sim", "lcm_url": settings.lcm_url, "status_channel": driver.status_channel}
    print(json.dumps(started), flush=True)
    driver.run(stop)
    print(json.dumps({"stopped_at_s": round(driver.time_s, 3), "aborted": driver.aborted}), flush=True)
    return 0 if driver.aborted is None else 1


def register(sub: Any) -> None:
    group = add_group(sub, "robot", "the real arm over LCM (Drake's iiwa driver)")
    p = add_verb(group, "sim-driver", cmd_robot_sim_driver, "a simulated iiwa driver on VMC_LCM_URL (no robot needed)")
    p.add_argument("--lcm-url", help="LCM URL (VMC_LCM_URL, default Drake's udpm://239.255.76.67:7667?ttl=0)")
