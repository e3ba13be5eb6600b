"""Job handlers: each module registers one job kind (its config model + `run(config, ctx)`)."""

from server.jobs import count, ensemble_policy, evaluate, generate_demos, train_descriptors, train_policy  # noqa: F401
