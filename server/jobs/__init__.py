"""Job handlers, one module per kind (its config and result models, its handler and its `JobKind`); the list of
them is `server.jobs.catalogue`."""
