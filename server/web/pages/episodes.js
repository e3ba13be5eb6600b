// Episodes: thumbnails, filters by task/split/source/status/label, label success or failure, discard, replay.
import { get, patch, query } from "../api.js";
import { el, errorBox, fmt, statusBadge } from "../dom.js";

const FILTERS = {
  split: ["", "train", "test"],
  source: ["", "teleop", "expert", "policy"],
  status: ["", "recording", "complete", "discarded", "corrupt"],
  success: ["", "true", "false"],
};

function hashParams() {
  const q = location.hash.split("?")[1] || "";
  return Object.fromEntries(new URLSearchParams(q));
}

export async function episodesPage() {
  const tasks = (await get("/tasks?limit=500")).data;
  const taskName = Object.fromEntries(tasks.map((t) => [t.id, t.name]));
  const initial = hashParams();
  const state = { task_id: initial.task_id || "", split: "", source: "", status: "", success: "" };
  const select = (name, options, labels = {}) => el("label", {}, `${name.replace("_id", "")} `,
    el("select", { name, id: `filter-${name}`, onchange: (e) => { state[name] = e.target.value; load(); } },
      options.map((o) => el("option", { value: o, selected: String(state[name]) === String(o) }, labels[o] ?? (o || "any")))));
  const filters = el("form", { class: "filters", id: "episode-filters", onsubmit: (e) => e.preventDefault() },
    select("task_id", ["", ...tasks.map((t) => t.id)], taskName),
    ...Object.entries(FILTERS).map(([name, options]) =>
      select(name, options, name === "success" ? { true: "labelled success", false: "labelled failure" } : {})));
  const count = el("span", { class: "muted", id: "episodes-count" });
  const list = el("div", { id: "episodes-list", class: "episode-grid" });
  const node = el("section", { id: "episodes" }, el("h2", {}, "Episodes ", count), filters, list);

  async function act(episode, body) {
    try {
      await patch(`/episodes/${episode.id}`, body);
      await load();
    } catch (err) {
      list.prepend(errorBox(err));
    }
  }

  function card(e) {
    const complete = e.status === "complete" && e.frame_count > 0;
    const thumb = complete
      ? el("img", { class: "thumb", alt: `episode ${e.id}, first frame`, loading: "lazy",
        src: `/api/v1/episodes/${e.id}/image?camera=left&frame=0&width=160`,
        onerror: (ev) => ev.target.replaceWith(el("div", { class: "thumb none" }, "no image")) })
      : el("div", { class: "thumb none" }, e.status);
    const label = e.success === null ? "unlabelled" : e.success ? "success" : "failure";
    return el("article", { class: `episode ${e.status}`, dataset: { episodeId: e.id } },
      complete ? el("a", { href: `#/episodes/${e.id}/replay`, title: "replay" }, thumb) : thumb,
      el("div", { class: "meta" },
        el("strong", {}, `#${e.id} `), taskName[e.task_id] ?? e.task_id, " · ", e.source, " · ", e.split, el("br"),
        statusBadge(e.status), " ", el("span", { class: `label label-${label}` }, label), el("br"),
        el("span", { class: "muted" }, `${e.frame_count} frames · ${fmt(e.duration_s, 1)} s`)),
      el("div", { class: "actions" },
        el("button", { type: "button", class: "label-success", onclick: () => act(e, { success: true }) }, "✓ success"),
        el("button", { type: "button", class: "label-failure", onclick: () => act(e, { success: false }) }, "✗ failure"),
        e.status === "discarded"
          ? el("button", { type: "button", class: "restore", onclick: () => act(e, { status: "complete" }) }, "restore")
          : el("button", { type: "button", class: "discard", onclick: () => act(e, { status: "discarded" }) }, "discard")));
  }

  async function load() {
    try {
      const page = await get("/episodes" + query({ ...state, limit: 200 }));
      count.textContent = `(${page.count})`;
      list.replaceChildren(...(page.data.length ? page.data.map(card) : [el("p", { class: "muted" }, "no episodes match")]));
    } catch (err) {
      list.replaceChildren(errorBox(err));
    }
  }
  await load();
  return { node };
}
