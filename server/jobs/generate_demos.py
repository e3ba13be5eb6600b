"""`generate_demos`: record scripted-expert demonstrations into the episode store and the episodes table."""

from __future__ import annotations

from server.jobs import preflight
from server.queue.context import JobContext
from server.queue.kinds import JobKind, default_needs, renders
from server.schemas.job_configs import GenerateDemosConfig
from server.services.demos import DemoProgress, DemosResult, generate_demos


def run(config: GenerateDemosConfig, ctx: JobContext) -> DemosResult:
    """Record the episodes; a restarted job skips the complete ones and re-records the cut-short one."""
    preflight.before_generate_demos(ctx, config)

    def report(p: DemoProgress) -> None:
        ctx.progress(p.done / p.total, f"episode {p.done}/{p.total} ({'success' if p.success else 'failure'})")
        ctx.metric(p.done - 1, "expert_success", float(p.success))

    def stop() -> bool:
        ctx.check()  # raises on cancel/shutdown; the finished episodes are already saved
        return False

    return generate_demos(ctx.db, ctx.data_dir, config, f"job{ctx.job_id}", on_episode=report, should_stop=stop)


KIND = JobKind(
    "generate_demos",
    GenerateDemosConfig,
    DemosResult,
    run,
    "Record expert demonstrations (episode i from seed + i).",
    needs=lambda config: renders(config) if config.get("render", True) else default_needs(config),
)
