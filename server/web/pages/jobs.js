// Jobs: the queue with live state and progress, and one job's page (config as it runs, loss curves and other
// metrics, quality CDFs, log, lineage, cancel). A job that queued others (evaluate) shows the state of that work.
import { get, post, query } from "../api.js";
import { el, errorBox, fmt, statusBadge, table } from "../dom.js";
import { chart } from "./charts.js";

const FINISHED = new Set(["succeeded", "failed", "cancelled"]);
const REFRESH_MS = 1500;
const PLOT_POINTS = 1000;  // per series: about four per pixel column of a chart

const stateOf = (job) => job.state ?? job.status;

function progressBar(job) {
  const progress = job.work && job.status === "succeeded" ? job.work.progress : job.progress;
  return el("span", { class: "progress" }, el("progress", { max: 1, value: progress }),
    ` ${Math.round(100 * progress)} %`);
}

// The state badge; for a job that queued others, what they are doing beside it.
function stateBadge(job) {
  return el("span", { class: "state", dataset: { state: stateOf(job) } }, statusBadge(stateOf(job)),
    job.work ? el("span", { class: "muted work-summary" }, ` queued jobs: ${job.work.summary}`) : null);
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
      select("kind", ["", ...kinds]), select("status", ["", "queued", "running", "succeeded", "failed", "cancelled"]),
      el("span", { class: "muted" }, "(status: of the job itself; the state column follows the jobs it queued)")),
    holder);

  async function load() {
    try {
      const page = await get("/jobs" + query({ ...state, limit: 200 }));
      count.textContent = `(${page.count})`;
      holder.replaceChildren(table([
        { label: "id", render: (j) => el("a", { href: `#/jobs/${j.id}` }, `#${j.id}`) },
        { label: "kind", key: "kind" },
        { label: "state", render: stateBadge },
        { label: "progress", render: progressBar },
        { label: "attempts", render: (j) => `${j.attempts}/${j.max_attempts}` },
        { label: "after", render: (j) => j.depends_on.map((p) => `#${p}`).join(" ") },
        { label: "message", key: "message" },
        { label: "", render: (j) => cancelButton(j, load) || "" },
      ], page.data, { id: "jobs-body", rowAttrs: (j) => ({ dataset: { jobId: j.id, status: j.status, state: stateOf(j) } }) }));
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
  el("a", { href: `#/jobs/${n.id}` }, `#${n.id} ${n.kind}`), " ", statusBadge(n.state ?? n.status),
  parents(n.id).length ? el("span", { class: "muted" },
    " ← " + parents(n.id).map((e) => `#${e.parent} (${e.via})`).join(", ")) : null)));
}

// Which chart a metric goes on: losses together (log scale), the learning rate, then one per name prefix.
function groupOf(name) {
  if (name === "loss" || name.endsWith("_loss")) return "losses";
  if (name === "lr") return "learning rate";
  return name.split("_")[0];
}

function seriesCaption(s) {
  if (!s.count) return `${s.name}: no points`;
  const drawn = s.downsampled ? `${s.steps.length} drawn (first, lowest, highest and last of each bucket)` : "all drawn";
  return `${s.name}: ${s.count} points, steps ${s.first_step}–${s.last_step}, ${drawn}`;
}

// The job's metrics, every name over the whole run (downsampled by the server), redrawn as new points arrive.
function metricsView(jobId) {
  const empty = el("p", { class: "muted" }, "no metrics yet");
  const node = el("div", { id: "job-metrics" }, empty);
  const known = new Map();  // name -> { count, last, series }
  const charts = new Map();  // group -> chart

  async function refresh() {
    const names = (await get(`/jobs/${jobId}/metrics/names?limit=500`)).data;
    await Promise.all(names.map(async (n) => {
      const had = known.get(n.name);
      if (had && had.count === n.count && had.last === n.last_step) return;  // nothing new: keep what is drawn
      const series = await get(`/jobs/${jobId}/metrics/series` + query({ name: n.name, points: PLOT_POINTS }));
      known.set(n.name, { count: n.count, last: n.last_step, series });
    }));
    if (!names.length) return;
    const groups = new Map();
    for (const n of names) {
      const group = groupOf(n.name);
      if (!groups.has(group)) groups.set(group, []);
      groups.get(group).push(known.get(n.name).series);
    }
    const order = [...groups.keys()].sort((a, b) => (a === "losses" ? -1 : b === "losses" ? 1 : 0));
    for (const group of order) {
      const list = groups.get(group);
      const series = list.map((s) => ({ label: s.name, x: s.steps, y: s.values }));
      const caption = list.map(seriesCaption).join(" · ");
      if (charts.has(group)) { charts.get(group).update(series, caption); continue; }
      const made = chart({ id: `metrics-${group.replace(/\W+/g, "-")}`, yLabel: group, series, caption,
        log: group === "losses" || group === "learning rate" ? "positive" : false });
      charts.set(group, made);
      empty.remove();
      node.append(el("h4", {}, group), made.node);
    }
  }
  return { node, refresh };
}

const CASE_NAMES = { cross_view: "other camera", cross_episode: "other episode" };

// Correspondence quality of a train_descriptors job: the best-match error CDF of each case and model.
function qualityView(quality) {
  const series = [];
  for (const [model, cases] of Object.entries(quality || {})) {
    for (const [name, summary] of Object.entries(cases || {})) {
      if (!summary || !summary.cdf) continue;
      series.push({ label: `${model}: ${CASE_NAMES[name] || name} (n=${summary.count})`,
        x: summary.cdf.error_over_diagonal, y: summary.cdf.fraction });
    }
  }
  if (!series.length) return null;
  return chart({ id: "quality-cdf", xLabel: "best-match error / image diagonal", yLabel: "fraction of pixels",
    series, log: false, caption: "held-out episodes: the higher and further left, the better" }).node;
}

function shown(value) {
  if (value === null || value === undefined) return "null";
  return typeof value === "object" ? JSON.stringify(value) : String(value);
}

// (field, value) rows of a config, a nested object's fields by dotted name (representation.eta) as the preset
// marks name them.
function configRows(config, prefix = "") {
  return Object.entries(config).flatMap(([field, value]) =>
    value && typeof value === "object" && !Array.isArray(value) && Object.keys(value).length
      ? configRows(value, `${prefix}${field}.`) : [[`${prefix}${field}`, value]]);
}

// The config as the job runs it (stored resolved). Where the kind has presets, each field the preset decides is
// marked: "from the preset" (its value) or "≠ preset" (set to something else than the preset gives).
function configView(job) {
  const stored = el("pre", { id: "job-config-stored" }, JSON.stringify(job.config, null, 2));
  if (!job.resolved_config) {
    return el("details", { open: true }, el("summary", {}, "config"), el("pre", { id: "job-config" },
      JSON.stringify(job.config, null, 2)));
  }
  const preset = job.preset_values || {};
  const name = job.resolved_config.preset ? `${job.resolved_config.preset} preset` : "preset";
  const rows = configRows(job.resolved_config).map(([field, value]) => {
    let mark = "", kind = "";
    if (field in preset) {
      kind = shown(value) !== shown(preset[field]) ? "differs" : "from-preset";
      mark = kind === "from-preset" ? `from the ${name}` : `≠ ${name}: ${shown(preset[field])}`;
    }
    return el("tr", { dataset: { field, preset: kind || "none" }, class: kind },
      el("th", {}, field), el("td", {}, shown(value)), el("td", { class: "preset-mark" }, mark));
  });
  return el("details", { open: true }, el("summary", {}, "config (as it runs)"),
    el("table", { class: "kv config", id: "job-config" }, el("tbody", {}, rows)),
    el("p", { class: "muted" }, `Fields the ${name} decides are marked: its value, or what the job set instead (stored resolved, as it ran).`),
    el("details", {}, el("summary", {}, "stored config"), stored));
}

// Where the job ran its networks (kinds that train or run one record it when they start).
function deviceView(job) {
  const needs = job.needs && job.needs.length ? `needs a worker that offers ${job.needs.join(", ")}` : null;
  if (!job.device) return needs ? el("p", { id: "job-needs", class: "muted" }, needs) : null;
  const name = job.device_name ? ` (${job.device_name})` : "";
  const ran = `device: ${job.device}${name}`;
  return el("p", { id: "job-device", class: "muted" }, needs ? `${ran} · ${needs}` : ran);
}

function workView(job) {
  if (!job.work) return null;
  return el("p", { id: "job-work" }, "Queued by this job: ",
    job.work.job_ids.flatMap((id) => [el("a", { href: `#/jobs/${id}` }, `#${id}`), " "]),
    el("span", { class: "muted" }, `(${job.work.summary})`));
}

export async function jobPage(jobId) {
  const header = el("div");
  const body = el("div", { class: "job-detail" });
  const metrics = metricsView(jobId);
  const quality = el("div", { id: "job-quality" });
  const log = el("pre", { id: "job-log", class: "log" });
  const lineage = el("div");
  const artifacts = el("div");
  const node = el("section", { id: "job" }, el("p", {}, el("a", { href: "#/jobs" }, "← all jobs")), header, body,
    el("h3", {}, "Loss curves and metrics"), metrics.node, quality, el("h3", {}, "Lineage"), lineage,
    el("h3", {}, "Artifacts"), artifacts, el("h3", {}, "Log"), log);
  let timer = null;

  async function load() {
    try {
      const job = await get(`/jobs/${jobId}`);
      header.replaceChildren(el("h2", {}, `Job #${job.id} · ${job.kind} `, stateBadge(job), " ",
        cancelButton(job, load)));
      body.replaceChildren(...[
        el("p", { id: "job-progress" }, progressBar(job), " ", el("span", { id: "job-message" },
          job.work ? `this job's own part: ${job.message}` : job.message)),
        workView(job),
        job.error ? el("pre", { class: "error" }, job.error) : null,
        configView(job),
        job.result ? el("details", {}, el("summary", {}, "result"), el("pre", { id: "job-result" },
          JSON.stringify(job.result, null, 2))) : null,
        job.result && job.result.evaluation_id
          ? el("p", {}, el("a", { href: `#/evaluations/${job.result.evaluation_id}` },
            `evaluation #${job.result.evaluation_id}: success map`)) : null,
        el("p", { class: "muted" }, `attempts ${job.attempts}/${job.max_attempts} · worker ${job.worker_id ?? "–"}`
          + ` · started ${job.started_at ?? "–"} · finished ${job.finished_at ?? "–"}`),
        deviceView(job),
      ].filter(Boolean));
      await metrics.refresh();
      if (job.result && job.result.quality && !quality.childElementCount) {
        const figure = qualityView(job.result.quality);
        if (figure) quality.replaceChildren(el("h3", {}, "Correspondence quality"), figure);
      }
      log.textContent = await get(`/jobs/${jobId}/log`) || "(no log yet)";
      lineage.replaceChildren(lineageView(await get(`/jobs/${jobId}/lineage`)));
      const files = await get(`/jobs/${jobId}/artifacts?limit=200`);
      artifacts.replaceChildren(files.data.length ? table([
        { label: "id", key: "id" }, { label: "kind", key: "kind" },
        { label: "file", render: (a) => el("a", { href: `/api/v1/artifacts/${a.id}/download` }, a.path) },
        { label: "bytes", render: (a) => fmt(a.size_bytes) },
      ], files.data) : el("p", { class: "muted" }, "none yet"));
      if (FINISHED.has(stateOf(job)) && timer) { clearInterval(timer); timer = null; }
    } catch (err) {
      body.replaceChildren(errorBox(err));
    }
  }
  await load();
  timer = setInterval(load, REFRESH_MS);
  return { node, stop: () => timer && clearInterval(timer) };
}
