"""Learning: dense descriptors, keypoints, policies and their evaluation (torch)."""

import sys

# torch imports Triton (for torch.compile) the first time an optimizer is built. Triton's bundled LLVM crashes in
# its static initializers when Mesa's llvmpipe LLVM (Drake's headless renderer) is already loaded, so a worker that
# rendered and then trained would segfault. Nothing here uses torch.compile: keep Triton out.
sys.modules.setdefault("triton", None)
