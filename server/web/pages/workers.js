// Workers: every worker process on this database (any machine), what it offers, its host, pid, device, heartbeat
// and job; and the queued jobs by what they need, flagged where no live worker offers it (they wait for one).
import { get, query } from "../api.js";
import { el, errorBox, statusBadge, table } from "../dom.js";

const REFRESH_MS = 2000;

function ago(when) {
  const seconds = Math.max(0, (Date.now() - new Date(when).getTime()) / 1000);
  if (seconds < 120) return `${Math.round(seconds)} s ago`;
  if (seconds < 7200) return `${Math.round(seconds / 60)} min ago`;
  return new Date(when).toLocaleString();
}

const needsText = (needs) => (needs.length ? needs.join(", ") : "nothing");

function waitingView(waiting) {
  if (!waiting.length) return el("p", { class: "muted", id: "no-waiting-jobs" }, "no queued jobs");
  return table([
    { label: "kind", key: "kind" },
    { label: "needs", render: (w) => needsText(w.needs) },
    { label: "queued", key: "queued" },
    { label: "oldest", render: (w) => el("a", { href: `#/jobs/${w.oldest_job_id}` }, `#${w.oldest_job_id}`) },
    { label: "live workers that take them", render: (w) => (w.workers
      ? String(w.workers)
      : el("span", { class: "error" }, `none: start \`vmc worker --offers ${w.needs.join(",")}\` on a machine that has it`)) },
  ], waiting, { id: "waiting-body", rowAttrs: (w) => ({ dataset: { kind: w.kind, needs: w.needs.join(","), takers: w.workers } }) });
}

export async function workersPage() {
  const count = el("span", { class: "muted", id: "workers-count" });
  const holder = el("div");
  const waitingHolder = el("div");
  const node = el("section", { id: "workers" },
    el("h2", {}, "Workers ", count),
    el("p", { class: "muted" }, "A worker claims only jobs that need no more than it offers (gpu, render). " +
      "Lost: it stopped heartbeating for a lease without saying so (killed, or its machine is gone)."),
    holder,
    el("h3", {}, "Queued jobs by what they need"),
    waitingHolder);

  async function load() {
    try {
      const page = await get("/workers" + query({ limit: 200 }));
      count.textContent = `(${page.data.filter((w) => w.state === "running").length} running, ${page.count} in all)`;
      holder.replaceChildren(page.data.length ? table([
        { label: "worker", key: "name" },
        { label: "state", render: (w) => statusBadge(w.state) },
        { label: "offers", render: (w) => needsText(w.offers) },
        { label: "kinds", render: (w) => (w.kinds ? w.kinds.join(", ") : "any") },
        { label: "host", key: "host" },
        { label: "pid", key: "pid" },
        { label: "device", key: "device" },
        { label: "job", render: (w) => (w.job_id ? el("a", { href: `#/jobs/${w.job_id}` }, `#${w.job_id}`) : "") },
        { label: "heartbeat", render: (w) => ago(w.heartbeat_at) },
        { label: "started", render: (w) => new Date(w.started_at).toLocaleString() },
      ], page.data, { id: "workers-body", rowAttrs: (w) => ({ dataset: { worker: w.name, state: w.state } }) })
        : el("p", { class: "muted", id: "no-workers" }, "no workers yet: `vmc serve` starts some, `vmc worker` one more"));
      waitingHolder.replaceChildren(waitingView(page.waiting));
    } catch (err) {
      holder.replaceChildren(errorBox(err));
    }
  }
  await load();
  const timer = setInterval(load, REFRESH_MS);
  return { node, stop: () => clearInterval(timer) };
}
