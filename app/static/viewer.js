// sphere-dp viewer: pick a table, press on the plane for a start, drag for its heading psi;
// the closed-loop path, polished (and, on a toggle, the table's own path before the polish; for
// paper-mode tables the open-loop and grid paths too) come from POST /v1/tables/{name}/path,
// the cost-to-go picture from POST /v1/tables/{name}/controls.
// A relative table serves any goal: "click sets goal" moves it (world coordinates), the dashed
// circle is the table's range around it. A room's walls and obstacles are drawn solid, the
// clearance the contact point keeps from them dashed (GET /v1/tables/{name}: "room").
// On a zoh table each stage is drawn as the robot moves under the held control: the arc of
// eq. 2, integrated here by RK4 (on Euler's eq. 10-11 a stage is its chord). "drive" runs a
// robot from the start by GET /v1/tables/{name}/control at every stage, on this integrator.
// editor.js draws a new room and has the service build it.
"use strict";

const $ = (id) => document.getElementById(id);
const plane = $("plane");
const ctx = plane.getContext("2d");
const COLORS = {
  closed_loop: "#1f6feb", table: "#8250df", open_loop: "#d1242f", grid: "#2da44e", driven: "#e16f24",
};
const COST_CELLS = 24;
const ARC_STEPS = 16; // RK4 steps per stage drawn (a stage's error ~1e-9 m)

let tables = [];
let meta = null;
let start = null; // {x, y, psi, phi}
let drag = null;
let paths = {};
let costMap = null;
let goal = null; // {x, y}: the table's fixed goal, or the one chosen for a relative table
let driven = null; // a robot driven by the control endpoint: {points, stages, recovered, cost}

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

// ---------------------------------------------------------------- dynamics

// eq. 2: the state's time derivative at (x, y, psi, phi) under the rates (theta_dot, phi_dot)
function rates([, , psi, phi], td, pd) {
  const rho = meta.model.radius_m;
  const roll = td * Math.cos(phi);
  return [rho * (pd * Math.cos(psi) - roll * Math.sin(psi)), rho * (pd * Math.sin(psi) + roll * Math.cos(psi)),
    -td * Math.sin(phi), pd];
}

// one stage under the held control: the states along it, ARC_STEPS RK4 steps of eq. 2 on a
// zoh table, or the one Euler step of eq. 10-11 (the stage's chord is then the model)
function stageStates(state, td, pd) {
  const dt = meta.dt_s;
  const step = (s, h, d) => s.map((v, i) => v + h * d[i]);
  if (meta.dynamics !== "zoh") return [state, step(state, dt, rates(state, td, pd))];
  const h = dt / ARC_STEPS;
  const out = [state];
  let s = state;
  for (let i = 0; i < ARC_STEPS; i += 1) {
    const k1 = rates(s, td, pd);
    const k2 = rates(step(s, h / 2, k1), td, pd);
    const k3 = rates(step(s, h / 2, k2), td, pd);
    const k4 = rates(step(s, h, k3), td, pd);
    s = s.map((v, j) => v + (h / 6) * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]));
    out.push(s);
  }
  return out;
}

// a path's positions as the robot moves: each stage from its state under its control; and the
// largest distance from a stage's drawn end to the path's next point (the server's model)
function pathTrace(path) {
  const points = [[path.x[0], path.y[0]]];
  let gap = 0;
  path.theta_dot.forEach((td, k) => {
    const stage = stageStates([path.x[k], path.y[k], path.psi[k], path.phi[k]], td, path.phi_dot[k]);
    for (const s of stage.slice(1)) points.push([s[0], s[1]]);
    const end = stage.at(-1);
    gap = Math.max(gap, Math.hypot(end[0] - path.x[k + 1], end[1] - path.y[k + 1]));
  });
  return { points, gap };
}

// ---------------------------------------------------------------- drawing

function draw() {
  ctx.clearRect(0, 0, plane.width, plane.height);
  drawCostScale();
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
    if (paths[mode]) drawPath(paths[mode], COLORS[mode], mode !== "closed_loop", mode !== "grid");
  }
  if (driven) drawTrace(driven.points, COLORS.driven, false);
  drawAxes();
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
    ctx.fillStyle = value === null ? "#d8d8d8" : costColour(value, max);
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

// a path as the robot moves (pathTrace: arcs on a zoh table; the paper's grid path node to
// node), an arrow at each stage's start
function drawPath(path, color, dashed, moved) {
  const trace = moved ? pathTrace(path) : { points: path.x.map((x, k) => [x, path.y[k]]), gap: 0 };
  drawTrace(trace.points, color, dashed);
  path.x.forEach((x, k) => drawArrow(x, path.y[k], path.psi[k], color, 0.035));
  if (path === paths.closed_loop) {
    document.body.dataset.tracePoints = String(trace.points.length);
    document.body.dataset.traceGap = String(trace.gap);
  }
}

function drawTrace(points, color, dashed) {
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.setLineDash(dashed ? [5, 4] : []);
  ctx.beginPath();
  for (const [x, y] of points) ctx.lineTo(...toCanvas(x, y));
  ctx.stroke();
  ctx.setLineDash([]);
}

// a tick step of 1, 2 or 5 times a power of ten: at most 10 ticks over the span
function tickStep(span) {
  const unit = 10 ** Math.floor(Math.log10(span / 10));
  return [1, 2, 5, 10].map((m) => m * unit).find((step) => span / step <= 10);
}

// the plane's axes in metres, in the margin below and left of the shown square
function drawAxes() {
  const f = frame();
  const step = tickStep(f.size);
  const ticks = (lo) => {
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= lo + f.size + 1e-9; v += step) out.push(Number(v.toFixed(6)));
    return out;
  };
  const digits = Math.max(0, -Math.floor(Math.log10(step)));
  ctx.fillStyle = "#555";
  ctx.strokeStyle = "#999";
  ctx.lineWidth = 1;
  ctx.font = "10px system-ui";
  ctx.textAlign = "center";
  const xs = ticks(f.x0);
  for (const v of xs) {
    const px = toCanvas(v, f.y0)[0];
    ctx.beginPath();
    ctx.moveTo(px, plane.height);
    ctx.lineTo(px, plane.height - 5);
    ctx.stroke();
    ctx.fillText(v.toFixed(digits), px, plane.height - 8);
  }
  ctx.textAlign = "left";
  const ys = ticks(f.y0);
  for (const v of ys) {
    const py = toCanvas(f.x0, v)[1];
    ctx.beginPath();
    ctx.moveTo(0, py);
    ctx.lineTo(5, py);
    ctx.stroke();
    ctx.fillText(v.toFixed(digits), 7, py + 3);
  }
  ctx.fillText("y [m]", 7, 12);
  ctx.textAlign = "right";
  ctx.fillText("x [m]", plane.width - 4, plane.height - 20);
  ctx.textAlign = "left";
  document.body.dataset.axes = `x ${xs.join(" ")}; y ${ys.join(" ")}`;
}

// the cost-to-go's colour (light: cheap, dark: dear), by the square root of its share of max
function costColour(value, max) {
  const level = Math.sqrt(value / max);
  return `hsl(${210 - 180 * level}, 70%, ${92 - 45 * level}%)`;
}

// the colour scale beside the cost-to-go picture: J* from 0 to its largest value shown
function drawCostScale() {
  const canvas = $("cost-scale");
  const c = canvas.getContext("2d");
  c.clearRect(0, 0, canvas.width, canvas.height);
  canvas.hidden = !costMap;
  if (!costMap) return;
  const { max } = costMap;
  const [left, right, top, height] = [8, canvas.width - 96, 4, 12];
  for (let px = left; px < right; px += 1) {
    c.fillStyle = costColour(max * ((px - left) / (right - left)) ** 2, max);
    c.fillRect(px, top, 1, height);
  }
  c.fillStyle = "#d8d8d8";
  c.fillRect(right + 10, top, 14, height);
  c.fillStyle = "#555";
  c.font = "10px system-ui";
  c.fillText("unreachable", right + 28, top + 10);
  c.strokeStyle = "#999";
  c.textAlign = "center";
  const values = [0, 0.1, 0.25, 0.5, 1].map((share) => share * max);
  for (const v of values) {
    const px = left + (right - left) * Math.sqrt(v / max);
    c.beginPath();
    c.moveTo(px, top + height);
    c.lineTo(px, top + height + 4);
    c.stroke();
    c.fillText(v.toFixed(2), Math.min(Math.max(px, left + 10), right - 10), top + height + 14);
  }
  c.textAlign = "left";
  c.fillText(`cost-to-go J* at stage 0 (psi ${costMap.psi.toFixed(2)}, phi ${costMap.phi.toFixed(2)} rad)`,
    left, canvas.height - 3);
  document.body.dataset.costScale = `0 … ${max.toFixed(4)}`;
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
  costMap = { xs, ys, values, max: Math.max(1e-9, ...finite), psi, phi };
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
    $("drive").disabled = false;
  } catch (error) {
    paths = {};
    document.body.dataset.pathPoints = "0";
    setStatus(`refused: ${error.message}`, "bad");
  }
  draw();
}

// a robot driven from the start by the control endpoint: at each stage it asks
// GET /v1/tables/{name}/control for its state (method refined: the plan's control), holds the
// answer for the stage on eq. 2 (stageStates) and asks again; drawn stage by stage
async function drive() {
  if (!start) return;
  $("drive").disabled = true;
  let state = [start.x, start.y, start.psi, start.phi];
  driven = { points: [[state[0], state[1]]], stages: 0, recovered: 0, cost: 0 };
  document.body.dataset.driven = "running";
  const w = meta.model.phi_dot_weight;
  try {
    for (let k = 0; k < meta.N; k += 1) {
      setStatus(`driving by GET …/control: stage ${k + 1} of ${meta.N}`, "");
      const query = new URLSearchParams({ x: state[0], y: state[1], psi: state[2], phi: state[3], stage: k, method: "refined" });
      if (meta.kind === "relative") query.set("goal_x", goal.x), query.set("goal_y", goal.y);
      const answer = await getJSON(`/v1/tables/${meta.name}/control?${query}`);
      if (answer.violations.length) driven.recovered += 1;
      const stage = stageStates(state, answer.theta_dot, answer.phi_dot);
      for (const s of stage.slice(1)) driven.points.push([s[0], s[1]]);
      state = stage.at(-1);
      driven.cost += meta.dt_s * (answer.theta_dot ** 2 + w * answer.phi_dot ** 2);
      driven.stages = k + 1;
      draw();
    }
    const error = Math.hypot(state[0] - goal.x, state[1] - goal.y);
    $("driven").textContent = `${fmt(error * 1000, 3)} mm from the goal, J ${fmt(driven.cost)}`;
    const recovered = driven.recovered ? `, ${driven.recovered} answers bringing it back` : "";
    setStatus(`driven by the control endpoint: ${driven.stages} stages, ended ${fmt(error * 1000, 3)} mm from the goal${recovered}`,
      error <= meta.goal_tolerance_m ? "ok" : "bad");
    document.body.dataset.driveError = String(error);
    document.body.dataset.driveCost = String(driven.cost);
    document.body.dataset.driven = "done";
  } catch (error) {
    setStatus(`stranded at stage ${driven.stages}: ${error.message}`, "bad");
    document.body.dataset.driven = "stranded";
  }
  $("drive").disabled = false;
  draw();
}

async function selectTable() {
  meta = tables.find((t) => t.name === $("table").value);
  const [lo, hi] = meta.state_bounds.phi_rad;
  Object.assign($("phi"), { min: lo.toFixed(3), max: hi.toFixed(3) });
  start = null;
  paths = {};
  driven = null;
  $("drive").disabled = true;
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
  if (!meta || draft) return; // draft: a room being drawn (editor.js)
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
  driven = null;
  $("driven").textContent = "–";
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
$("drive").addEventListener("click", drive);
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
  listTables(tables.some((t) => t.name === "default") ? "default" : tables[0].name);
  await selectTable();
  document.body.dataset.ready = "true";
}

// the table picker filled from `tables`, `selected` picked
function listTables(selected) {
  $("table").replaceChildren(...tables.map((t) => new Option(`${t.name} (${t.kind}, ${t.mode})`, t.name)));
  $("table").value = selected;
}

main();
