"""The viser app `vmc serve` starts beside the API: teleoperation and recording of the Drake-simulated arm (or the
real one over LCM, `VMC_ROBOT=lcm`).

Modules: `app.py` (the ViserServer, the token gate, tools as tabs), `teleop.py` (the session: the operator's target,
its clamps, one control step), `teleop_loop.py` (the session stepped in real time in its own thread),
`teleop_panel.py` (the teleop tab's controls), `recording.py` (episodes and their rows), `scene.py` and
`drake_geometry.py` (drawing the station), `process.py` (the supervised child process of `vmc serve`).
"""
