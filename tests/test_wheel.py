"""The package as a user installs it: a wheel built from the source, installed into a fresh virtual environment,
serves the dashboard's pages and migrates its database (pages, migrations and the station's models are package
data, nothing is read from a source checkout)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import httpx

from tests.server.test_serve import free_port

REPO = Path(__file__).resolve().parents[1]
SOURCE = ("server", "ml", "sim", "pyproject.toml", "README.md")
SKIP = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")


def _run(*args: str | Path, **kwargs: object) -> subprocess.CompletedProcess[str]:
    done = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, **kwargs)  # type: ignore[call-overload]
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return done


def _fresh_environment(tmp_path: Path) -> Path:
    """A virtual environment holding the wheel alone; its dependencies (torch, drake, ...) are the test
    environment's, on the path through a .pth file, so that no download is needed."""
    src = tmp_path / "src"
    for name in SOURCE:  # the working tree's files, not the checkout itself (a build writes build/ beside them)
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=SKIP)
        else:
            shutil.copy2(path, src / name)
    dist = tmp_path / "dist"
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, src)
    (wheel,) = dist.glob("*.whl")
    env = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", env)
    site = Path(
        _run(env / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    )
    _run(sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", site, wheel)
    # The test environment's packages, after the wheel's; its own .pth files (the editable install of this
    # checkout) are not read from a path added this way.
    (site / "vmc_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env


def test_an_installed_wheel_serves_the_dashboard_and_migrates_its_database(tmp_path: Path) -> None:
    env = _fresh_environment(tmp_path)
    python = env / "bin" / "python"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    where = _run(python, "-c", "import server, sim; print(server.__file__); print(sim.__file__)", cwd=run_dir)
    assert all(line.startswith(str(env)) for line in where.stdout.split()), where.stdout  # the wheel's, not ours
    station = "from sim.scenario import scenario_for_task; from sim.simulation import StationSim; "
    station += "StationSim(scenario_for_task('push_plate').model_copy(update={'render': False}))"
    _run(python, "-c", station, cwd=run_dir)  # the station's models came with the wheel

    port = free_port()
    environ = {k: v for k, v in os.environ.items() if not k.startswith("VMC_")}
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen(
        [python, "-m", "server.cli", "serve", "--port", str(port), "--workers", "0", "--no-viser"],
        cwd=run_dir,
        env=environ,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                health = httpx.get(f"{base}/api/v1/health", timeout=2)
                if health.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "serve.log").read_text()[-3000:]
            time.sleep(0.3)
        page = httpx.get(f"{base}/", timeout=10)
        assert page.status_code == 200 and "Visuomotor Correspondence" in page.text
        for asset in ("/app.js", "/pages/charts.js", "/vendor/uplot/uPlot.esm.js", "/style.css"):
            assert httpx.get(base + asset, timeout=10).status_code == 200, asset
        tasks = httpx.get(f"{base}/api/v1/tasks", timeout=10).json()  # migrated and seeded from the wheel
        assert {t["name"] for t in tasks["data"]} == {"reach_t", "reach_tr", "push_box", "push_plate"}
        assert (run_dir / "data" / "vmc.db").is_file()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
