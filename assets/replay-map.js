// ---- the map ---------------------------------------------------------------------------------
// Inlined by src/views/page.rs only for a run with a map (`[map]` of scenario.toml), so that the
// page of a run without one stays as it was. D.map holds each shape's vertices, m, as
// [x1, y1, x2, y2, ...]: a wall with a thickness as its rectangle, a wall of none as its two ends,
// a polygon as its corners. The shapes are filled grey right above the grid, under everything
// that moves, through the same world-to-screen transform; the view holds them. It wraps a few of
// the functions above, which are looked up by name when called (the code for several obstacles,
// inlined after this, wraps them again: its obstacles are drawn over the map).
const MAP_FILL = "#b4b4b4", MAP_EDGE = "#787878";
layers.map = ["Map", true];
// Shape i's vertices as [x, y] pairs, m.
function mapShape(i) {
  const v = D.map[i], pts = [];
  for (let k = 0; k + 1 < v.length; k += 2) pts.push([v[k], v[k + 1]]);
  return pts;
}

// The view holds the whole map too, with a margin of 3 % of the map's span.
const boundsWithoutMap = computeBounds;
computeBounds = function () {
  boundsWithoutMap();
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (let i = 0; i < D.map.length; i++) for (const [x, y] of mapShape(i)) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  if (!isFinite(x0)) return;
  const pad = 0.03 * Math.max(x1 - x0, y1 - y0, 1);
  bounds = { x0: Math.min(bounds.x0, x0 - pad), x1: Math.max(bounds.x1, x1 + pad), y0: Math.min(bounds.y0, y0 - pad), y1: Math.max(bounds.y1, y1 + pad) };
  view = { zoom: 1, cx: 0.5 * (bounds.x0 + bounds.x1), cy: 0.5 * (bounds.y0 + bounds.y1) };
};

// draw() paints the grid first: the map goes right above it, under the rest. A polygon is filled
// and outlined (1 px, so that a thin wall shows however far out the view is); a wall of no
// thickness is a 2 px line.
const gridWithoutMap = grid;
grid = function () {
  gridWithoutMap();
  if (!layers.map[1]) return;
  const dpr = window.devicePixelRatio || 1;
  ctx.setLineDash([]); ctx.strokeStyle = MAP_EDGE; ctx.fillStyle = MAP_FILL;
  for (let i = 0; i < D.map.length; i++) {
    const pts = mapShape(i);
    if (pts.length < 2) continue;
    ctx.beginPath();
    pts.forEach(([x, y], k) => { const [sx, sy] = toScreen(x, y); k ? ctx.lineTo(sx, sy) : ctx.moveTo(sx, sy); });
    if (pts.length > 2) { ctx.closePath(); ctx.fill(); }
    ctx.lineWidth = (pts.length > 2 ? 1 : 2) * dpr; ctx.stroke();
  }
};

const buildControlsWithoutMap = buildControls;
buildControls = function () {
  buildControlsWithoutMap();
  document.getElementById("symbols").insertAdjacentHTML("beforeend", ` <span style="color:${MAP_EDGE}">&#9632;</span> grey: the map's walls and polygons (${D.map.length} shape${D.map.length === 1 ? "" : "s"}).`);
};
