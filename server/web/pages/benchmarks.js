// Benchmarks: the figures every `vmc bench` run printed, across runs, drawn by the dashboard's one chart component.
// Figures compare only within one machine at a similar machine_reference_ms, shown beside each run.
import { get, query } from "../api.js";
import { el, errorBox, table } from "../dom.js";
import { chart, formatNumber } from "./charts.js";

const REFERENCE = "machine_reference_ms.start";

function preferredFigure(paths) {
  return paths.find((p) => !p.startsWith("machine_reference_ms")) || paths[0];
}

export async function benchmarksPage() {
  const params = new URLSearchParams(location.hash.split("?")[1] || "");
  const runs = (await get("/bench-runs" + query({ limit: 500 }))).data.slice().reverse();  // oldest first
  const names = [...new Set(runs.map((r) => r.name))].sort();
  if (!names.length) {
    return { node: el("section", { id: "benchmarks" }, el("h2", {}, "Benchmarks"),
      el("p", { class: "muted", id: "no-bench-runs" }, "no benchmark runs yet: run `vmc bench sim` (or queue, descriptors, policy, teleop)")) };
  }
  const state = { name: names.includes(params.get("name")) ? params.get("name") : names[0], figures: [] };
  const holder = el("div");
  const nameSelect = el("select", { id: "bench-name", onchange: (e) => { state.name = e.target.value; state.figures = []; draw(); } },
    names.map((n) => el("option", { value: n, selected: n === state.name }, n)));
  const figureSelect = el("select", { id: "bench-figures", multiple: true, size: 8,
    onchange: (e) => { state.figures = [...e.target.selectedOptions].map((o) => o.value); draw(); } });

  function draw() {
    try {
      const mine = runs.filter((r) => r.name === state.name);
      const paths = [...new Set(mine.flatMap((r) => Object.keys(r.numbers)))].sort();
      if (!state.figures.length || !state.figures.every((f) => paths.includes(f))) state.figures = [preferredFigure(paths)];
      figureSelect.replaceChildren(...paths.map((p) => el("option", { value: p, selected: state.figures.includes(p) }, p)));
      const series = state.figures.map((f) => {
        const having = mine.filter((r) => Number.isFinite(r.numbers[f]));
        return { label: f, x: having.map((r) => r.id), y: having.map((r) => r.numbers[f]) };
      });
      const figure = chart({ id: "bench-chart", xLabel: "run", yLabel: state.figures.length === 1 ? state.figures[0] : "",
        series, log: false, integerX: true, caption: `${mine.length} run(s) of vmc bench ${state.name}; compare runs only at a similar ${REFERENCE}` });
      const rows = mine.slice().reverse();
      holder.replaceChildren(figure.node, table([
        { label: "run", key: "id" },
        { label: "when", render: (r) => new Date(r.created_at).toLocaleString() },
        { label: "commit", key: "commit" },
        { label: REFERENCE, render: (r) => formatNumber(r.numbers[REFERENCE]) },
        ...state.figures.map((f) => ({ label: f, render: (r) => formatNumber(r.numbers[f]) })),
      ], rows, { id: "bench-runs-body" }));
    } catch (err) {
      holder.replaceChildren(errorBox(err));
    }
  }
  draw();
  return { node: el("section", { id: "benchmarks" }, el("h2", {}, "Benchmarks"),
    el("form", { class: "filters", onsubmit: (e) => e.preventDefault() },
      el("label", {}, "benchmark ", nameSelect), el("label", {}, "figures ", figureSelect)), holder) };
}
