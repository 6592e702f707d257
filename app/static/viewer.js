// sphere-dp viewer: pick a table, press on the plane for a start, drag for its heading psi;
// the closed-loop path, polished (and, on a toggle, the table's own path before the polish; for
// paper-mode tables the open-loop and grid paths too) come from POST /v1/tables/{name}/path,
// the cost-to-go picture from POST /v1/tables/{name}/controls.
// A relative table serves any goal: "click sets goal" moves it (world coordinates), the dashed
// circle is the table's range around it. A room's walls and obstacles are drawn solid, the
// clearance the contact point keeps from them dashed (GET /v1/tables/{name}: "room").
"use strict";

const $ = (id) => document.getElementById(id);
const plane = $("plane");
const ctx = plane.getContext("2d");
const COLORS = { closed_loop: "#1f6feb", table: "#8250df", open_loop: "#d1242f", grid: "#2da44e" };
const COST_CELLS = 24;

let tables = [];
let meta = null;
let start = null; // {x, y, psi, phi}
let drag = null;
let paths = {};
let costMap = null;
let goal = null; // {x, y}: the table's fixed goal, or the one chosen for a relative table

async function getJSON(url, options) {
  const response = await fetch(url, options);
  const body = await response.json();
  if (!response.ok) throw new Error(describe(body));
  return body;
}

function describe(body) {
  if (Array.isArray(body.detail)) return body.detail.map((d) => d.msg).join("; ");
  return String(body.detail ?? "request failed");
}

function post(url, body) {
  return getJSON(url, {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: JSON.stringify(body),
  });
}

// ---------------------------------------------------------------- geometry

// the plane shown: the workspace box (a room's walls), or for a relative table a square around
// the origin
function extent() {
  if (meta.room) return [meta.room.x_m, meta.room.y_m];
  if (meta.kind !== "relative") return [meta.state_bounds.x_m, meta.state_bounds.y_m];
  const half = 1.6 * meta.range_m;
  return [[-half, half], [-half, half]];
}

function frame() {
  const [[x0, x1], [y0, y1]] = extent();
  const pad = 0.08 * Math.max(x1 - x0, y1 - y0);
  const size = Math.max(x1 - x0, y1 - y0) + 2 * pad;
  return { x0: x0 - pad, y0: y0 - pad, size };
}

function toCanvas(x, y) {
  const f = frame();
  return [((x - f.x0) / f.size) * plane.width, plane.height - ((y - f.y0) / f.size) * plane.height];
}

function toWorld(px, py) {
  const f = frame();
  return [f.x0 + (px / plane.width) * f.size, f.y0 + ((plane.height - py) / plane.height) * f.size];
}

function eventWorld(event) {
  const rect = plane.getBoundingClientRect();
  const px = ((event.clientX - rect.left) / rect.width) * plane.width;
  const py = ((event.clientY - rect.top) / rect.height) * plane.height;
  return toWorld(px, py);
}

// the direction of rolling at heading psi (eq. 10-11 with phi = 0): (-sin psi, cos psi)
function headingOf(dx, dy) {
  return Math.atan2(-dx, dy);
}

// ---------------------------------------------------------------- drawing

function draw() {
  ctx.clearRect(0, 0, plane.width, plane.height);
  if (!meta) return;
  if (costMap) drawCostMap();
  ctx.setLineDash([6, 4]);
  ctx.strokeStyle = "#555";
  if (meta.kind === "relative") {
    const [gx, gy] = toCanvas(goal.x, goal.y);
    const radius = toCanvas(goal.x + meta.range_m, goal.y)[0] - gx;
    ctx.beginPath();
    ctx.arc(gx, gy, radius, 0, 2 * Math.PI);
    ctx.stroke();
  } else {
    const [[x0, x1], [y0, y1]] = [meta.state_bounds.x_m, meta.state_bounds.y_m];
    const [ax, ay] = toCanvas(x0, y1);
    const [bx, by] = toCanvas(x1, y0);
    ctx.strokeRect(ax, ay, bx - ax, by - ay);
  }
  ctx.setLineDash([]);
  if (meta.room) drawRoom(meta.room);
  document.body.dataset.obstacles = String(meta.room ? meta.room.obstacles.length : 0);
  const shown = ["grid", "open_loop", ...($("show-table-path").checked ? ["table"] : []), "closed_loop"];
  for (const mode of shown) {
    if (paths[mode]) drawPath(paths[mode], COLORS[mode], mode !== "closed_loop");
  }
  drawGoal();
  if (start) drawArrow(start.x, start.y, start.psi, "#000");
}

function drawCostMap() {
  const { xs, ys, values, max } = costMap;
  const dx = (xs[1] - xs[0]) / 2;
  const dy = (ys[1] - ys[0]) / 2;
  values.forEach((value, index) => {
    const x = xs[Math.floor(index / ys.length)];
    const y = ys[index % ys.length];
    const [px0, py0] = toCanvas(x - dx, y + dy);
    const [px1, py1] = toCanvas(x + dx, y - dy);
    if (value === null) {
      ctx.fillStyle = "#d8d8d8";
    } else {
      const level = Math.sqrt(value / max); // light = cheap, dark = dear
      ctx.fillStyle = `hsl(${210 - 180 * level}, 70%, ${92 - 45 * level}%)`;
    }
    ctx.fillRect(px0, py0, px1 - px0 + 0.5, py1 - py0 + 0.5);
  });
}

// a room: its walls, each obstacle's outline (filled) and its clearance zone (dashed)
function drawRoom(room) {
  const c = room.clearance_m;
  const [[x0, x1], [y0, y1]] = [room.x_m, room.y_m];
  const [ax, ay] = toCanvas(x0, y1);
  const [bx, by] = toCanvas(x1, y0);
  ctx.lineWidth = 3;
  ctx.strokeStyle = "#333";
  ctx.strokeRect(ax, ay, bx - ax, by - ay);
  ctx.lineWidth = 1;
  const scale = toCanvas(1, 0)[0] - toCanvas(0, 0)[0];
  for (const o of room.obstacles) {
    ctx.fillStyle = "#6e7781";
    ctx.strokeStyle = "#333";
    ctx.beginPath();
    if (o.shape === "disc") {
      const [cx, cy] = toCanvas(...o.centre_m);
      ctx.arc(cx, cy, o.radius_m * scale, 0, 2 * Math.PI);
      ctx.fill();
      ctx.setLineDash([5, 4]);
      ctx.beginPath();
      ctx.arc(cx, cy, (o.radius_m + c) * scale, 0, 2 * Math.PI);
    } else {
      const [px, py] = toCanvas(o.x_m[0], o.y_m[1]);
      const [w, h] = [(o.x_m[1] - o.x_m[0]) * scale, (o.y_m[1] - o.y_m[0]) * scale];
      ctx.fillRect(px, py, w, h);
      ctx.setLineDash([5, 4]);
      ctx.beginPath();
      ctx.roundRect(px - c * scale, py - c * scale, w + 2 * c * scale, h + 2 * c * scale, c * scale);
    }
    ctx.stroke();
    ctx.setLineDash([]);
  }
}

// whether the contact point (x, y) is within a room's clearance of an obstacle
function blocked(x, y) {
  if (!meta.room) return false;
  const c = meta.room.clearance_m;
  return meta.room.obstacles.some((o) => {
    if (o.shape === "disc") return Math.hypot(x - o.centre_m[0], y - o.centre_m[1]) < o.radius_m + c;
    const ex = Math.max(o.x_m[0] - x, 0, x - o.x_m[1]);
    const ey = Math.max(o.y_m[0] - y, 0, y - o.y_m[1]);
    return Math.hypot(ex, ey) < c;
  });
}

function drawGoal() {
  const [gx, gy] = toCanvas(goal.x, goal.y);
  ctx.fillStyle = "#000";
  ctx.beginPath();
  for (let i = 0; i < 10; i += 1) {
    const r = i % 2 ? 4 : 10;
    const a = (Math.PI / 5) * i - Math.PI / 2;
    ctx.lineTo(gx + r * Math.cos(a), gy + r * Math.sin(a));
  }
  ctx.closePath();
  ctx.fill();
}

function drawPath(path, color, dashed) {
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.setLineDash(dashed ? [5, 4] : []);
  ctx.beginPath();
  path.x.forEach((x, k) => ctx.lineTo(...toCanvas(x, path.y[k])));
  ctx.stroke();
  ctx.setLineDash([]);
  path.x.forEach((x, k) => drawArrow(x, path.y[k], path.psi[k], color, 0.035));
}

function drawArrow(x, y, psi, color, length = 0.08) {
  const [px, py] = toCanvas(x, y);
  const [qx, qy] = toCanvas(x - length * Math.sin(psi), y + length * Math.cos(psi));
  ctx.strokeStyle = color;
  ctx.fillStyle = color;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(px, py);
  ctx.lineTo(qx, qy);
  ctx.stroke();
  ctx.beginPath();
  ctx.arc(px, py, 3, 0, 2 * Math.PI);
  ctx.fill();
}

function plot(canvas, t, series) {
  const c = canvas.getContext("2d");
  c.clearRect(0, 0, canvas.width, canvas.height);
  const values = series.flatMap((s) => s.values);
  const lo = Math.min(0, ...values);
  const hi = Math.max(1e-9, ...values);
  const left = 34;
  const px = (time) => left + ((canvas.width - left - 8) * time) / t[t.length - 1];
  const py = (v) => canvas.height - 16 - ((canvas.height - 26) * (v - lo)) / (hi - lo);
  c.strokeStyle = "#999";
  c.beginPath();
  c.moveTo(px(0), py(0));
  c.lineTo(px(t[t.length - 1]), py(0));
  c.stroke();
  c.fillStyle = "#555";
  c.font = "10px system-ui";
  c.fillText(hi.toFixed(2), 2, py(hi) + 4);
  c.fillText(lo.toFixed(2), 2, py(lo));
  c.fillText(`t [s] 0 … ${t[t.length - 1]}`, canvas.width - 80, canvas.height - 3);
  series.forEach((s, i) => {
    c.strokeStyle = s.color;
    c.lineWidth = 2;
    c.beginPath();
    s.values.forEach((v, k) => {
      c.lineTo(px(t[k]), py(v));
      c.lineTo(px(t[k + 1]), py(v)); // controls are held over each stage
    });
    c.stroke();
    c.fillStyle = s.color;
    c.fillText(s.label, left + 6 + 90 * i, 10);
  });
}

// ---------------------------------------------------------------- state

function setStatus(text, kind) {
  const status = $("status");
  status.textContent = text;
  status.className = `status ${kind}`;
}

function fmt(value, digits = 4) {
  return value === null || value === undefined ? "–" : Number(value).toFixed(digits);
}

function report(path) {
  $("start-point").textContent = `(${fmt(start.x)}, ${fmt(start.y)}), psi ${fmt(start.psi, 3)}`;
  $("goal-point").textContent = `(${fmt(goal.x)}, ${fmt(goal.y)})`;
  $("end-point").textContent = `(${fmt(path.x.at(-1))}, ${fmt(path.y.at(-1))})`;
  $("terminal-error").textContent = `${fmt(path.terminal_error * 1000, 3)} mm`;
  $("cost").textContent = fmt(path.cost) + (path.refined ? " (polished)" : "");
  $("table-cost").textContent = paths.table ? fmt(paths.table.cost) : "–";
  document.body.dataset.refined = String(path.refined);
  $("energy").textContent = fmt(path.energy, 2);
  $("path-points").textContent = String(path.x.length);
  document.body.dataset.pathPoints = String(path.x.length);
  document.body.dataset.reached = String(path.reached);
  if (!path.feasible) {
    setStatus(
      `unreachable: the table's feasibility value V > 0 at this start, so no admissible ` +
        `controls reach the goal in T = ${meta.T} s; shown: the least-violating controls`,
      "bad",
    );
  } else if (path.reached && path.admissible) {
    setStatus("reached: the goal, with every state and control in bounds", "ok");
  } else {
    setStatus(`the table says reachable, but the closed loop ended ${fmt(path.terminal_error * 1000, 1)} mm away` +
      (path.admissible ? "" : " or left the bounds"), "bad");
  }
  plot($("rates"), path.t, [
    { values: path.theta_dot, color: "#1f6feb", label: "theta_dot" },
    { values: path.phi_dot, color: "#bf8700", label: "phi_dot" },
  ]);
  plot($("motors"), path.t, [
    { values: path.omega_shaft, color: "#1f6feb", label: "omega_shaft" },
    { values: path.omega_pendulum, color: "#bf8700", label: "omega_pendulum" },
  ]);
}

async function loadCostMap(psi) {
  costMap = null;
  // a relative table plans each state in several frames: too dear for a whole picture
  if (!$("show-cost").checked || meta.kind === "relative") return;
  const [x0, x1] = meta.state_bounds.x_m;
  const [y0, y1] = meta.state_bounds.y_m;
  const xs = [];
  const ys = [];
  for (let i = 0; i < COST_CELLS; i += 1) {
    xs.push(x0 + ((i + 0.5) * (x1 - x0)) / COST_CELLS);
    ys.push(y0 + ((i + 0.5) * (y1 - y0)) / COST_CELLS);
  }
  const phi = Number($("phi").value);
  const cells = xs.flatMap((x) => ys.map((y) => [x, y, psi, phi]));
  const states = cells.filter(([x, y]) => !blocked(x, y)); // a room's obstacles are refused
  const body = await post(`/v1/tables/${meta.name}/controls`, { states, method: "interpolated" });
  const costs = body.cost_to_go.values();
  const values = cells.map(([x, y]) => (blocked(x, y) ? null : costs.next().value));
  const finite = values.filter((c) => c !== null);
  costMap = { xs, ys, values, max: Math.max(1e-9, ...finite) };
}

async function requestPaths() {
  const modes = meta.mode === "paper" ? ["closed_loop", "open_loop", "grid"] : ["closed_loop"];
  setStatus("planning…", "");
  try {
    const request = (mode, refine) =>
      post(`/v1/tables/${meta.name}/path`, { start, mode, refine, ...(meta.kind === "relative" ? { goal } : {}) });
    const results = await Promise.all([...modes.map((mode) => request(mode, true)), request("closed_loop", false)]);
    paths = Object.fromEntries(modes.map((mode, i) => [mode, results[i]]));
    paths.table = results.at(-1);
    document.body.dataset.paths = String(modes.length);
    await loadCostMap(start.psi);
    report(paths.closed_loop);
  } catch (error) {
    paths = {};
    document.body.dataset.pathPoints = "0";
    setStatus(`refused: ${error.message}`, "bad");
  }
  draw();
}

async function selectTable() {
  meta = tables.find((t) => t.name === $("table").value);
  const [lo, hi] = meta.state_bounds.phi_rad;
  Object.assign($("phi"), { min: lo.toFixed(3), max: hi.toFixed(3) });
  start = null;
  paths = {};
  goal = { x: meta.goal.x, y: meta.goal.y };
  const relative = meta.kind === "relative";
  $("role-label").hidden = !relative;
  $("role").value = "start";
  $("show-cost").disabled = relative;
  $("goal-point").textContent = `(${fmt(goal.x)}, ${fmt(goal.y)})`;
  await loadCostMap(0);
  const range = relative ? `, any goal, starts within ${meta.range_m} m of it` : "";
  const dynamics = meta.dynamics === "zoh" ? "zoh dynamics (eq. 2, exact)" : "Euler dynamics (eq. 10-11)";
  setStatus(`table ${meta.name}: ${meta.kind}, ${meta.mode} mode, ${dynamics}, N = ${meta.N}, T = ${meta.T} s${range} — pick a start`, "");
  draw();
}

plane.addEventListener("mousedown", (event) => {
  if (!meta) return;
  const [x, y] = eventWorld(event);
  if ($("role").value === "goal") {
    goal = { x, y };
    $("goal-point").textContent = `(${fmt(goal.x)}, ${fmt(goal.y)})`;
    if (start) requestPaths();
    else draw();
    return;
  }
  drag = { x, y };
  start = { x, y, psi: 0, phi: Number($("phi").value) };
  draw();
});

plane.addEventListener("mousemove", (event) => {
  if (!drag) return;
  const [x, y] = eventWorld(event);
  if (Math.hypot(x - drag.x, y - drag.y) > 0.01) start.psi = headingOf(x - drag.x, y - drag.y);
  draw();
});

window.addEventListener("mouseup", () => {
  if (!drag) return;
  drag = null;
  requestPaths();
});

$("table").addEventListener("change", selectTable);
$("show-table-path").addEventListener("change", draw);
$("show-cost").addEventListener("change", async () => {
  await loadCostMap(start ? start.psi : 0);
  draw();
});

async function main() {
  try {
    tables = (await getJSON("/v1/tables")).tables;
  } catch (error) {
    setStatus(`cannot list tables: ${error.message}`, "bad");
    return;
  }
  if (!tables.length) {
    setStatus("no tables served", "bad");
    return;
  }
  for (const t of tables) $("table").add(new Option(`${t.name} (${t.kind}, ${t.mode})`, t.name));
  $("table").value = tables.some((t) => t.name === "default") ? "default" : tables[0].name;
  await selectTable();
  document.body.dataset.ready = "true";
}

main();
