"""The durable job queue: kinds registry, claiming and leases, the handler context, workers."""
