"""Camera calibration: a ChArUco board held by the gripper, seen by fixed cameras (eye-to-hand).

- `board`: the board's geometry (squares, markers, where it sits on the hand) and its corners in its own frame.
- `detection`: board corners in an image (OpenCV's ChArUco detector) and the board's pose in the camera (PnP).
- `hand_eye`: X_WC and the board-in-hand offset X_EB from hand poses and board poses, refined on reprojection.
- `calibration_file`: the YAML file of every camera's K, distortion, X_WC, date and residuals; writer and loader.
- `poses`: hand poses that show the board to a camera, within the arm's reach.
- `session`: one calibration run: drive the poses, capture, detect, calibrate, hold views out for residuals.
- `sim_rig`: the simulated station with the board on its hand as a pose source and image source.
- `lcm_rig`: the real arm and cameras over LCM as one, their intrinsics and rough poses from a guess file.
"""
