"""Job handlers: each module registers one job kind (its config model + `run(config, ctx)`)."""

from server.jobs import count, generate_demos, train_descriptors  # noqa: F401
