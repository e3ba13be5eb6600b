// Minimal dashboard: tasks, episodes and jobs from the REST API, refreshed every few seconds.
"use strict";

const API = "/api/v1";

async function getJSON(path) {
  const response = await fetch(API + path);
  if (!response.ok) throw new Error(`${path}: ${response.status}`);
  return response.json();
}

function cell(text, className) {
  const td = document.createElement("td");
  td.textContent = text === null || text === undefined ? "" : String(text);
  if (className) td.className = className;
  return td;
}

function fill(bodyId, rows, columns) {
  const body = document.getElementById(bodyId);
  body.replaceChildren(...rows.map((row) => {
    const tr = document.createElement("tr");
    tr.append(...columns.map((col) => (typeof col === "function" ? col(row) : cell(row[col]))));
    return tr;
  }));
}

let taskNames = {};

async function refresh() {
  try {
    const health = await getJSON("/health");
    document.getElementById("health").textContent = `ok · ${health.database}`;
    const tasks = await getJSON("/tasks?limit=500");
    taskNames = Object.fromEntries(tasks.data.map((t) => [t.id, t.name]));
    fill("tasks-body", tasks.data, ["name", "kind", "description"]);
    const episodes = await getJSON("/episodes?limit=100");
    document.getElementById("episodes-count").textContent = `(${episodes.count})`;
    fill("episodes-body", episodes.data, ["id", (e) => cell(taskNames[e.task_id] ?? e.task_id), "status", "source",
      "split", "success", "frame_count"]);
    const jobs = await getJSON("/jobs?limit=100");
    document.getElementById("jobs-count").textContent = `(${jobs.count})`;
    fill("jobs-body", jobs.data, ["id", "kind", (j) => cell(j.status, `status-${j.status}`),
      (j) => { const td = cell(""); const bar = document.createElement("progress"); bar.max = 1;
        bar.value = j.progress; td.append(bar); return td; },
      (j) => cell(`${j.attempts}/${j.max_attempts}`), "message"]);
  } catch (err) {
    document.getElementById("health").textContent = `error: ${err.message}`;
  }
}

refresh();
setInterval(refresh, 3000);
