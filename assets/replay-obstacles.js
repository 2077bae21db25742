// ---- several obstacles ------------------------------------------------------------------------
// Inlined by src/views/page.rs only for a run with several obstacles, so that the page of a
// one-obstacle run stays as it was. The code above draws obstacle 0 (D.obstacle, its D in D.D)
// and every robot's estimate of it; this draws the others from D.obstacles (each obstacle's track,
// by id), D.Ds (each one's safety distance, m) and D.estimates (the main robot's estimate of each,
// per step), labels every obstacle, and plots the main robot against each. It wraps a few of the
// functions above, which are looked up by name when called.
D.obstacle = D.obstacles[0];
const M = D.obstacles.length;
// Obstacle j's line in the plots: one dash pattern each (px), repeating.
const OBSTACLE_DASH = [[], [7, 4], [2, 3], [10, 3, 2, 3]];
function obstacleOf(j, k) {
  const t = D.obstacles[j], px = at(t.px, k), py = at(t.py, k);
  return px === null || py === null ? null : { px, py, vx: at(t.vx, k), vy: at(t.vy, k) };
}
// The main robot's estimate of obstacle j at step k (mean and position covariance), if it had one.
function estimateOf(j, k) {
  const e = D.estimates[j], ex = at(e.ex, k);
  return ex === null ? null : { ex, ey: at(e.ey, k), cxx: at(e.cxx, k), cxy: at(e.cxy, k), cyy: at(e.cyy, k) };
}
function obstacleTrack(j) {
  const pts = [];
  for (let k = 0; k < S; k++) { const o = obstacleOf(j, k); if (o) pts.push([o.px, o.py]); }
  return pts;
}
// The robot's distance to obstacle j at step k, m.
function distanceTo(r, j, k) {
  const s = robotState(r, k), o = obstacleOf(j, k);
  return s && o ? Math.hypot(s.px - o.px, s.py - o.py) : null;
}
function errorOf(j, k) {
  const e = estimateOf(j, k), o = obstacleOf(j, k);
  return e && o ? Math.hypot(e.ex - o.px, e.ey - o.py) : null;
}

// The view holds every obstacle with its own circle.
const boundsOfObstacle0 = computeBounds;
computeBounds = function () {
  boundsOfObstacle0();
  const pad = 0.06 * Math.max(bounds.x1 - bounds.x0, bounds.y1 - bounds.y0, 1);
  for (let j = 1; j < M; j++) {
    for (let k = 0; k < S; k++) {
      const o = obstacleOf(j, k), r = D.Ds[j] + pad;
      if (!o) continue;
      bounds = { x0: Math.min(bounds.x0, o.px - r), x1: Math.max(bounds.x1, o.px + r), y0: Math.min(bounds.y0, o.py - r), y1: Math.max(bounds.y1, o.py + r) };
    }
  }
  view = { zoom: 1, cx: 0.5 * (bounds.x0 + bounds.x1), cy: 0.5 * (bounds.y0 + bounds.y1) };
};

// draw() paints the grid first: the other obstacles go right above it, under the robots.
const gridAlone = grid;
grid = function () {
  gridAlone();
  const dpr = window.devicePixelRatio || 1;
  for (let j = 1; j < M; j++) {
    if (layers.paths[1]) {
      const track = obstacleTrack(j);
      line(track, "rgba(34,34,34,0.35)", 1.5 * dpr, [5, 4]);
      if (track.length) marker(track[0][0], track[0][1], "start", OBSTACLE);
    }
    if (layers.ticks[1]) for (let k = ticksEvery; k < S; k += ticksEvery) { const o = obstacleOf(j, k); if (o) dot(o.px, o.py, 2 * dpr, OBSTACLE); }
    const o = obstacleOf(j, step), e = estimateOf(j, step);
    if (layers.obstacle[1] && o) {
      const [sx, sy] = toScreen(o.px, o.py);
      ctx.beginPath(); ctx.arc(sx, sy, D.Ds[j] * scale(), 0, 2 * Math.PI); ctx.setLineDash([8 * dpr, 5 * dpr]); ctx.strokeStyle = SAFETY; ctx.lineWidth = 2 * dpr; ctx.stroke(); ctx.setLineDash([]);
      ctx.fillStyle = "rgba(200,30,30,0.06)"; ctx.fill();
      dot(o.px, o.py, 6 * dpr, OBSTACLE);
      if (o.vx !== null) line([[o.px, o.py], [o.px + o.vx, o.py + o.vy]], OBSTACLE, 2 * dpr);
    }
    if (layers.estimates[1] && e) {
      ellipse(e.ex, e.ey, e.cxx, e.cxy, e.cyy, 2, color(0), 2.5 * dpr);
      const [sx, sy] = toScreen(e.ex, e.ey), c = 6 * dpr;
      ctx.strokeStyle = color(0); ctx.lineWidth = 2.5 * dpr; ctx.beginPath(); ctx.moveTo(sx - c, sy); ctx.lineTo(sx + c, sy); ctx.moveTo(sx, sy - c); ctx.lineTo(sx, sy + c); ctx.stroke();
    }
  }
  if (layers.labels[1]) {
    ctx.fillStyle = OBSTACLE; ctx.font = `bold ${12 * dpr}px sans-serif`;
    for (let j = 0; j < M; j++) { const o = obstacleOf(j, step); if (o) { const [sx, sy] = toScreen(o.px, o.py); ctx.fillText(`obstacle ${j}`, sx + 9 * dpr, sy + 16 * dpr); } }
  }
};

// The distance and estimate-error plots: the main robot against every obstacle, a line each.
const prepPlotsOfObstacle0 = prepPlots;
prepPlots = function () {
  prepPlotsOfObstacle0();
  const each = (f) => D.obstacles.map((_, j) => { const v = []; for (let k = 0; k < S; k++) v.push(f(j, k)); return v; });
  plots.distance.each = each((j, k) => distanceTo(0, j, k));
  plots.error.each = each(errorOf);
};
function obstacleLines(f, series) {
  series.forEach((v, j) => {
    f.g.setLineDash(OBSTACLE_DASH[j % OBSTACLE_DASH.length].map((d) => d * f.dpr)); polyline(f.g, f.X, f.Y, v, color(0), 2 * f.dpr); f.g.setLineDash([]);
    let k = v.length - 1; while (k >= 0 && v[k] === null) k--;
    if (k >= 0) { const label = String(j); f.g.fillStyle = color(0); f.g.fillText(label, f.X(k) - f.g.measureText(label).width - 3 * f.dpr, f.Y(v[k]) - 4 * f.dpr); }
  });
}
// The status plot is drawn as before; the other two again, over theirs.
const drawPlotsOfObstacle0 = drawPlots;
drawPlots = function () {
  drawPlotsOfObstacle0();
  let p = plots.distance, f = plotFrame(p, maxOf(...p.each, D.Ds));
  // One line per distinct D, its label after the previous one's (the lines may lie close).
  let labelAt = f.m.l + 4 * f.dpr;
  for (const d of [...new Set(D.Ds)]) {
    f.g.setLineDash([6 * f.dpr, 4 * f.dpr]); polyline(f.g, f.X, f.Y, p.each[0].map(() => d), SAFETY, 1.5 * f.dpr); f.g.setLineDash([]);
    const ids = D.Ds.flatMap((x, j) => (x === d ? [j] : [])), label = `D = ${d} m (obstacle${ids.length > 1 ? "s" : ""} ${ids.join(", ")})`;
    f.g.fillStyle = SAFETY; f.g.fillText(label, labelAt, f.Y(d) - 3 * f.dpr); labelAt += f.g.measureText(label).width + 12 * f.dpr;
  }
  obstacleLines(f, p.each); cursor(f);
  p = plots.error; f = plotFrame(p, maxOf(...p.each));
  obstacleLines(f, p.each); cursor(f);
};

// The read-out and the scene's label name the obstacle each figure is about.
const updateTextOfObstacle0 = updateText;
updateText = function () {
  updateTextOfObstacle0();
  const body = document.querySelector("#readout tbody"), th = (k) => body.querySelector(`[data-field=${k}]`).previousElementSibling;
  th("ex").textContent = "Estimate of obstacle 0: x, m"; th("ey").textContent = "Estimate of obstacle 0: y, m";
  th("error").textContent = "Estimate error, obstacle 0, m"; th("sigma").textContent = "1\u03c3 (major axis), obstacle 0, m";
  th("distance").textContent = "Distance to obstacle 0, m";
  const rows = [];
  for (let j = 1; j < M; j++) rows.push([`distance${j}`, `Distance to obstacle ${j}, m`, fmt(distanceTo(focus, j, step))]);
  // The page holds the observers' estimates of obstacle 0 only.
  if (focus === 0) for (let j = 1; j < M; j++) rows.push([`error${j}`, `Estimate error, obstacle ${j}, m`, fmt(errorOf(j, step))]);
  th("status").parentElement.insertAdjacentHTML("beforebegin", rows.map(([k, label, v]) => `<tr><th scope="row">${label}</th><td data-field="${k}">${v}</td></tr>`).join(""));
  const main = robotState(0, step), ds = D.obstacles.map((_, j) => fmt(distanceTo(0, j, step))).join(", ");
  scene.setAttribute("aria-label", `Step ${step} of ${S - 1}: main robot at (${fmt(main && main.px)}, ${fmt(main && main.py)}) m, ${ds} m from obstacles ${D.obstacles.map((_, j) => j).join(", ")}`);
};
const buildControlsOfObstacle0 = buildControls;
buildControls = function () {
  buildControlsOfObstacle0();
  const sub = document.getElementById("subtitle");
  sub.textContent = sub.textContent.replace(`safety distance D = ${D.D} m`, `${M} obstacles, safety distances D = ${D.Ds.join(", ")} m`);
  document.getElementById("plot-distance").previousElementSibling.textContent = "Distance to each obstacle (main robot), m";
  document.getElementById("error-title").textContent = "Estimate error of each obstacle (main robot), m";
  document.getElementById("symbols").insertAdjacentHTML("beforeend", ` ${M} obstacles, labelled by id, each with its own D; the estimates of obstacle 0 are every robot's, of the others the main robot's. In the plots, one line per obstacle, labelled by id.`);
};
const hoverOfObstacle0 = hover;
hover = function (e, p) {
  hoverOfObstacle0(e, p);
  const tip = document.getElementById("tooltip");
  tip.innerHTML = tip.innerHTML.replace("estimate error", "obstacle 0: estimate error");
};
