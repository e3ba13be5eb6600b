// One chart component for every figure of the dashboard (loss curves, quality CDFs, benchmark figures), drawn by
// uPlot (web/vendor/uplot, vendored from npm): ticks and grid on both axes, a legend, a log scale (losses, or at
// the reader's choice), and a tooltip with each series' value nearest the pointer.
import uPlot from "../vendor/uplot/uPlot.esm.js";
import { el } from "../dom.js";

const COLORS = ["#2c6fbb", "#c0392b", "#1a7f37", "#8e44ad", "#d35400", "#16a085", "#7f8c8d", "#b7950b"];
const DEFAULT_WIDTH = 720;
const INTEGER_INCREMENTS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000];

// A number as a person reads it: 4 significant digits, exponent form when very large or small.
export function formatNumber(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  if (Number.isInteger(v) && Math.abs(v) < 1e7) return String(v);
  const a = Math.abs(v);
  const short = Number(v.toPrecision(4));
  return a !== 0 && (a < 1e-3 || a >= 1e7) ? short.toExponential() : String(short);
}

// Axis labels: uPlot passes null for the ticks it leaves unlabelled (the crowded ones of a log scale).
const tickLabels = (u, values) => values.map((v) => (v === null || v === undefined ? "" : formatNumber(v)));

// The index of the point of sorted `xs` nearest to `x` (-1 when there are none).
function nearest(xs, x) {
  if (!xs.length) return -1;
  let lo = 0, hi = xs.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (xs[mid] < x) lo = mid + 1; else hi = mid;
  }
  return lo > 0 && Math.abs(xs[lo - 1] - x) <= Math.abs(xs[lo] - x) ? lo - 1 : lo;
}

// `log`: true, false, or "positive" (log when every value is above zero: losses).
function wantsLog(series, log) {
  if (log !== "positive") return Boolean(log);
  const ys = series.flatMap((s) => s.y).filter(Number.isFinite);
  return ys.length > 0 && ys.every((v) => v > 0);
}

// uPlot's aligned data: one x array (the union of every series' x) and one y array per series; a series has no
// value (undefined, spanned over) where another has a point. A log scale leaves non-positive values out.
function aligned(series, log) {
  const tables = series.map((s) => [s.x, s.y.map((v) => (Number.isFinite(v) && (!log || v > 0) ? v : null))]);
  if (!tables.length) return [[]];
  return uPlot.join(tables, tables.map(() => [0, 0]));  // 0: a null becomes a gap that lines span
}

function tooltipPlugin(xLabel, getSeries) {
  const tip = el("div", { class: "chart-tooltip", hidden: true, role: "status" });
  return {
    hooks: {
      init: (u) => u.over.append(tip),
      setCursor: (u) => {
        const { left, top, idx } = u.cursor;
        if (idx === null || idx === undefined || left < 0) { tip.hidden = true; return; }
        const x = u.posToVal(left, "x");
        const rows = [el("div", { class: "chart-tooltip-x" }, `${xLabel} ${formatNumber(u.data[0][idx])}`)];
        getSeries().forEach((s, i) => {
          if (!u.series[i + 1].show) return;
          const j = nearest(s.x, x);
          if (j < 0) return;
          rows.push(el("div", { dataset: { series: s.label } },
            el("span", { style: `color:${COLORS[i % COLORS.length]}` }, "● "),
            `${s.label} ${formatNumber(s.y[j])}`, s.x[j] !== u.data[0][idx] ? ` (at ${formatNumber(s.x[j])})` : ""));
        });
        tip.replaceChildren(...rows);
        tip.hidden = false;
        // Keep the box inside the plot: left of the pointer on the right half, below it on the upper half.
        const right = left > u.over.clientWidth / 2;
        tip.style.left = right ? "" : `${left + 12}px`;
        tip.style.right = right ? `${u.over.clientWidth - left + 12}px` : "";
        tip.style.top = `${Math.min(top + 12, Math.max(0, u.over.clientHeight - 80))}px`;
      },
    },
  };
}

// A chart of `series` ([{label, x: [...], y: [...]}], x ascending). Returns { node, update(series, caption) }:
// update redraws with new data (a running job's curve), the axes and legend staying as they are.
// `integerX`: ticks on whole numbers only (runs, shards), never between them.
export function chart({ id, xLabel = "step", yLabel = "", series = [], log = false, height = 260, caption = "", integerX = false }) {
  let current = series;
  let useLog = wantsLog(series, log);
  let plot = null;
  const box = el("div", { class: "chart", id, dataset: { log: String(useLog) } });
  const note = el("p", { class: "muted chart-caption" }, caption);
  const logBox = el("input", { type: "checkbox", checked: useLog, onchange: (e) => { useLog = e.target.checked; build(); } });
  const node = el("figure", { class: "chart-box" }, box,
    el("figcaption", {}, note, el("label", { class: "muted" }, logBox, " log scale")));

  function describe() {
    box.dataset.series = current.map((s) => s.label).join(",");
    box.dataset.lastX = String(Math.max(...current.map((s) => (s.x.length ? s.x[s.x.length - 1] : -Infinity))));
    box.dataset.log = String(useLog);
  }

  function build() {
    if (plot) plot.destroy();
    const width = box.clientWidth || DEFAULT_WIDTH;
    plot = new uPlot({
      width,
      height,
      cursor: { drag: { x: true, y: false }, points: { size: 6 } },
      legend: { live: true },
      scales: { x: { time: false }, y: useLog ? { distr: 3, log: 10 } : { auto: true } },
      axes: [
        { label: xLabel, grid: { show: true, stroke: "#eee" }, ticks: { show: true }, values: tickLabels,
          ...(integerX ? { incrs: INTEGER_INCREMENTS } : {}) },
        { label: yLabel, grid: { show: true, stroke: "#eee" }, ticks: { show: true }, size: 64, values: tickLabels },
      ],
      series: [
        { label: xLabel, value: (u, v) => formatNumber(v) },
        ...current.map((s, i) => ({
          label: s.label, stroke: COLORS[i % COLORS.length], width: 1.5, spanGaps: true,
          points: { show: s.x.length <= 60 }, value: (u, v) => formatNumber(v),
        })),
      ],
      plugins: [tooltipPlugin(xLabel, () => current)],
    }, aligned(current, useLog), box);
    logBox.checked = useLog;
    describe();
  }

  function update(next, text) {
    if (text !== undefined) note.textContent = text;
    const sameSeries = plot && next.length === current.length && next.every((s, i) => s.label === current[i].label);
    current = next;
    if (sameSeries) { plot.setData(aligned(current, useLog)); describe(); } else build();
  }

  // The width of the page decides the chart's (the node is not in the page until the caller places it).
  new ResizeObserver(() => {
    if (plot && box.clientWidth && Math.abs(box.clientWidth - plot.width) > 2) plot.setSize({ width: box.clientWidth, height });
  }).observe(box);
  build();
  return { node, update };
}
