"""The `vmc` command line, one module per group of verbs.

`parser` builds the argument parser from the groups' `register` functions (flags of the config-taking verbs come from
the config models, `server.cli_flags`); `main` runs a verb. Every verb that runs work queues it as jobs and runs
them here through one path (`common.run_jobs`), so they show in the dashboard like any other job.
"""
