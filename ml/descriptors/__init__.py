"""The dense descriptor network and what is built on it: the `train_descriptors` config (`config`), the network
(`network`), a trained network as a file (`model`), training with checkpoints (`training`), correspondence quality
against ground truth (`quality`), descriptor images cached per episode (`cache`), the int8 ONNX copy for the control
loop (`int8`), correspondence heatmaps and pictures (`heatmaps`) and sampling a descriptor set (`descriptor_set`).
"""
