// A loss-curve chart in SVG: one polyline per metric, log scale when the values span decades.
import { el, svg } from "../dom.js";

const COLORS = ["#2c6fbb", "#c0392b", "#1a7f37", "#8e44ad", "#d35400", "#16a085"];

export function lineChart(series, { width = 640, height = 260 } = {}) {
  const names = Object.keys(series);
  if (!names.length) return el("p", { class: "muted" }, "no metrics yet");
  const all = names.flatMap((n) => series[n]);
  const steps = all.map((p) => p.step);
  const values = all.map((p) => p.value).filter(Number.isFinite);
  const positive = values.every((v) => v > 0);
  const logScale = positive && Math.max(...values) / Math.min(...values) > 100;
  const f = (v) => (logScale ? Math.log10(v) : v);
  const x0 = Math.min(...steps), x1 = Math.max(...steps, x0 + 1);
  const y0 = Math.min(...values.map(f)), y1 = Math.max(...values.map(f), y0 + 1e-9);
  const pad = { l: 56, r: 12, t: 10, b: 28 };
  const X = (s) => pad.l + ((s - x0) / (x1 - x0)) * (width - pad.l - pad.r);
  const Y = (v) => height - pad.b - ((f(v) - y0) / (y1 - y0)) * (height - pad.t - pad.b);
  const label = (v) => (logScale ? (10 ** v).toPrecision(3) : v.toPrecision(3));
  const chart = svg("svg", { viewBox: `0 0 ${width} ${height}`, class: "chart", role: "img" },
    svg("line", { x1: pad.l, y1: height - pad.b, x2: width - pad.r, y2: height - pad.b, class: "axis" }),
    svg("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: height - pad.b, class: "axis" }),
    svg("text", { x: 4, y: pad.t + 8, class: "tick" }, document.createTextNode(label(y1))),
    svg("text", { x: 4, y: height - pad.b, class: "tick" }, document.createTextNode(label(y0))),
    svg("text", { x: pad.l, y: height - 8, class: "tick" }, document.createTextNode(`step ${x0}`)),
    svg("text", { x: width - pad.r - 70, y: height - 8, class: "tick" }, document.createTextNode(`step ${x1}`)),
    names.map((n, i) => svg("polyline", {
      class: "series", "data-metric": n, fill: "none", stroke: COLORS[i % COLORS.length], "stroke-width": 1.5,
      points: series[n].filter((p) => Number.isFinite(p.value)).map((p) => `${X(p.step)},${Y(p.value)}`).join(" "),
    })));
  const legend = el("div", { class: "legend" }, names.map((n, i) =>
    el("span", { style: `color:${COLORS[i % COLORS.length]}` }, `■ ${n} `)),
  logScale ? el("span", { class: "muted" }, "(log scale)") : null);
  return el("div", { class: "chart-box" }, chart, legend);
}
