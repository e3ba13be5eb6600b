// Jobs: the queue with live status and progress, and one job's page (config, loss curves, log, lineage, cancel).
import { get, post, query } from "../api.js";
import { el, errorBox, fmt, statusBadge, table } from "../dom.js";
import { lineChart } from "./charts.js";

const FINISHED = new Set(["succeeded", "failed", "cancelled"]);
const REFRESH_MS = 1500;

function progressBar(job) {
  return el("span", { class: "progress" }, el("progress", { max: 1, value: job.progress }),
    ` ${Math.round(100 * job.progress)} %`);
}

function cancelButton(job, after) {
  if (FINISHED.has(job.status) || job.cancel_requested) return null;
  return el("button", { type: "button", class: "cancel", onclick: async (e) => {
    e.target.disabled = true;
    try { await post(`/jobs/${job.id}/cancel`); } catch (err) { e.target.after(errorBox(err)); }
    after();
  } }, "cancel");
}

export async function jobsPage() {
  const state = { kind: "", status: "" };
  const kinds = (await get("/job-kinds")).map((k) => k.name);
  const select = (name, options) => el("label", {}, `${name} `, el("select", { id: `filter-${name}`,
    onchange: (e) => { state[name] = e.target.value; load(); } }, options.map((o) => el("option", { value: o }, o || "any"))));
  const count = el("span", { class: "muted", id: "jobs-count" });
  const holder = el("div");
  const node = el("section", { id: "jobs" },
    el("h2", {}, "Jobs ", count, " ", el("a", { href: "#/launch", class: "button" }, "+ new job")),
    el("form", { class: "filters", onsubmit: (e) => e.preventDefault() },
      select("kind", ["", ...kinds]), select("status", ["", "queued", "running", "succeeded", "failed", "cancelled"])),
    holder);

  async function load() {
    try {
      const page = await get("/jobs" + query({ ...state, limit: 200 }));
      count.textContent = `(${page.count})`;
      holder.replaceChildren(table([
        { label: "id", render: (j) => el("a", { href: `#/jobs/${j.id}` }, `#${j.id}`) },
        { label: "kind", key: "kind" },
        { label: "status", render: (j) => statusBadge(j.status) },
        { label: "progress", render: progressBar },
        { label: "attempts", render: (j) => `${j.attempts}/${j.max_attempts}` },
        { label: "after", render: (j) => j.depends_on.map((p) => `#${p}`).join(" ") },
        { label: "message", key: "message" },
        { label: "", render: (j) => cancelButton(j, load) || "" },
      ], page.data, { id: "jobs-body", rowAttrs: (j) => ({ dataset: { jobId: j.id, status: j.status } }) }));
    } catch (err) {
      holder.replaceChildren(errorBox(err));
    }
  }
  await load();
  const timer = setInterval(load, REFRESH_MS);
  return { node, stop: () => clearInterval(timer) };
}

function lineageView(lineage) {
  const parents = (id) => lineage.edges.filter((e) => e.child === id);
  return el("ul", { class: "lineage", id: "job-lineage" }, lineage.nodes.map((n) => el("li", {
    class: n.id === lineage.job_id ? "current" : "" },
  el("a", { href: `#/jobs/${n.id}` }, `#${n.id} ${n.kind}`), " ", statusBadge(n.status),
  parents(n.id).length ? el("span", { class: "muted" },
    " ← " + parents(n.id).map((e) => `#${e.parent} (${e.via})`).join(", ")) : null)));
}

export async function jobPage(jobId) {
  const header = el("div");
  const body = el("div", { class: "job-detail" });
  const chart = el("div", { id: "job-metrics" });
  const log = el("pre", { id: "job-log", class: "log" });
  const lineage = el("div");
  const artifacts = el("div");
  const node = el("section", { id: "job" }, el("p", {}, el("a", { href: "#/jobs" }, "← all jobs")), header, body,
    el("h3", {}, "Loss curves and metrics"), chart, el("h3", {}, "Lineage"), lineage,
    el("h3", {}, "Artifacts"), artifacts, el("h3", {}, "Log"), log);
  let timer = null;

  async function load() {
    try {
      const job = await get(`/jobs/${jobId}`);
      header.replaceChildren(el("h2", {}, `Job #${job.id} · ${job.kind} `, statusBadge(job.status), " ",
        cancelButton(job, load)));
      body.replaceChildren(...[
        el("p", { id: "job-progress" }, progressBar(job), " ", el("span", { id: "job-message" }, job.message)),
        job.error ? el("pre", { class: "error" }, job.error) : null,
        el("details", { open: true }, el("summary", {}, "config"), el("pre", { id: "job-config" },
          JSON.stringify(job.config, null, 2))),
        job.result ? el("details", {}, el("summary", {}, "result"), el("pre", { id: "job-result" },
          JSON.stringify(job.result, null, 2))) : null,
        job.result && job.result.evaluation_id
          ? el("p", {}, el("a", { href: `#/evaluations/${job.result.evaluation_id}` },
            `evaluation #${job.result.evaluation_id}: success map`)) : null,
        el("p", { class: "muted" }, `attempts ${job.attempts}/${job.max_attempts} · worker ${job.worker_id ?? "–"}`
          + ` · started ${job.started_at ?? "–"} · finished ${job.finished_at ?? "–"}`),
      ].filter(Boolean));
      const metrics = await get(`/jobs/${jobId}/metrics?limit=500`);
      const series = {};
      for (const m of metrics.data) (series[m.name] ||= []).push(m);
      chart.replaceChildren(lineChart(series));
      log.textContent = await get(`/jobs/${jobId}/log`) || "(no log yet)";
      lineage.replaceChildren(lineageView(await get(`/jobs/${jobId}/lineage`)));
      const files = await get(`/jobs/${jobId}/artifacts?limit=200`);
      artifacts.replaceChildren(files.data.length ? table([
        { label: "id", key: "id" }, { label: "kind", key: "kind" },
        { label: "file", render: (a) => el("a", { href: `/api/v1/artifacts/${a.id}/download` }, a.path) },
        { label: "bytes", render: (a) => fmt(a.size_bytes) },
      ], files.data) : el("p", { class: "muted" }, "none yet"));
      if (FINISHED.has(job.status) && timer) { clearInterval(timer); timer = null; }
    } catch (err) {
      body.replaceChildren(errorBox(err));
    }
  }
  await load();
  timer = setInterval(load, REFRESH_MS);
  return { node, stop: () => timer && clearInterval(timer) };
}
