// Tasks: the paper's four tasks (and any added), with how many episodes and evaluations each has.
import { get } from "../api.js";
import { el, table } from "../dom.js";

export async function tasksPage() {
  const tasks = await get("/tasks?limit=500");
  const node = el("section", { id: "tasks" },
    el("h2", {}, "Tasks ", el("span", { class: "muted" }, `(${tasks.count})`)),
    table([
      { label: "name", key: "name" },
      { label: "kind", key: "kind" },
      { label: "description", key: "description" },
      { label: "", render: (t) => el("span", {},
        el("a", { href: `#/episodes?task_id=${t.id}` }, "episodes"), " · ",
        el("a", { href: `#/evaluations?task_id=${t.id}` }, "evaluations")) },
    ], tasks.data, { id: "tasks-body" }));
  return { node };
}
