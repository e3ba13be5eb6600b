// Evaluations: the method comparison table, and one evaluation's interactive success map and rollouts.
import { get, query } from "../api.js";
import { el, errorBox, fmt, pct, svg, table } from "../dom.js";

const REFRESH_MS = 2000;

// Viridis at five stops, interpolated; t in [0, 1].
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
export function viridis(t) {
  const x = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(x));
  const f = x - i;
  const c = VIRIDIS[i].map((a, k) => Math.round(a + f * (VIRIDIS[i + 1][k] - a)));
  return `rgb(${c.join(",")})`;
}

function ci(row) {
  return row.ci95 ? `${(100 * row.ci95[0]).toFixed(1)}–${(100 * row.ci95[1]).toFixed(1)} %` : "–";
}

export async function evaluationsPage() {
  const tasks = (await get("/tasks?limit=500")).data;
  const params = new URLSearchParams(location.hash.split("?")[1] || "");
  const state = { task_id: params.get("task_id") || "" };
  const holder = el("div");
  const select = el("select", { id: "filter-task_id", onchange: (e) => { state.task_id = e.target.value; load(); } },
    el("option", { value: "" }, "any"), tasks.map((t) => el("option", { value: t.id, selected: String(t.id) === state.task_id }, t.name)));

  async function load() {
    try {
      const table_ = await get("/evaluations/comparison" + query(state));
      holder.replaceChildren(table_.rows.length ? table([
        { label: "evaluation", render: (r) => el("a", { href: `#/evaluations/${r.evaluation_id}` }, `#${r.evaluation_id}`) },
        { label: "task", key: "task" },
        { label: "method", key: "method" },
        { label: "success", render: (r) => pct(r.success_rate) },
        { label: "95 % interval", render: ci },
        { label: "rollouts", render: (r) => `${r.successes}/${r.rollouts}` },
        { label: "status", key: "status" },
        { label: "jobs", render: (r) => el("span", {},
          r.policy_job_id ? el("a", { href: `#/jobs/${r.policy_job_id}` }, `policy #${r.policy_job_id}`) : null, " ",
          r.job_id ? el("a", { href: `#/jobs/${r.job_id}` }, `evaluate #${r.job_id}`) : null) },
      ], table_.rows, { id: "comparison-body" }) : el("p", { class: "muted" }, "no evaluations yet: queue an evaluate job"));
    } catch (err) {
      holder.replaceChildren(errorBox(err));
    }
  }
  await load();
  const timer = setInterval(load, 5000);
  return { node: el("section", { id: "evaluations" }, el("h2", {}, "Method comparison"),
    el("form", { class: "filters", onsubmit: (e) => e.preventDefault() }, el("label", {}, "task ", select)), holder),
  stop: () => clearInterval(timer) };
}

function successMap(data, onHover, onClick) {
  const W = 640, H = 420, pad = { l: 60, r: 20, t: 16, b: 44 };
  const us = [...data.points.map((p) => p.u), ...data.train.map((p) => p.u)];
  const vs = [...data.points.map((p) => p.v), ...data.train.map((p) => p.v)];
  const span = (a) => { const lo = Math.min(...a), hi = Math.max(...a); const m = (hi - lo) * 0.08 || 1; return [lo - m, hi + m]; };
  const [u0, u1] = us.length ? span(us) : [-1, 1];
  const [v0, v1] = vs.length ? span(vs) : [-1, 1];
  const X = (u) => pad.l + ((u - u0) / (u1 - u0)) * (W - pad.l - pad.r);
  const Y = (v) => H - pad.b - ((v - v0) / (v1 - v0)) * (H - pad.t - pad.b);
  const [s0, s1] = data.score_range;
  const text = (x, y, s, cls = "tick", extra = {}) => svg("text", { x, y, class: cls, ...extra }, document.createTextNode(s));
  return svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "success-map", id: "success-map", role: "img" },
    svg("rect", { x: pad.l, y: pad.t, width: W - pad.l - pad.r, height: H - pad.t - pad.b, class: "plot-bg" }),
    text(pad.l, H - 24, fmt(u0, 1)), text(W - pad.r - 30, H - 24, fmt(u1, 1)),
    text(W / 2 - 30, H - 6, data.axes.x.label, "axis-label"),
    text(8, H - pad.b, fmt(v0, 1)), text(8, pad.t + 10, fmt(v1, 1)),
    text(4, H / 2, data.axes.y.label, "axis-label"),
    data.hull.length ? svg("polygon", { class: "hull", points: data.hull.map(([u, v]) => `${X(u)},${Y(v)}`).join(" ") }) : null,
    data.train.map((p) => svg("path", { class: "train", d: `M${X(p.u) - 4},${Y(p.v) - 4}l8,8m0,-8l-8,8` })),
    data.points.map((p) => svg("circle", {
      class: `point ${p.success ? "success" : "failure"}`, cx: X(p.u), cy: Y(p.v), r: 7,
      fill: viridis((p.score - s0) / (s1 - s0)), "data-rollout-id": p.rollout_id, "data-index": p.index,
      onmouseenter: (e) => onHover(p, e), onmouseleave: () => onHover(null), onclick: () => onClick(p),
    })));
}

function describePoint(p) {
  return [
    `rollout ${p.index} · ${p.success ? "success" : "failure"} (${p.termination || "–"})`,
    `x ${(100 * p.x).toFixed(1)} cm, y ${(100 * p.y).toFixed(1)} cm, yaw ${p.yaw_deg.toFixed(1)}°`,
    `error ${p.translation_error_m === null ? "–" : (100 * p.translation_error_m).toFixed(2) + " cm"}, `
      + `${p.rotation_error_deg === null ? "–" : p.rotation_error_deg.toFixed(2) + "°"} · score ${p.score.toFixed(2)}`,
  ];
}

export async function evaluationPage(evaluationId) {
  const header = el("div");
  const mapBox = el("div", { class: "map-box" });
  const tooltip = el("div", { id: "map-tooltip", class: "tooltip", hidden: true });
  const rolloutsBox = el("div");
  const message = el("div", { id: "map-message" });
  const node = el("section", { id: "evaluation" },
    el("p", {}, el("a", { href: "#/evaluations" }, "← comparison")), header,
    el("div", { class: "map-wrap" }, mapBox, tooltip), message,
    el("p", { class: "muted" }, "One point per test rollout at its initial configuration, coloured by score "
      + "(yellow 0 = success, dark −2 = a miss by 2 cm + degrees); crosses: training configurations, dashed: their "
      + "convex hull. Hover a point for its configuration and errors, click it to replay the rollout."),
    el("h3", {}, "Rollouts"), rolloutsBox);
  let timer = null;

  function open(p) {
    if (p.episode_id === null) {
      message.replaceChildren(errorBox(`rollout ${p.index} was not recorded (evaluate with record on to replay)`));
      return;
    }
    location.hash = `#/episodes/${p.episode_id}/replay/${evaluationId}`;
  }

  function hover(p, event) {
    if (!p) { tooltip.hidden = true; return; }
    tooltip.replaceChildren(...describePoint(p).map((line) => el("div", {}, line)));
    const box = mapBox.getBoundingClientRect();
    tooltip.style.left = `${event.clientX - box.left + 14}px`;
    tooltip.style.top = `${event.clientY - box.top + 14}px`;
    tooltip.hidden = false;
  }

  async function load() {
    try {
      const evaluation = await get(`/evaluations/${evaluationId}`);
      const data = await get(`/evaluations/${evaluationId}/success-map`);
      header.replaceChildren(el("h2", {}, `Evaluation #${evaluationId} · ${data.method || "?"} on ${data.task}`),
        el("p", { id: "evaluation-summary" },
          `${data.success_count}/${data.rollout_count} successes (${pct(data.rollout_count ? data.success_count / data.rollout_count : null)}, `
          + `95 % interval ${(100 * data.ci95[0]).toFixed(1)}–${(100 * data.ci95[1]).toFixed(1)} %) · ${data.status}`,
          evaluation.job_id ? el("span", {}, " · ", el("a", { href: `#/jobs/${evaluation.job_id}` }, `job #${evaluation.job_id}`)) : null,
          evaluation.config.success_map_png_artifact_id ? el("span", {}, " · ",
            el("a", { href: `/api/v1/artifacts/${evaluation.config.success_map_png_artifact_id}/download` }, "PNG")) : null));
      mapBox.replaceChildren(successMap(data, hover, open));
      rolloutsBox.replaceChildren(table([
        { label: "#", key: "index" },
        { label: "success", render: (p) => (p.success ? "yes" : "no") },
        { label: "x cm", render: (p) => (100 * p.x).toFixed(1) }, { label: "y cm", render: (p) => (100 * p.y).toFixed(1) },
        { label: "yaw °", render: (p) => p.yaw_deg.toFixed(1) },
        { label: "error cm", render: (p) => (p.translation_error_m === null ? "–" : (100 * p.translation_error_m).toFixed(2)) },
        { label: "error °", render: (p) => (p.rotation_error_deg === null ? "–" : p.rotation_error_deg.toFixed(2)) },
        { label: "termination", key: "termination" },
        { label: "", render: (p) => (p.episode_id === null ? "not recorded"
          : el("a", { href: `#/episodes/${p.episode_id}/replay/${evaluationId}` }, "replay")) },
      ], data.points, { id: "rollouts-body" }));
      if (data.status === "done" && timer) { clearInterval(timer); timer = null; }
    } catch (err) {
      mapBox.replaceChildren(errorBox(err));
    }
  }
  await load();
  timer = setInterval(load, REFRESH_MS);
  return { node, stop: () => timer && clearInterval(timer) };
}
