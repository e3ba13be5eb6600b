"""The project's job kinds, listed in one place: the API, the CLI and the workers are handed this catalogue.

The handler modules import torch and the simulator only inside their handlers, so listing them is cheap.
"""

from __future__ import annotations

from server.jobs import count, ensemble_policy, evaluate, generate_demos, train_descriptors, train_policy
from server.queue.kinds import JobCatalogue

BUILTIN = JobCatalogue(
    [
        count.KIND,
        generate_demos.KIND,
        train_descriptors.KIND,
        train_policy.KIND,
        ensemble_policy.KIND,
        *evaluate.KINDS,
    ]
)
