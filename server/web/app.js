// The dashboard: a hash router over the pages in pages/, the health line and the link to the viser app.
import { get } from "./api.js";
import { el, errorBox } from "./dom.js";
import { tasksPage } from "./pages/tasks.js";
import { episodesPage } from "./pages/episodes.js";
import { jobsPage, jobPage } from "./pages/jobs.js";
import { launchPage } from "./pages/launch.js";
import { evaluationsPage, evaluationPage } from "./pages/evaluations.js";
import { replayPage } from "./pages/replay.js";
import { benchmarksPage } from "./pages/benchmarks.js";
import { workersPage } from "./pages/workers.js";

const ROUTES = [
  [/^#?\/?$/, () => tasksPage()],
  [/^#\/tasks$/, () => tasksPage()],
  [/^#\/episodes$/, () => episodesPage()],
  [/^#\/jobs$/, () => jobsPage()],
  [/^#\/jobs\/(\d+)$/, (m) => jobPage(Number(m[1]))],
  [/^#\/launch$/, () => launchPage()],
  [/^#\/evaluations$/, () => evaluationsPage()],
  [/^#\/evaluations\/(\d+)$/, (m) => evaluationPage(Number(m[1]))],
  [/^#\/benchmarks$/, () => benchmarksPage()],
  [/^#\/workers$/, () => workersPage()],
  [/^#\/episodes\/(\d+)\/replay(?:\/(\d+))?$/, (m) => replayPage(Number(m[1]), m[2] ? Number(m[2]) : null)],
];

let stopCurrent = null;
let navigation = 0; // the newest route() call: a page whose data arrives after the user moved on is dropped

async function route() {
  const mine = ++navigation;
  if (stopCurrent) stopCurrent();
  stopCurrent = null;
  const view = document.getElementById("view");
  const hash = (location.hash || "#/tasks").split("?")[0];
  const page = hash.split("/")[1] || "tasks";
  for (const link of document.querySelectorAll("nav a[data-page]")) {
    link.classList.toggle("active", link.dataset.page === page);
  }
  for (const [pattern, make] of ROUTES) {
    const match = hash.match(pattern);
    if (!match) continue;
    try {
      const { node, stop } = await make(match);
      if (mine !== navigation) {
        if (stop) stop();
        return;
      }
      view.replaceChildren(node);
      stopCurrent = stop || null;
    } catch (err) {
      if (mine === navigation) view.replaceChildren(errorBox(err));
    }
    return;
  }
  view.replaceChildren(el("p", { class: "error" }, `no page ${hash}`));
}

async function health() {
  const line = document.getElementById("health");
  try {
    const h = await get("/health");
    const jobs = Object.entries(h.jobs || {}).map(([k, v]) => `${v} ${k}`).join(", ");
    line.textContent = `ok · ${h.database}${jobs ? " · jobs: " + jobs : ""}`;
    line.classList.remove("error");
    const link = document.getElementById("viser-link");
    if (h.viser_url) {
      link.href = h.viser_url;
      link.hidden = false;
    }
  } catch (err) {
    line.textContent = `error: ${err.message}`;
    line.classList.add("error");
  }
}

window.addEventListener("vmc-unauthorized", () => {
  document.getElementById("view").replaceChildren(el("div", { class: "error", id: "token-required" },
    el("h2", {}, "Token required"),
    el("p", {}, "This server requires its access token. Open the page once as /?token=<VMC_API_TOKEN>.")));
});
window.addEventListener("hashchange", route);
route();
health();
setInterval(health, 5000);
