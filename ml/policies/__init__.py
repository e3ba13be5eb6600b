"""Visuomotor policies learnt by behaviour cloning: the `train_policy` config (`config`) and its representations, each
with only its own fields (`representation_configs`), demonstrations as training
data (`data`) and the robot observation and action targets (`targets`), the MLP and LSTM policy networks
(`networks`), the correspondence function from descriptors to keypoints (`keypoints`) and how well a descriptor set's
keypoints follow the object (`keypoint_tracking`), one module per input
representation (`representations`) and the spatial-softmax baselines' conv net (`spatial_softmax`), which modules a
config asks for (`builders`), training (`training`), a trained policy as a file and the runtime policy (`runtime`)
and ensembles of policies (`ensemble`).
"""
