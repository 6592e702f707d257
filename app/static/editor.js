// sphere-dp viewer, the room editor: draw a room (its walls, discs and rectangles, the dock),
// send it to the service with a token (PUT /v1/tables/{name}: the config as JSON, on the
// robot's dynamics like tables/room.toml), watch its job (GET /v1/jobs/{id}: stage k/N, ETA)
// and, once it is served, plan in it as in any table. Uses viewer.js's drawing and state.
"use strict";

const ROBOT_RADIUS_M = 0.2;
const CLEARANCE_M = 0.2; // the contact point's distance from walls and obstacles, as the room's
const PHI_MAX = Math.PI / 6;
// grids: "fine" as tables/room.toml (about a minute for its 3 m x 2 m room on 2 cores),
// "coarse" for a first look (seconds)
const GRIDS = {
  fine: { spacing_m: 0.065, psi: 36, phi: 11, theta_dot: 25, phi_dot: 21, stages: 20, horizon_s: 30 },
  coarse: { spacing_m: 0.1, psi: 12, phi: 5, theta_dot: 7, phi_dot: 7, stages: 10, horizon_s: 20 },
};
const POLL_MS = 400;

let draft = null; // the room being drawn: {obstacles, dock, press}, while the editor is open

function draftSize() {
  return [Number($("room-width").value), Number($("room-depth").value)];
}

// the draft as a table's metadata, so that viewer.js draws it as it draws a served room
function draftMeta() {
  const [w, d] = draftSize();
  return {
    name: $("room-name").value,
    kind: "workspace",
    state_bounds: { x_m: [0, w], y_m: [0, d], phi_rad: [-PHI_MAX, PHI_MAX] },
    room: { x_m: [0, w], y_m: [0, d], clearance_m: CLEARANCE_M, obstacles: draft.obstacles },
  };
}

function redrawDraft() {
  meta = draftMeta();
  goal = draft.dock;
  $("goal-point").textContent = `(${fmt(goal.x)}, ${fmt(goal.y)})`;
  document.body.dataset.draftObstacles = String(draft.obstacles.length);
  draw();
}

// the config the service builds (docs/tables.md), as tables/room.toml reads with tomllib
function description() {
  const [w, d] = draftSize();
  const g = GRIDS[$("room-grid").value];
  const nodes = (span) => Math.max(3, Math.round(span / g.spacing_m) + 1);
  const c = CLEARANCE_M;
  return {
    kind: "workspace",
    mode: "exact",
    dynamics: "zoh",
    robot: { radius_m: ROBOT_RADIUS_M, gear_shaft: 8.0, gear_pendulum: 16.0 },
    task: { horizon_s: g.horizon_s, stages: g.stages, goal: [draft.dock.x, draft.dock.y], goal_tolerance_m: 0.001 },
    room: {
      x_m: [0, w],
      y_m: [0, d],
      clearance_m: c,
      discs: draft.obstacles.filter((o) => o.shape === "disc")
        .map((o) => ({ name: o.name, centre_m: o.centre_m, radius_m: o.radius_m })),
      rectangles: draft.obstacles.filter((o) => o.shape === "rectangle")
        .map((o) => ({ name: o.name, x_m: o.x_m, y_m: o.y_m })),
    },
    bounds: {
      psi_rad: "periodic",
      phi_rad: [-PHI_MAX, PHI_MAX],
      theta_dot_rad_s: [0, Math.PI / 2],
      phi_dot_rad_s: [-Math.PI / 4, Math.PI / 4],
    },
    grid: {
      x: [c, w - c, nodes(w - 2 * c)],
      y: [c, d - c, nodes(d - 2 * c)],
      psi: [-Math.PI, Math.PI, g.psi],
      phi: [-PHI_MAX, PHI_MAX, g.phi],
      theta_dot: [0, Math.PI / 2, g.theta_dot],
      phi_dot: [-Math.PI / 4, Math.PI / 4, g.phi_dot],
    },
    solver: { rollout_refine: 4, rollout_candidates: 8 },
  };
}

function setJob(text, kind) {
  const status = $("room-job");
  status.textContent = text;
  status.className = `status ${kind}`;
}

function openEditor() {
  const [w, d] = draftSize();
  draft = { obstacles: [], dock: { x: w - 0.4, y: d / 2 }, press: null };
  start = null;
  paths = {};
  costMap = null;
  driven = null;
  $("drive").disabled = true;
  setStatus("drawing a room: press on the plane to add what 'press adds' says", "");
  redrawDraft();
}

async function closeEditor() {
  draft = null;
  await selectTable();
}

function addAt(x, y, x2, y2) {
  const tool = $("room-tool").value;
  const count = draft.obstacles.length + 1;
  if (tool === "dock") {
    draft.dock = { x, y };
  } else if (tool === "disc") {
    const radius = Number($("room-radius").value);
    draft.obstacles.push({ name: `disc-${count}`, shape: "disc", centre_m: [x, y], radius_m: radius });
  } else if (Math.abs(x2 - x) > 0.01 && Math.abs(y2 - y) > 0.01) {
    draft.obstacles.push({
      name: `rectangle-${count}`,
      shape: "rectangle",
      x_m: [Math.min(x, x2), Math.max(x, x2)],
      y_m: [Math.min(y, y2), Math.max(y, y2)],
    });
  }
  redrawDraft();
}

plane.addEventListener("mousedown", (event) => {
  if (!draft) return;
  const [x, y] = eventWorld(event);
  draft.press = { x, y };
});

window.addEventListener("mouseup", (event) => {
  if (!draft || !draft.press) return;
  const [x, y] = eventWorld(event);
  const { x: x0, y: y0 } = draft.press;
  draft.press = null;
  addAt(x0, y0, x, y);
});

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

function progressText(job) {
  const p = job.progress;
  if (job.state === "queued") return `job ${job.id.slice(0, 8)}: queued`;
  if (!p) return `building ${job.table}: starting`;
  const eta = p.eta_s === null ? "" : `, ETA ${p.eta_s.toFixed(0)} s`;
  return `building ${job.table}: stage ${p.stage}/${p.stages}${eta}`;
}

async function build() {
  const name = $("room-name").value;
  const token = $("room-token").value;
  $("room-build").disabled = true;
  try {
    const response = await fetch(`/v1/tables/${encodeURIComponent(name)}`, {
      method: "PUT",
      headers: { "content-type": "application/json", authorization: `Bearer ${token}` },
      body: JSON.stringify(description()),
    });
    const body = await response.json();
    if (response.status !== 202) throw new Error(`refused (${response.status}): ${describe(body)}`);
    const began = performance.now();
    let job = body;
    while (job.state === "queued" || job.state === "running") {
      setJob(progressText(job), "");
      await sleep(POLL_MS);
      job = await getJSON(`/v1/jobs/${job.id}`);
    }
    if (job.state !== "done") throw new Error(`the build ${job.state}: ${job.reason}`);
    setJob(`built ${name}; waiting for the service to serve it`, "");
    while (!tables.some((t) => t.name === name)) {
      await sleep(POLL_MS);
      tables = (await getJSON("/v1/tables")).tables;
    }
    listTables(name);
    const seconds = ((performance.now() - began) / 1000).toFixed(1);
    setJob(`${name} built and served in ${seconds} s`, "ok");
    $("room-editor").open = false; // closing it selects the table (closeEditor)
    document.body.dataset.built = name;
  } catch (error) {
    setJob(error.message, "bad");
  } finally {
    $("room-build").disabled = false;
  }
}

$("room-editor").addEventListener("toggle", () => ($("room-editor").open ? openEditor() : closeEditor()));
$("room-build").addEventListener("click", build);
$("room-clear").addEventListener("click", () => {
  draft.obstacles = [];
  redrawDraft();
});
for (const id of ["room-width", "room-depth"]) {
  $(id).addEventListener("change", () => {
    if (!draft) return;
    const [w, d] = draftSize();
    if (draft.dock.x > w - CLEARANCE_M || draft.dock.y > d - CLEARANCE_M) draft.dock = { x: w - 0.4, y: d / 2 };
    redrawDraft();
  });
}
