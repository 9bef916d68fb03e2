// The VRD forecast viewer: draws a scene and its dreamed worlds, and asks the service "what if the ego drives this
// way?". Plain JavaScript on a canvas; it talks only to the routes of the server that served it.
"use strict";

(() => {
  const STEP_S = 0.1;                    // the service's output step (10 Hz)
  const WORLD_COLOURS = ["#1f6fd1", "#e8770e", "#2a9d3a", "#c62b2b", "#8450c4", "#8c5a3c"];
  const PLAN_COLOUR = "#c2108a";         // the plan and the answer to it
  const MOVED_TOP_N = 5;                 // how many of the agents that moved most are ringed
  const MOVED_MIN_M = 0.1;               // below this an agent has not "moved"
  const HOVER_PX = 14;

  const $ = (id) => document.getElementById(id);
  const canvas = $("canvas");
  const ctx = canvas.getContext("2d");

  const state = {
    source: null,        // {kind: "av2", scenario: File, map: File} or {kind: "json", body}
    scene: null,         // {agents: [{id, type, is_ego, scored, history}], map: [{type, points}]}
    base: null,          // the planner's answer
    plan: null,          // [[x, y], ...] sent as ego_plan
    cf: null,            // the answer to the plan
    moved: new Map(),    // id -> metres (see movedDistances)
    highlighted: [],     // ids, most moved first
    draft: null,         // points being sketched or the dragged plan, before it is sent
    t: 0,                // steps after the present shown
    playing: null,
    view: { cx: 0, cy: 0, scale: 1 },
    hover: null,
    apiKey: sessionStorage.getItem("vrd-api-key"),
    busy: false,
  };

  // --- geometry ------------------------------------------------------------------------------------------------
  const dist = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1]);

  /** The largest distance between two trajectories at the same time step (over their common steps). */
  function maxGap(a, b) {
    let gap = 0;
    for (let i = 0; i < Math.min(a.length, b.length); i++) gap = Math.max(gap, dist(a[i], b[i]));
    return gap;
  }

  /** id -> trajectory of one world of an answer. */
  const worldById = (answer, k) => new Map(answer.worlds[k].agents.map((a) => [a.id, a.trajectory]));

  /** "Moved": for every non-ego agent, maxGap between its most probable world (world 0) with and without the plan. */
  function movedDistances(base, cf, egoId) {
    const without = worldById(base, 0), withPlan = worldById(cf, 0), moved = new Map();
    for (const [id, traj] of without) if (id !== egoId && withPlan.has(id)) moved.set(id, maxGap(traj, withPlan.get(id)));
    return moved;
  }

  /** The MOVED_TOP_N agents that moved most, at least MOVED_MIN_M, most first (ties by id). */
  function mostMoved(moved) {
    return [...moved].filter(([, m]) => m >= MOVED_MIN_M)
      .sort((a, b) => b[1] - a[1] || (a[0] < b[0] ? -1 : 1)).slice(0, MOVED_TOP_N).map(([id]) => id);
  }

  /** Points every `v * STEP_S` metres along `path` (clamped at its end): a 10 Hz plan at speed `v`. */
  function resampleAtSpeed(path, v, steps) {
    const cumulative = [0];
    for (let i = 1; i < path.length; i++) cumulative.push(cumulative[i - 1] + dist(path[i - 1], path[i]));
    const out = [];
    let seg = 1;
    for (let k = 1; k <= steps; k++) {
      const s = Math.min(v * STEP_S * k, cumulative[cumulative.length - 1]);
      while (seg < path.length - 1 && cumulative[seg] < s) seg++;
      const span = cumulative[seg] - cumulative[seg - 1];
      const f = span > 0 ? (s - cumulative[seg - 1]) / span : 0;
      const a = path[seg - 1], b = path[seg];
      out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
    }
    return out;
  }

  // --- scene from either route ---------------------------------------------------------------------------------
  /** A POST /v1/forecast body as the same drawable scene that the AV2 route returns with include_scene. */
  function sceneFromBody(body) {
    const map = [];
    for (const lane of body.lanes || []) {
      if (lane.centerline) map.push({ type: "lane_centerline", points: lane.centerline });
      for (const side of [lane.left_boundary, lane.right_boundary]) if (side) map.push({ type: "lane_boundary", points: side });
    }
    for (const cw of body.crosswalks || []) {
      const ring = cw.polygon || [...cw.edges[0], ...[...cw.edges[1]].reverse()];
      map.push({ type: "crosswalk", points: [...ring, ring[0]] });
    }
    const agents = body.agents.map((a) => ({  // rows may be null where the agent was not observed
      id: a.id, type: a.type || "vehicle", is_ego: !!a.is_ego, scored: true,
      history: a.history.filter((r) => r).map((r) => [r[0], r[1]]),
    })).filter((a) => a.history.length);
    return { agents, map };
  }

  const ego = () => state.scene.agents.find((a) => a.is_ego);
  const egoNow = () => ego().history[ego().history.length - 1];
  const horizonSteps = () => state.base.worlds[0].agents[0].trajectory.length;

  // --- HTTP ----------------------------------------------------------------------------------------------------
  /** The server's message for a failed response: FastAPI's `detail` (a string or a list of {loc, msg}). */
  async function errorMessage(response) {
    let text = `HTTP ${response.status} ${response.statusText}`;
    try {
      const payload = await response.json();
      const detail = payload.detail;
      if (Array.isArray(detail)) text += ":\n" + detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("\n");
      else if (detail) text += `: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`;
    } catch (_) { /* not JSON: the status line says it */ }
    const retry = response.headers.get("Retry-After");
    if (retry) text += `\n(retry after ${retry} s)`;
    return text;
  }

  /** Ask for the API key in the page (never a prompt that shows it); resolves to the key or null. */
  function askKey() {
    const dialog = $("key-dialog"), input = $("key-input");
    dialog.hidden = false;
    input.value = "";
    input.focus();
    return new Promise((resolve) => {
      const done = (key) => { dialog.hidden = true; dialog.onsubmit = null; $("key-cancel").onclick = null; resolve(key); };
      dialog.onsubmit = (e) => { e.preventDefault(); done(input.value.trim() || null); };
      $("key-cancel").onclick = () => done(null);
    });
  }

  const authorization = () => (state.apiKey ? { Authorization: `Bearer ${state.apiKey}` } : {});

  /** POST with the bearer key once one is known; on a 401, ask for the key once and retry. */
  async function post(url, makeBody, headers = {}) {
    const send = () => fetch(url, { method: "POST", body: makeBody(), headers: { ...headers, ...authorization() } });
    let response = await send();
    if (response.status === 401) {
      const key = await askKey();
      if (key) {
        state.apiKey = key;
        response = await send();
        if (response.status === 401) state.apiKey = null; // a wrong key is asked for again next time
        else {
          sessionStorage.setItem("vrd-api-key", key);
          worldsMenu = loadWorldsMenu(); // the model's worlds, which the page could not ask for without the key
        }
      }
    }
    if (!response.ok) throw new Error(await errorMessage(response));
    return response.json();
  }

  /** The worlds menu: 1 to the served model's most (GET /v1/model's limits.max_num_worlds, its num_targets), the
   * choice kept where the model has it (else 3, or the most). Without the key (a 401) the menu keeps 1 world until
   * a forecast has the key; the page asks for it only then. */
  async function loadWorldsMenu() {
    let most;
    try {
      const response = await fetch("/v1/model", { headers: authorization() });
      if (!response.ok) return;
      most = (await response.json()).limits.max_num_worlds;
    } catch (_) { return; } // the forecast's own request then says what is wrong
    const menu = $("num-worlds"), chosen = Math.min(menu.dataset.loaded ? Number(menu.value) : 3, most);
    menu.replaceChildren(...Array.from({ length: most }, (_, i) => new Option(String(i + 1), String(i + 1), false, i + 1 === chosen)));
    menu.dataset.loaded = "true";
  }
  let worldsMenu = null; // the pending loadWorldsMenu(), which a forecast waits for (start() begins it)

  async function requestForecast(src, plan) {
    await worldsMenu;
    const numWorlds = Number($("num-worlds").value);
    if (src.kind === "av2") {
      return post("/v1/forecast/av2", () => {
        const form = new FormData();
        form.append("scenario", src.scenario);
        form.append("map", src.map);
        form.append("num_worlds", String(numWorlds));
        if (plan) form.append("ego_plan", JSON.stringify(plan));
        else form.append("include_scene", "true");
        return form;
      });
    }
    const body = { ...src.body, num_worlds: numWorlds };
    if (plan) body.ego_plan = plan;
    return post("/v1/forecast", () => JSON.stringify(body), { "Content-Type": "application/json" });
  }

  // --- actions -------------------------------------------------------------------------------------------------
  function showError(message) {
    $("error").textContent = message;
    $("error").hidden = !message;
  }

  async function run(label, job) {
    if (state.busy) return;
    state.busy = true;
    showError("");
    $("status").textContent = `${label}…`;
    document.body.dataset.state = "busy";
    try {
      await job();
      document.body.dataset.state = "ready";
    } catch (error) {
      showError(error.message || String(error));
      $("status").textContent = `${label} failed`;
      document.body.dataset.state = "error";
    } finally {
      state.busy = false;
    }
  }

  /** Forecast a new scene: `getSource()` gives the source, `sceneOf(answer, source)` the drawable scene. */
  async function loadSource(getSource, sceneOf) {
    await run("Forecasting", async () => {
      const source = await getSource();
      const answer = await requestForecast(source, null);
      state.source = source;
      state.scene = sceneOf(answer, source);
      state.base = answer;
      clearPlan();
      setupTime();
      fitView();
      renderPanels();
      const ms = answer.timing_ms ? ` in ${Math.round(answer.timing_ms.total)} ms` : "";
      $("status").textContent = `${answer.scenario_id || "scene"}: ${answer.worlds[0].agents.length} agents, ` +
        `${answer.worlds.length} world(s), ${answer.horizon_s} s${ms}`;
    });
  }

  async function sendPlan(plan) {
    const before = state.source;
    await run("Dreaming the plan", async () => {
      const cf = await requestForecast(before, plan);
      if (state.source !== before) return;
      state.plan = plan;
      state.cf = cf;
      state.moved = movedDistances(state.base, cf, ego().id);
      state.highlighted = mostMoved(state.moved);
      $("plan-json").textContent = JSON.stringify(plan.map((p) => [+p[0].toFixed(2), +p[1].toFixed(2)]));
      $("clear-plan").disabled = false;
      renderPanels();
      $("status").textContent = `plan answered: ${state.highlighted.length} agent(s) moved at least ${MOVED_MIN_M} m`;
    });
    state.draft = null;
    draw();
  }

  function clearPlan() {
    Object.assign(state, { plan: null, cf: null, moved: new Map(), highlighted: [], draft: null });
    $("plan-json").textContent = "";
    $("clear-plan").disabled = true;
    renderPanels();
  }

  // --- panels --------------------------------------------------------------------------------------------------
  function spread(id) {
    const worlds = state.base.worlds.map((_, k) => worldById(state.base, k).get(id));
    return worlds.slice(1).map((traj) => maxGap(worlds[0], traj));
  }

  function renderPanels() {
    const legend = $("legend"), rows = $("agents").tBodies[0], movedList = $("moved-list");
    legend.replaceChildren();
    rows.replaceChildren();
    movedList.replaceChildren();
    if (!state.base) return;
    state.base.worlds.forEach((w, k) => {
      const li = document.createElement("li");
      li.dataset.world = k;
      li.dataset.probability = w.probability;
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = WORLD_COLOURS[k % WORLD_COLOURS.length];
      li.append(sw, `world ${k + 1}: p = ${w.probability.toFixed(3)}`);
      legend.append(li);
    });
    if (state.cf) {
      const li = document.createElement("li");
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = PLAN_COLOUR;
      li.append(sw, "with the ego plan (dashed)");
      legend.append(li);
    }
    const types = new Map(state.scene.agents.map((a) => [a.id, a]));
    const listed = [...state.base.worlds[0].agents].sort((a, b) => (types.get(b.id)?.is_ego ? 1 : 0) - (types.get(a.id)?.is_ego ? 1 : 0));
    for (const a of listed) {
      const info = types.get(a.id) || { type: "?" };
      const tr = document.createElement("tr");
      tr.dataset.id = a.id;
      if (info.is_ego) tr.classList.add("ego");
      if (state.highlighted.includes(a.id)) tr.classList.add("moved");
      const gaps = spread(a.id);
      const moved = state.moved.get(a.id);
      for (const text of [a.id + (info.is_ego ? " (ego)" : ""), info.type,
        gaps.length ? Math.max(...gaps).toFixed(2) : "–", moved === undefined ? "–" : moved.toFixed(2)]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.append(td);
      }
      tr.onmouseenter = () => { state.hover = a.id; draw(); };
      tr.onmouseleave = () => { state.hover = null; draw(); };
      rows.append(tr);
    }
    $("agent-count").textContent = `(${state.base.worlds[0].agents.length})`;
    for (const id of state.highlighted) {
      const li = document.createElement("li");
      li.dataset.id = id;
      li.dataset.moved = state.moved.get(id);
      li.textContent = `${id}: ${state.moved.get(id).toFixed(2)} m`;
      movedList.append(li);
    }
  }

  // --- time ----------------------------------------------------------------------------------------------------
  function setupTime() {
    const slider = $("time");
    slider.max = horizonSteps();
    slider.disabled = $("play").disabled = $("fit").disabled = false;
    setTime(horizonSteps());
  }

  function setTime(t) {
    state.t = t;
    $("time").value = t;
    $("time-label").textContent = `t = ${(t * STEP_S).toFixed(1)} s`;
    draw();
  }

  function togglePlay() {
    if (state.playing) {
      clearInterval(state.playing);
      state.playing = null;
      $("play").textContent = "Play";
      return;
    }
    if (state.t >= horizonSteps()) setTime(0);
    $("play").textContent = "Pause";
    state.playing = setInterval(() => {  // 10 Hz: one output step per tick
      if (state.t >= horizonSteps()) togglePlay();
      else setTime(state.t + 1);
    }, STEP_S * 1000);
  }

  // --- view ----------------------------------------------------------------------------------------------------
  function resize() {
    const ratio = window.devicePixelRatio || 1, box = canvas.getBoundingClientRect();
    canvas.width = Math.max(1, Math.round(box.width * ratio));
    canvas.height = Math.max(1, Math.round(box.height * ratio));
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    draw();
  }

  const size = () => { const b = canvas.getBoundingClientRect(); return [b.width, b.height]; };
  const toScreen = (p) => { const [w, h] = size(), v = state.view; return [w / 2 + (p[0] - v.cx) * v.scale, h / 2 - (p[1] - v.cy) * v.scale]; };
  const toWorld = (x, y) => { const [w, h] = size(), v = state.view; return [v.cx + (x - w / 2) / v.scale, v.cy - (y - h / 2) / v.scale]; };

  /** Frame the histories and every forecast (the map runs on beyond them). */
  function fitView() {
    const pts = [];
    for (const a of state.scene.agents) pts.push(...a.history);
    for (const w of state.base.worlds) for (const a of w.agents) pts.push(...a.trajectory);
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const [w, h] = size();
    state.view = { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, scale: Math.min(w / Math.max(x1 - x0, 20), h / Math.max(y1 - y0, 20)) * 0.9 };
    draw();
  }

  // --- drawing -------------------------------------------------------------------------------------------------
  function polyline(points, colour, width, dash = []) {
    if (!points || points.length < 2) return;
    ctx.beginPath();
    points.forEach((p, i) => { const [x, y] = toScreen(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.setLineDash(dash);
    ctx.stroke();
    ctx.setLineDash([]);
  }

  function dot(p, r, fill, stroke) {
    const [x, y] = toScreen(p);
    ctx.beginPath();
    ctx.arc(x, y, r, 0, 2 * Math.PI);
    if (fill) { ctx.fillStyle = fill; ctx.fill(); }
    if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 2; ctx.stroke(); }
  }

  /** An agent at `p` heading along `dir` (a box for vehicles, a dot for the rest). */
  function marker(agent, p, dir, fill) {
    const pedestrian = agent.type === "pedestrian" || agent.type === "cyclist" || agent.type === "motorcyclist";
    if (pedestrian || !dir) return dot(p, agent.is_ego ? 6 : 4, fill, "#fff");
    const [x, y] = toScreen(p), angle = Math.atan2(-dir[1], dir[0]);
    const len = Math.max(4.6 * state.view.scale, 8), wid = Math.max(1.9 * state.view.scale, 4);
    ctx.save();
    ctx.translate(x, y);
    ctx.rotate(angle);
    ctx.fillStyle = fill;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 1.2;
    ctx.fillRect(-len / 2, -wid / 2, len, wid);
    ctx.strokeRect(-len / 2, -wid / 2, len, wid);
    ctx.restore();
  }

  function drawMap() {
    for (const line of state.scene.map) {
      if (line.type === "crosswalk") {
        ctx.beginPath();
        line.points.forEach((p, i) => { const [x, y] = toScreen(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
        ctx.fillStyle = "rgba(240, 200, 80, .35)";
        ctx.fill();
        polyline(line.points, "#c9a64a", 1);
      }
    }
    for (const line of state.scene.map) if (line.type === "lane_boundary") polyline(line.points, "#8f969c", 1.2);
    for (const line of state.scene.map) if (line.type === "lane_centerline") polyline(line.points, "#c4cad0", 1, [6, 6]);
  }

  /** Where an agent is `t` steps after the present in `traj` (t = 0: the present). */
  const at = (agent, traj, t) => (t === 0 ? agent.history[agent.history.length - 1] : traj[Math.min(t, traj.length) - 1]);
  const headingAt = (agent, traj, t) => {
    const seq = [...agent.history, ...traj], i = agent.history.length - 1 + Math.min(t, traj.length);
    const a = seq[Math.max(0, i - 1)], b = seq[i];
    return a && b && dist(a, b) > 0.05 ? [b[0] - a[0], b[1] - a[1]] : null;
  };

  function drawAnswer(answer, colourOf, dash, width) {
    const t = state.t, pMax = Math.max(...answer.worlds.map((w) => w.probability));
    // The least probable first, so that the most probable world (world 1) is drawn on top.
    [...answer.worlds.entries()].reverse().forEach(([k, world]) => {
      const strength = world.probability / pMax;
      const colour = colourOf(k);
      ctx.globalAlpha = 0.25 + 0.75 * strength;
      for (const a of world.agents) {
        const agent = state.scene.agents.find((s) => s.id === a.id);
        if (!agent) continue;
        const start = agent.history[agent.history.length - 1];
        polyline([start, ...a.trajectory], colour, width * (0.5 + strength) * 0.5, [2, 4].concat(dash));
        polyline([start, ...a.trajectory.slice(0, t)], colour, width * (0.5 + strength), dash);
      }
      ctx.globalAlpha = 1;
    });
  }

  function drawAgents(answer) {
    const t = state.t, world = answer.worlds[0];
    const traj = new Map(world.agents.map((a) => [a.id, a.trajectory]));
    for (const agent of state.scene.agents) polyline(agent.history, agent.is_ego ? "#333" : "#7a8590", agent.is_ego ? 3 : 2);
    for (const agent of state.scene.agents) {
      const tr = traj.get(agent.id) || [];
      const fill = agent.is_ego ? "#111" : state.highlighted.includes(agent.id) ? PLAN_COLOUR : "#46525e";
      marker(agent, at(agent, tr, t), headingAt(agent, tr, t), fill);
    }
  }

  function drawHighlights() {
    if (!state.cf) return;
    const t = state.t, without = worldById(state.base, 0), withPlan = worldById(state.cf, 0);
    ctx.font = "bold 12px system-ui, sans-serif";
    for (const id of state.highlighted) {
      const agent = state.scene.agents.find((a) => a.id === id);
      const p = at(agent, withPlan.get(id), t), q = at(agent, without.get(id), t);
      polyline([q, p], PLAN_COLOUR, 1.5, [3, 3]);
      dot(p, 11, null, PLAN_COLOUR);
      const [x, y] = toScreen(p);
      const label = `${id}: ${state.moved.get(id).toFixed(2)} m`;
      ctx.lineWidth = 3;
      ctx.strokeStyle = "#fff";
      ctx.strokeText(label, x + 13, y - 9);
      ctx.fillStyle = PLAN_COLOUR;
      ctx.fillText(label, x + 13, y - 9);
    }
  }

  function drawPlan() {
    const plan = state.draft || state.plan;
    if (!plan) return;
    polyline([egoNow(), ...plan], PLAN_COLOUR, 3, [8, 5]);
    dot(plan[plan.length - 1], 6, PLAN_COLOUR, "#fff");
  }

  function drawHover() {
    const agent = state.hover && state.scene.agents.find((a) => a.id === state.hover);
    if (!agent) return;
    dot(agent.history[agent.history.length - 1], 9, null, "#1f6fd1");
  }

  function draw() {
    const [w, h] = size();
    ctx.clearRect(0, 0, w, h);
    if (!state.base) return;
    drawMap();
    drawAnswer(state.base, (k) => WORLD_COLOURS[k % WORLD_COLOURS.length], [], 3);
    if (state.cf) drawAnswer(state.cf, () => PLAN_COLOUR, [7, 4], 1.6);  // thinner: the dream beneath shows
    drawAgents(state.cf || state.base);
    drawPlan();
    drawHighlights();
    drawHover();
    drawScaleBar(w, h);
    document.body.dataset.drawn = String(Number(document.body.dataset.drawn || 0) + 1);
  }

  function drawScaleBar(w, h) {
    const metres = [1, 2, 5, 10, 20, 50, 100].find((m) => m * state.view.scale > 60) || 100;
    const px = metres * state.view.scale;
    ctx.fillStyle = "#333";
    ctx.fillRect(12, h - 16, px, 3);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText(`${metres} m`, 12, h - 22);
  }

  // --- mouse ---------------------------------------------------------------------------------------------------
  const mode = () => document.querySelector("input[name=mode]:checked").value;
  let gesture = null;

  function nearestAgent(x, y) {
    let best = null, bestD = HOVER_PX;
    const traj = state.base ? worldById(state.cf || state.base, 0) : new Map();
    for (const agent of state.scene ? state.scene.agents : []) {
      for (const p of [agent.history[agent.history.length - 1], at(agent, traj.get(agent.id) || [], state.t)]) {
        const [sx, sy] = toScreen(p), d = Math.hypot(sx - x, sy - y);
        if (d < bestD) { best = agent; bestD = d; }
      }
    }
    return best;
  }

  function tooltipText(agent) {
    const lines = [`${agent.id} · ${agent.type}${agent.is_ego ? " · ego" : ""}${agent.scored ? "" : " · unscored"}`];
    const worlds = state.base.worlds.map((_, k) => worldById(state.base, k).get(agent.id));
    worlds.slice(1).forEach((traj, j) => {
      const now = state.t ? dist(at(agent, worlds[0], state.t), at(agent, traj, state.t)) : 0;
      lines.push(`world ${j + 2} vs 1: ${maxGap(worlds[0], traj).toFixed(2)} m max, ${now.toFixed(2)} m now`);
    });
    if (state.moved.has(agent.id)) lines.push(`moved by the plan: ${state.moved.get(agent.id).toFixed(2)} m`);
    return lines.join("\n");
  }

  function onMove(event) {
    const x = event.offsetX, y = event.offsetY;
    if (gesture && gesture.kind === "pan") {
      state.view.cx -= (x - gesture.x) / state.view.scale;
      state.view.cy += (y - gesture.y) / state.view.scale;
      Object.assign(gesture, { x, y });
      draw();
      return;
    }
    if (gesture && gesture.kind === "sketch") {
      const p = toWorld(x, y);
      if (dist(p, gesture.points[gesture.points.length - 1]) * state.view.scale > 3) gesture.points.push(p);
      state.draft = gesture.points.slice(1);
      draw();
      return;
    }
    if (gesture && gesture.kind === "drag") {
      const p = toWorld(x, y), last = gesture.original[gesture.original.length - 1];
      state.draft = warpToEnd(gesture.original, [last[0] + p[0] - gesture.from[0], last[1] + p[1] - gesture.from[1]]);
      draw();
      return;
    }
    const agent = state.base && nearestAgent(x, y);
    const tip = $("tooltip");
    state.hover = agent ? agent.id : null;
    document.querySelectorAll("#agents tr.hover").forEach((tr) => tr.classList.remove("hover"));
    if (agent) {
      tip.textContent = tooltipText(agent);
      tip.style.left = `${x + 14}px`;
      tip.style.top = `${y + 14}px`;
      const row = document.querySelector(`#agents tr[data-id="${CSS.escape(agent.id)}"]`);
      if (row) row.classList.add("hover");
    }
    tip.hidden = !agent;
    draw();
  }

  /** The ego's planned trajectory bent so that it ends at `end`: each point moves by its share of the time. */
  function warpToEnd(original, end) {
    const last = original[original.length - 1], n = original.length;
    return original.map((p, i) => [p[0] + ((i + 1) / n) * (end[0] - last[0]), p[1] + ((i + 1) / n) * (end[1] - last[1])]);
  }

  function onDown(event) {
    if (!state.base || state.busy) return;
    const x = event.offsetX, y = event.offsetY;
    const m = mode();
    if (m === "sketch") {
      gesture = { kind: "sketch", points: [egoNow(), toWorld(x, y)] };
    } else if (m === "drag") {
      const original = state.plan || worldById(state.base, 0).get(ego().id);
      const [ex, ey] = toScreen(original[original.length - 1]);
      if (Math.hypot(ex - x, ey - y) > 3 * HOVER_PX) return;
      gesture = { kind: "drag", original, from: toWorld(x, y) };
    } else {
      gesture = { kind: "pan", x, y };
    }
    canvas.setPointerCapture(event.pointerId);
  }

  function onUp() {
    const g = gesture;
    gesture = null;
    if (!g || g.kind === "pan") return;
    let plan = null;
    if (g.kind === "sketch" && g.points.length > 2) {
      plan = resampleAtSpeed(g.points, Math.max(0, Number($("plan-speed").value) || 0), horizonSteps());
    } else if (g.kind === "drag" && state.draft) {
      plan = state.draft;
    }
    if (plan) { state.draft = plan; sendPlan(plan); } else { state.draft = null; draw(); }
  }

  function onWheel(event) {
    if (!state.base) return;
    event.preventDefault();
    const before = toWorld(event.offsetX, event.offsetY);
    state.view.scale *= Math.exp(-event.deltaY * 0.0015);
    const after = toWorld(event.offsetX, event.offsetY);
    state.view.cx += before[0] - after[0];
    state.view.cy += before[1] - after[1];
    draw();
  }

  // --- start ---------------------------------------------------------------------------------------------------
  async function loadExamples() {
    try {
      const response = await fetch("/static/examples/index.json");
      if (!response.ok) throw new Error(await errorMessage(response));
      for (const entry of await response.json()) {
        const option = document.createElement("option");
        option.value = entry.file;
        option.textContent = entry.title;
        $("example-select").append(option);
      }
    } catch (error) {
      showError(`cannot list the example scenes: ${error.message}`);
    }
  }

  function egoSpeed() {
    const h = ego().history;
    return h.length > 1 ? dist(h[h.length - 2], h[h.length - 1]) / STEP_S : 0;
  }

  function start() {
    $("av2-form").onsubmit = (e) => {
      e.preventDefault();
      const scenario = $("scenario-file").files[0], map = $("map-file").files[0];
      if (!scenario || !map) return showError("choose both files: scenario_<id>.parquet and log_map_archive_<id>.json");
      loadSource(async () => ({ kind: "av2", scenario, map }), (answer) => answer.scene).then(afterLoad);
    };
    $("example-form").onsubmit = (e) => {
      e.preventDefault();
      const file = $("example-select").value;
      if (!file) return;
      const getSource = async () => {
        const response = await fetch(`/static/examples/${encodeURIComponent(file)}`);
        if (!response.ok) throw new Error(await errorMessage(response));
        return { kind: "json", body: await response.json() };
      };
      loadSource(getSource, (answer, source) => sceneFromBody(source.body)).then(afterLoad);
    };
    $("play").onclick = togglePlay;
    $("time").oninput = (e) => setTime(Number(e.target.value));
    $("fit").onclick = fitView;
    $("clear-plan").onclick = () => { clearPlan(); draw(); };
    for (const radio of document.querySelectorAll("input[name=mode]")) {
      radio.onchange = () => { canvas.className = mode(); };
    }
    canvas.addEventListener("pointerdown", onDown);
    canvas.addEventListener("pointermove", onMove);
    canvas.addEventListener("pointerup", onUp);
    canvas.addEventListener("pointerleave", () => { if (!gesture) { $("tooltip").hidden = true; state.hover = null; draw(); } });
    canvas.addEventListener("wheel", onWheel, { passive: false });
    new ResizeObserver(resize).observe(canvas);
    worldsMenu = loadWorldsMenu();
    loadExamples();
  }

  function afterLoad() {
    if (state.base) $("plan-speed").value = Math.max(1, egoSpeed()).toFixed(1);
  }

  // For tests and the console: the state and the definitions the page uses.
  window.vrdViewer = { state, maxGap, movedDistances, mostMoved, resampleAtSpeed, toScreen, toWorld, MOVED_TOP_N, MOVED_MIN_M };
  start();
})();
