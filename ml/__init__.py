"""Learning: dense descriptors, keypoints, policies and their evaluation (torch), one folder per idea.

`correspondence/` (pixel correspondences, training pairs, masks, augmentation, the contrastive loss),
`descriptors/` (the descriptor network, its config, files, training, quality, caches, int8 copy, heatmaps and
descriptor sets), `policies/` (config, data and targets, networks, keypoints, representations, training, the
runtime policy, ensembles) and `evaluation/` (rollouts, success maps); `frames.py` is shared by descriptors and
policies. Imports point evaluation -> policies -> descriptors -> correspondence.
"""

import sys

# torch imports Triton (for torch.compile) the first time an optimizer is built. Triton's bundled LLVM crashes in
# its static initializers when Mesa's llvmpipe LLVM (Drake's headless renderer) is already loaded, so a worker that
# rendered and then trained would segfault. Nothing here uses torch.compile: keep Triton out.
sys.modules.setdefault("triton", None)
