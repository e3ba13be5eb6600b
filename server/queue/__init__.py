"""The durable job queue: job kinds and catalogues, claiming and leases, the handler context, workers."""
