"""The viser app `vmc serve` starts beside the API: teleoperation and recording of the Drake-simulated arm.

Modules: `app.py` (the ViserServer, the token gate, tools as tabs), `teleop.py` (the real-time loop and its
clamps), `teleop_panel.py` (the teleop tab's controls), `recording.py` (episodes and their rows), `scene.py` and
`drake_geometry.py` (drawing the station), `process.py` (the supervised child process of `vmc serve`).
"""
