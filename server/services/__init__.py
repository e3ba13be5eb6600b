"""Service functions: the logic below the routes and the CLI (queries, validation against state)."""
