"""A test's helper script in a private network namespace (`unshare -n`: loopback only, with a multicast route),
for the real station's UDP tests, run as root ahead of other work on the machine.

The station stops commanding on an arm status 50 ms old, as it must on the robot; a machine busy with other work
(CI's, or training beside the suite) can hold a process of equal priority off the CPU for longer than that, and the
test would see a fault it did not cause. Deliberate stalls are what the fault tests use."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

NICENESS = -10  # root may raise priority; unshare needs root anyway


def run_in_private_network(script: Path, *args: object, timeout: float) -> subprocess.CompletedProcess[str]:
    """`python script args...` in its own network namespace; its output and return code."""
    command = shlex.join([sys.executable, str(script), *(str(a) for a in args)])
    inside = f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {command}"
    return subprocess.run(
        ["unshare", "-n", "nice", "-n", str(NICENESS), "bash", "-c", inside],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
