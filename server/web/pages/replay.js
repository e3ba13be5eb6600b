// The in-page replay of an episode (a rollout or a demonstration): its configuration and outcome, each camera's
// recorded frames with the policy's keypoints drawn over them, and a time slider.
import { get } from "../api.js";
import { el, fmt } from "../dom.js";

const PLACEHOLDER = { width: 160, height: 120 };  // canvas for keypoints of a rollout that rendered no images

function drawPoints(ctx, points, scale) {
  ctx.lineWidth = 1.5;
  points.forEach((p, i) => {
    if (!p) return;
    ctx.beginPath();
    ctx.arc(p[0] * scale.x, p[1] * scale.y, 3.5, 0, 2 * Math.PI);
    ctx.fillStyle = `hsl(${(i * 360) / points.length}, 90%, 55%)`;
    ctx.strokeStyle = "#000";
    ctx.fill();
    ctx.stroke();
  });
}

function info(attrs, replay) {
  const cfg = attrs.object_config || {};
  const rows = [
    ["task", attrs.task], ["source", attrs.source], ["seed", attrs.seed],
    ["configuration", cfg.x === undefined ? "–"
      : `x ${(100 * cfg.x).toFixed(1)} cm, y ${(100 * cfg.y).toFixed(1)} cm, yaw ${Number(cfg.yaw_deg).toFixed(1)}°`],
    ["success", attrs.success === undefined ? "–" : attrs.success ? "yes" : "no"],
    ["termination", attrs.termination],
    ["translation error", attrs.translation_error_m === undefined ? "–" : `${(100 * attrs.translation_error_m).toFixed(2)} cm`],
    ["rotation error", attrs.rotation_error_deg === undefined ? "–" : `${fmt(attrs.rotation_error_deg, 2)}°`],
    ["frames", `${replay.frame_count}${replay.time_s.length ? ` (${fmt(replay.time_s.at(-1), 1)} s)` : ""}`],
    ["policy keypoints", replay.has_keypoints ? "recorded" : "none"],
    // The policy by its artifact (a download link), never by where the server keeps the file.
    ["policy", replay.policy_artifact_id === null || replay.policy_artifact_id === undefined ? null
      : el("a", { id: "replay-policy", href: `/api/v1/artifacts/${replay.policy_artifact_id}/download` },
        `artifact #${replay.policy_artifact_id} (download)`)],
    ["evaluation", replay.evaluation_id === null || replay.evaluation_id === undefined ? null
      : el("a", { href: `#/evaluations/${replay.evaluation_id}` }, `evaluation #${replay.evaluation_id}`)],
  ];
  return el("table", { class: "kv", id: "replay-info" }, el("tbody", {},
    rows.filter(([, v]) => v !== undefined && v !== null).map(([k, v]) => el("tr", {}, el("th", {}, k),
      el("td", {}, v instanceof Node ? v : String(v))))));
}

export async function replayPage(episodeId, evaluationId) {
  const [episode, replay] = await Promise.all([get(`/episodes/${episodeId}`), get(`/episodes/${episodeId}/replay`)]);
  const back = evaluationId
    ? el("a", { href: `#/evaluations/${evaluationId}` }, `← evaluation #${evaluationId}`)
    : el("a", { href: "#/episodes" }, "← episodes");
  const last = Math.max(0, replay.frame_count - 1);
  const slider = el("input", { type: "range", id: "replay-slider", min: 0, max: last, value: 0, step: 1 });
  const clock = el("span", { id: "replay-time", class: "muted" });
  const views = [];
  for (const cam of replay.cameras) {
    const canvas = el("canvas", { width: cam.width, height: cam.height, class: "frame", dataset: { camera: cam.name } });
    views.push({ cam, canvas, points: replay.keypoints ? replay.keypoints[cam.name] : null, images: new Map() });
  }
  if (!replay.cameras.length && replay.keypoints_unit) {
    const canvas = el("canvas", { ...PLACEHOLDER, class: "frame blank", dataset: { camera: "policy" } });
    const unit = replay.keypoints_unit.map((frame) => frame.map(([u, v]) =>
      [((u + 1) / 2) * PLACEHOLDER.width - 0.5, ((v + 1) / 2) * PLACEHOLDER.height - 0.5]));
    views.push({ cam: { name: "policy camera (not rendered)", ...PLACEHOLDER }, canvas, points: unit, blank: true });
  }
  let shown = -1;

  function image(view, t) {
    if (!view.images.has(t)) {
      const img = new Image();
      img.src = `/api/v1/episodes/${episodeId}/image?camera=${encodeURIComponent(view.cam.name)}&frame=${t}`;
      view.images.set(t, img);
    }
    return view.images.get(t);
  }

  function show(t) {
    shown = t;
    clock.textContent = `frame ${t}/${last}${replay.time_s[t] !== undefined ? ` · t = ${replay.time_s[t].toFixed(2)} s` : ""}`;
    for (const view of views) {
      const ctx = view.canvas.getContext("2d");
      const paint = (img) => {
        if (shown !== t) return;
        if (img) ctx.drawImage(img, 0, 0, view.canvas.width, view.canvas.height);
        else { ctx.fillStyle = "#333"; ctx.fillRect(0, 0, view.canvas.width, view.canvas.height); }
        if (view.points && view.points[t]) drawPoints(ctx, view.points[t], { x: 1, y: 1 });
        view.canvas.dataset.frame = String(t);
        view.canvas.dataset.keypoints = String(view.points && view.points[t] ? view.points[t].filter(Boolean).length : 0);
      };
      if (view.blank) { paint(null); continue; }
      const img = image(view, t);
      if (img.complete && img.naturalWidth) paint(img);
      else img.onload = () => paint(img);
    }
  }

  let playing = null;
  const play = el("button", { type: "button", id: "replay-play", onclick: () => {
    if (playing) { clearInterval(playing); playing = null; play.textContent = "▶ play"; return; }
    play.textContent = "❚❚ pause";
    playing = setInterval(() => {
      const next = (Number(slider.value) + 1) % (last + 1);
      slider.value = String(next);
      show(next);
    }, 100);
  } }, "▶ play");
  slider.addEventListener("input", () => show(Number(slider.value)));

  const frames = views.length
    ? el("div", { class: "frames" }, views.map((v) => el("figure", {}, v.canvas, el("figcaption", {}, v.cam.name))))
    : el("p", { class: "muted", id: "replay-no-frames" }, "this episode recorded no camera images");
  const node = el("section", { id: "replay" }, el("p", {}, back),
    el("h2", {}, `Replay · episode #${episodeId} `, el("span", { class: "muted" }, `${episode.source}, ${episode.split}`)),
    info(replay.attrs, replay), frames,
    replay.frame_count ? el("div", { class: "slider" }, play, slider, clock) : null);
  if (replay.frame_count) show(0);
  return { node, stop: () => playing && clearInterval(playing) };
}
