// urbansg scene-graph viewer: plain canvas, no libraries; the data is the JSON embedded in the page.
// Node versions carry [valid_from, valid_to) graph revisions, so the revision slider just filters them.
(function () {
  "use strict";
  const errors = [];
  window.addEventListener("error", (e) => errors.push(String(e.message || e)));

  const D = JSON.parse(document.getElementById("urbansg-data").textContent);
  const S = D.style;
  const canvas = document.getElementById("map");
  const screen = canvas.getContext("2d");
  // the layers are drawn once into an offscreen canvas; hovering only copies it and adds the hover ring
  const base = document.createElement("canvas");
  const ctx = base.getContext("2d");
  let baseValid = false;
  const tooltip = document.getElementById("tooltip");
  const slider = document.getElementById("revision");

  // -- node versions as columns ------------------------------------------------------------------
  // D.nodes rows: [node_id, version, layer, kind, label, from, to|null, x, y, z, box|null, attributes]
  const NV = D.nodes.length;
  const vx = new Float64Array(NV), vy = new Float64Array(NV), vfrom = new Float64Array(NV), vto = new Float64Array(NV);
  const vgroup = new Array(NV);
  function groupOf(layer, kind) {
    if (layer === "road") return kind === "intersection" ? "intersection" : "road";
    if (layer === "static" || layer === "dynamic" || layer === "map") return layer;
    return "other";
  }
  D.nodes.forEach((n, i) => {
    vx[i] = n[7]; vy[i] = n[8]; vfrom[i] = n[5]; vto[i] = n[6] === null ? Infinity : n[6];
    vgroup[i] = groupOf(n[2], n[3]);
  });
  const versionsOf = new Map(); // node_id -> version indices (ascending)
  D.nodes.forEach((n, i) => { if (!versionsOf.has(n[0])) versionsOf.set(n[0], []); versionsOf.get(n[0]).push(i); });
  // D.edges rows: [edge_id, source, target, kind, from, to|null, attributes]
  const revs = D.revisions; // [revision, cause_kind, cause_ref, pose_revision|null, created_at]
  const agentIndex = new Map(D.poses.agents.map((a, i) => [a, i]));

  const LAYERS = [
    ["road", "roads", S.road],
    ["intersection", "intersections", "#ffffff"],
    ["static", "static objects", S.classes["tree"][0]],
    ["dynamic", "dynamic tracks", S.moving],
    ["poses", "pose graphs", S.agents[0]],
    ["loops", "loop closures", S.inter_loop],
    ["map", "map keyframes", "#9ab"],
    ["links", "'on' links", "#bbb"],
    ["other", "other layers", "#999"],
    ["events", "event highlights", "#b0006a"],
  ];
  const state = {
    index: Math.max(0, revs.length - 1), layers: {}, scale: 1, cx: 0, cy: 0, hover: null, drawn: {},
    revision: 0, poseRevision: null, events: [], ready: false, errors, timings: {},
  };
  LAYERS.forEach(([key]) => { state.layers[key] = true; });
  state.layers.map = D.poses.rows.length === 0; // the keyframe nodes sit on the pose graphs: shown on demand

  function agentColour(agent) {
    const i = agentIndex.has(agent) ? agentIndex.get(agent) : 0;
    return S.agents[i % S.agents.length];
  }
  function classStyle(name) {
    if (S.classes[name]) return S.classes[name];
    let h = 0;
    for (const ch of name) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
    return [S.other_classes[h % S.other_classes.length], "D"];
  }

  // -- what exists as of the selected revision ----------------------------------------------------
  function currentRevision() { return revs.length ? revs[state.index][0] : 0; }
  function currentPoseRevision() { return revs.length ? revs[state.index][3] : D.meta.latest_pose_revision; }

  function aliveAt(R) {
    const alive = [], byNode = new Map();
    for (let i = 0; i < NV; i++) {
      if (vfrom[i] <= R && R < vto[i]) { alive.push(i); byNode.set(D.nodes[i][0], i); }
    }
    return { alive, byNode };
  }
  function edgesAt(R) { return D.edges.filter((e) => e[4] <= R && (e[5] === null || R < e[5])); }

  function posesAt(P) {
    // D.poses.rows: [agent index, seq, pose_revision, x, y], sorted by agent, seq, pose revision
    const perAgent = D.poses.agents.map(() => ({ seq: [], x: [], y: [] }));
    const where = new Map();
    if (P === null || P === undefined) return { perAgent, where };
    const rows = D.poses.rows;
    for (let i = 0; i < rows.length; i++) {
      const r = rows[i];
      if (r[2] > P) continue;
      const next = rows[i + 1];
      if (next && next[0] === r[0] && next[1] === r[1] && next[2] <= P) continue; // a later pose applies
      const a = perAgent[r[0]];
      a.seq.push(r[1]); a.x.push(r[3]); a.y.push(r[4]);
      where.set(D.poses.agents[r[0]] + "|" + r[1], [r[3], r[4]]);
    }
    return { perAgent, where };
  }
  function loopsAt(P, where) {
    if (P === null || P === undefined) return [];
    // D.loops rows: [edge_id, target_agent, target_seq, source_agent, source_seq, kind, pose_revision, joined]
    return D.loops.filter((l) => l[6] <= P && where.has(l[1] + "|" + l[2]) && where.has(l[3] + "|" + l[4]));
  }

  let scene = null;
  function computeScene() {
    const R = currentRevision(), P = currentPoseRevision();
    const { alive, byNode } = aliveAt(R);
    const edges = edgesAt(R);
    const poses = posesAt(P);
    scene = { R, P, alive, byNode, edges, poses, loops: loopsAt(P, poses.where),
              events: D.events.filter((e) => e[1] === R) };
    state.revision = R; state.poseRevision = P;
    state.events = scene.events.map((e) => ({ event_id: e[0], kind: e[2], nodes: e[5] }));
  }

  // -- view transform -----------------------------------------------------------------------------
  let W = 0, H = 0, dpr = 1;
  function resize() {
    dpr = window.devicePixelRatio || 1;
    W = canvas.clientWidth; H = canvas.clientHeight;
    canvas.width = base.width = Math.max(1, Math.round(W * dpr));
    canvas.height = base.height = Math.max(1, Math.round(H * dpr));
    baseValid = false;
  }
  function toScreen(x, y) { return [(x - state.cx) * state.scale + W / 2, (state.cy - y) * state.scale + H / 2]; }
  function toWorld(px, py) { return [(px - W / 2) / state.scale + state.cx, state.cy - (py - H / 2) / state.scale]; }
  function fit() {
    let xmin = Infinity, ymin = Infinity, xmax = -Infinity, ymax = -Infinity;
    const add = (x, y) => { if (x < xmin) xmin = x; if (x > xmax) xmax = x; if (y < ymin) ymin = y; if (y > ymax) ymax = y; };
    for (let i = 0; i < NV; i++) add(vx[i], vy[i]);
    for (const r of D.poses.rows) add(r[3], r[4]);
    if (!isFinite(xmin)) { xmin = -50; ymin = -50; xmax = 50; ymax = 50; }
    const span = Math.max(xmax - xmin, ymax - ymin, 20);
    state.cx = (xmin + xmax) / 2; state.cy = (ymin + ymax) / 2;
    state.scale = 0.92 * Math.min(W / Math.max(xmax - xmin, span * 0.05, 1), H / Math.max(ymax - ymin, span * 0.05, 1));
  }

  // -- drawing ------------------------------------------------------------------------------------
  function marker(shape, px, py, r) {
    if (px < -20 || py < -20 || px > W + 20 || py > H + 20) return; // off screen
    if (shape === "^") { ctx.moveTo(px, py - r); ctx.lineTo(px + r, py + r * 0.8); ctx.lineTo(px - r, py + r * 0.8); ctx.closePath(); }
    else if (shape === "s") { ctx.rect(px - r * 0.85, py - r * 0.85, r * 1.7, r * 1.7); }
    else if (shape === "D") { ctx.moveTo(px, py - r); ctx.lineTo(px + r, py); ctx.lineTo(px, py + r); ctx.lineTo(px - r, py); ctx.closePath(); }
    else { ctx.moveTo(px + r, py); ctx.arc(px, py, r, 0, 2 * Math.PI); }
  }
  function polyline(xs, ys) {
    for (let k = 0; k < xs.length; k++) {
      const [px, py] = toScreen(xs[k], ys[k]);
      if (k === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    }
  }
  function roadLine(i) {
    const n = D.nodes[i], line = n[11] && n[11].polyline;
    if (line && line.length > 1) return [line.map((p) => p[0]), line.map((p) => p[1])];
    const ends = scene.edges.filter((e) => e[1] === n[0] && (e[3] === "road_from" || e[3] === "road_to"))
      .map((e) => scene.byNode.get(e[2])).filter((j) => j !== undefined);
    return ends.length === 2 ? [[vx[ends[0]], vx[ends[1]]], [vy[ends[0]], vy[ends[1]]]] : null;
  }

  function draw() { baseValid = false; compose(); }
  function compose() {
    const t0 = performance.now();
    if (!baseValid) { drawBase(); baseValid = true; state.timings.base_ms = performance.now() - t0; }
    screen.setTransform(1, 0, 0, 1, 0, 0);
    screen.clearRect(0, 0, canvas.width, canvas.height);
    screen.drawImage(base, 0, 0);
    if (state.hover && state.hover.screen) {
      const [px, py] = state.hover.screen;
      screen.setTransform(dpr, 0, 0, dpr, 0, 0);
      screen.strokeStyle = "#000"; screen.lineWidth = 2; screen.beginPath();
      screen.arc(px, py, 9, 0, 2 * Math.PI); screen.stroke();
    }
    state.timings.compose_ms = performance.now() - t0;
  }
  function drawBase() {
    const L = state.layers, drawn = {};
    LAYERS.forEach(([key]) => { drawn[key] = 0; });
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    ctx.lineJoin = "round"; ctx.lineCap = "round";
    const groups = { road: [], intersection: [], static: [], dynamic: [], map: [], other: [] };
    for (const i of scene.alive) groups[vgroup[i]].push(i);

    if (L.road) {
      ctx.strokeStyle = S.road; ctx.lineWidth = Math.max(3, Math.min(12, 7 * state.scale));
      ctx.beginPath();
      for (const i of groups.road) { const line = roadLine(i); if (line) { polyline(line[0], line[1]); drawn.road++; } }
      ctx.stroke();
    }
    if (L.links) {
      ctx.strokeStyle = "#b5b5b5"; ctx.lineWidth = 0.8; ctx.beginPath();
      for (const e of scene.edges) {
        if (e[3] !== "on") continue;
        const a = scene.byNode.get(e[1]), b = scene.byNode.get(e[2]);
        if (a === undefined || b === undefined) continue;
        const [x0, y0] = toScreen(vx[a], vy[a]), [x1, y1] = toScreen(vx[b], vy[b]);
        ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); drawn.links++;
      }
      ctx.stroke();
    }
    if (L.poses) {
      scene.poses.perAgent.forEach((a, k) => {
        if (!a.seq.length) return;
        ctx.strokeStyle = ctx.fillStyle = S.agents[k % S.agents.length];
        ctx.lineWidth = 1.8; ctx.beginPath(); polyline(a.x, a.y); ctx.stroke();
        ctx.beginPath();
        for (let j = 0; j < a.x.length; j++) { const [px, py] = toScreen(a.x[j], a.y[j]); marker("o", px, py, 1.8); }
        ctx.fill();
        drawn.poses += a.seq.length;
      });
    }
    if (L.loops) {
      for (const l of scene.loops) {
        const inter = l[1] !== l[3];
        const [x0, y0] = toScreen(...scene.poses.where.get(l[1] + "|" + l[2]));
        const [x1, y1] = toScreen(...scene.poses.where.get(l[3] + "|" + l[4]));
        ctx.strokeStyle = inter ? S.inter_loop : S.intra_loop; ctx.lineWidth = inter ? 2 : 1.2;
        ctx.setLineDash(inter ? [] : [5, 3]);
        ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke();
        ctx.setLineDash([]);
        ctx.beginPath(); marker("o", x0, y0, 3.5); marker("o", x1, y1, 3.5); ctx.stroke();
        drawn.loops++;
      }
    }
    if (L.map) {
      ctx.lineWidth = 1;
      for (const e of scene.edges) { // the map layer's own loop edges (the builder's copy of the closures)
        if (e[3] !== "loop") continue;
        const a = scene.byNode.get(e[1]), b = scene.byNode.get(e[2]);
        if (a === undefined || b === undefined) continue;
        ctx.strokeStyle = S.inter_loop; ctx.setLineDash([2, 3]); ctx.beginPath();
        const [x0, y0] = toScreen(vx[a], vy[a]), [x1, y1] = toScreen(vx[b], vy[b]);
        ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke(); ctx.setLineDash([]);
      }
      const byAgent = new Map(); // one path per agent colour
      for (const i of groups.map) {
        const agent = (D.nodes[i][11] || {}).agent_id;
        if (!byAgent.has(agent)) byAgent.set(agent, []);
        byAgent.get(agent).push(i);
      }
      for (const [agent, ids] of byAgent) {
        ctx.strokeStyle = agentColour(agent) + "99"; ctx.beginPath();
        for (const i of ids) { const [px, py] = toScreen(vx[i], vy[i]); marker("o", px, py, 2.6); }
        ctx.stroke();
        drawn.map += ids.length;
      }
    }
    if (L.intersection) {
      ctx.fillStyle = "#fff"; ctx.strokeStyle = "#000"; ctx.lineWidth = 2; ctx.beginPath();
      for (const i of groups.intersection) { const [px, py] = toScreen(vx[i], vy[i]); marker("o", px, py, 6); drawn.intersection++; }
      ctx.fill(); ctx.stroke();
    }
    if (L.static) {
      const byClass = new Map();
      for (const i of groups.static) { const k = D.nodes[i][3]; if (!byClass.has(k)) byClass.set(k, []); byClass.get(k).push(i); }
      for (const [name, ids] of byClass) {
        const [colour, shape] = classStyle(name);
        if (state.scale > 6) { // zoomed in: the boxes at their true size and heading
          ctx.fillStyle = colour + "55"; ctx.strokeStyle = "#000"; ctx.lineWidth = 0.6;
          for (const i of ids) {
            const box = D.nodes[i][10];
            if (!box) continue;
            const [px, py] = toScreen(vx[i], vy[i]);
            ctx.save(); ctx.translate(px, py); ctx.rotate(-box[3]);
            ctx.fillRect(-box[0] * state.scale / 2, -box[1] * state.scale / 2, box[0] * state.scale, box[1] * state.scale);
            ctx.strokeRect(-box[0] * state.scale / 2, -box[1] * state.scale / 2, box[0] * state.scale, box[1] * state.scale);
            ctx.restore();
          }
        }
        ctx.fillStyle = colour; ctx.strokeStyle = "#000"; ctx.lineWidth = 0.5; ctx.beginPath();
        for (const i of ids) { const [px, py] = toScreen(vx[i], vy[i]); marker(shape, px, py, 3.6); }
        ctx.fill();
        if (ids.length <= 3000) ctx.stroke(); // outlines cost as much as the fill; dense classes go without
        drawn.static += ids.length;
      }
    }
    if (L.dynamic) {
      for (const parked of [true, false]) {
        ctx.beginPath();
        for (const i of groups.dynamic) {
          const attrs = D.nodes[i][11] || {};
          if (Boolean(attrs.parked) !== parked) continue;
          const [px, py] = toScreen(vx[i], vy[i]);
          marker(parked ? "s" : "^", px, py, 3.2); drawn.dynamic++;
        }
        ctx.lineWidth = 1.1;
        if (parked) { ctx.strokeStyle = S.parked; ctx.stroke(); } else { ctx.fillStyle = S.moving; ctx.fill(); }
      }
    }
    if (L.other) {
      ctx.strokeStyle = "#999"; ctx.lineWidth = 1.2; ctx.beginPath();
      for (const i of groups.other) {
        const [px, py] = toScreen(vx[i], vy[i]);
        ctx.moveTo(px - 3, py - 3); ctx.lineTo(px + 3, py + 3); ctx.moveTo(px + 3, py - 3); ctx.lineTo(px - 3, py + 3);
        drawn.other++;
      }
      ctx.stroke();
    }
    if (L.events) drawn.events = drawEvents();
    state.drawn = drawn;
    document.getElementById("counts").textContent = `revision ${scene.R}` +
      (scene.P !== null && scene.P !== undefined ? ` · pose revision ${scene.P}` : "") +
      ` · ${scene.alive.length} nodes · scale ${state.scale.toFixed(2)} px/m`;
    LAYERS.forEach(([key]) => { const c = document.getElementById("count-" + key); if (c) c.textContent = drawn[key]; });
  }

  const EVENT_COLOURS = { merge: "#b0006a", split: "#c65d00", create: "#1a7f2e", delete: "#b00020",
                          update: "#1f4fbf", retransform: "#888888" };
  // where an event's node is drawn: its version as of R, else the version that ended at R (absorbed, deleted)
  function eventPosition(nodeId) {
    const i = scene.byNode.get(nodeId);
    if (i !== undefined) return { i, gone: false };
    const versions = versionsOf.get(nodeId) || [];
    for (let k = versions.length - 1; k >= 0; k--) if (vto[versions[k]] === scene.R) return { i: versions[k], gone: true };
    return null;
  }
  function drawEvents() {
    // one path per (colour, dashed): a revision can have hundreds of events, and each stroke call costs
    const paths = new Map();
    const pathFor = (colour, dashed, width) => {
      const key = colour + (dashed ? "|d" : "|s") + width;
      if (!paths.has(key)) paths.set(key, { colour, dashed, width, path: new Path2D() });
      return paths.get(key).path;
    };
    let n = 0;
    for (const e of scene.events) {
      if (e[2] === "retransform") continue; // a new pose moves many nodes a little: listed, not ringed
      const colour = EVENT_COLOURS[e[2]] || "#333";
      if (e[2] === "merge" || e[2] === "split") { // lines from the absorbed nodes to the survivor, from a source to its parts
        const hub = e[5].find((p) => p[1] === "survivor" || p[1] === "source");
        const h = hub ? eventPosition(hub[0]) : null;
        if (h) {
          const [hx, hy] = toScreen(vx[h.i], vy[h.i]);
          const path = pathFor(colour, true, 1.4);
          for (const [nodeId, role] of e[5]) {
            if (role === "survivor" || role === "source") continue;
            const at = eventPosition(nodeId);
            if (!at) continue;
            const [px, py] = toScreen(vx[at.i], vy[at.i]);
            path.moveTo(px, py); path.lineTo(hx, hy);
          }
        }
      }
      for (const [nodeId] of e[5]) {
        const at = eventPosition(nodeId);
        if (!at) continue;
        const [px, py] = toScreen(vx[at.i], vy[at.i]);
        if (px < -20 || py < -20 || px > W + 20 || py > H + 20) { n++; continue; }
        const path = pathFor(colour, at.gone, 2.2);
        path.moveTo(px + 10, py); path.arc(px, py, 10, 0, 2 * Math.PI);
        if (at.gone) { path.moveTo(px - 6, py - 6); path.lineTo(px + 6, py + 6); path.moveTo(px + 6, py - 6); path.lineTo(px - 6, py + 6); }
        n++;
      }
    }
    for (const { colour, dashed, width, path } of paths.values()) {
      ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dashed ? [3, 2] : []);
      ctx.stroke(path);
    }
    ctx.setLineDash([]);
    return n;
  }

  // -- hover --------------------------------------------------------------------------------------
  function fmt(v) { return typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toFixed(2)) : String(v); }
  function describeNode(i) {
    const n = D.nodes[i];
    const lines = [`${n[2]} / ${n[3]}${n[4] ? " — " + n[4] : ""}`, `node ${n[0]} · version ${n[1]} · valid [${n[5]}, ${n[6] === null ? "now" : n[6]})`,
                   `position (${fmt(n[7])}, ${fmt(n[8])}, ${fmt(n[9])})`];
    if (n[10]) lines.push(`box ${fmt(n[10][0])} × ${fmt(n[10][1])} × ${fmt(n[10][2])} m, yaw ${fmt(n[10][3] * 180 / Math.PI)}°`);
    const attrs = n[11] || {};
    for (const k of Object.keys(attrs)) {
      const v = attrs[k];
      if (k === "polyline") lines.push(`polyline: ${v.length} points`);
      else lines.push(`${k}: ${typeof v === "object" ? JSON.stringify(v) : fmt(v)}`);
    }
    const events = D.events.filter((e) => e[1] === scene.R && e[5].some((p) => p[0] === n[0]));
    for (const e of events) lines.push(`event at this revision: ${e[2]} (${e[5].map((p) => p[0] + ":" + p[1]).join(", ")})`);
    return lines.join("\n");
  }
  function pick(px, py) {
    let best = null, bestD = 9 * 9;
    const consider = (sx, sy, item, bias) => {
      const d = (sx - px) ** 2 + (sy - py) ** 2 + bias;
      if (d < bestD) { bestD = d; best = Object.assign(item, { screen: [sx, sy] }); }
    };
    for (const i of scene.alive) {
      if (!state.layers[vgroup[i]]) continue;
      const [sx, sy] = toScreen(vx[i], vy[i]);
      consider(sx, sy, { kind: "node", index: i, node_id: D.nodes[i][0], layer: D.nodes[i][2] }, vgroup[i] === "map" ? 4 : 0);
    }
    if (state.layers.poses) {
      scene.poses.perAgent.forEach((a, k) => {
        for (let j = 0; j < a.seq.length; j++) {
          const [sx, sy] = toScreen(a.x[j], a.y[j]);
          consider(sx, sy, { kind: "keyframe", agent: D.poses.agents[k], seq: a.seq[j], x: a.x[j], y: a.y[j] }, 6);
        }
      });
    }
    return best;
  }
  function showHover(px, py) {
    const hit = pick(px, py);
    state.hover = hit;
    if (!hit) { tooltip.hidden = true; compose(); return; }
    tooltip.textContent = hit.kind === "node" ? describeNode(hit.index)
      : `keyframe ${hit.agent} / ${hit.seq}\npose revision ≤ ${scene.P}\nposition (${fmt(hit.x)}, ${fmt(hit.y)})`;
    hit.text = tooltip.textContent;
    tooltip.hidden = false;
    tooltip.style.left = Math.min(px + 14, W - 300) + "px";
    tooltip.style.top = Math.min(py + 14, H - 120) + "px";
    compose();
  }

  // -- panel --------------------------------------------------------------------------------------
  function buildLayerToggles() {
    const box = document.getElementById("layers");
    for (const [key, label, colour] of LAYERS) {
      const row = document.createElement("label");
      row.className = "layer";
      row.innerHTML = `<input type="checkbox" id="layer-${key}"${state.layers[key] ? " checked" : ""}><span class="swatch" style="background:${colour}"></span>` +
        `${label}<span class="count" id="count-${key}"></span>`;
      box.appendChild(row);
      row.querySelector("input").addEventListener("change", (e) => {
        state.layers[key] = e.target.checked;
        if (state.hover && !e.target.checked) { state.hover = null; tooltip.hidden = true; }
        draw();
      });
    }
  }
  function eventText(e) {
    const roles = {};
    for (const [id, role] of e[5]) (roles[role] = roles[role] || []).push(id);
    if (e[2] === "merge") return `merge: ${roles.survivor || "?"} ← absorbed ${(roles.absorbed || []).join(", ")}`;
    if (e[2] === "split") return `split: ${roles.source || "?"} → new ${(roles.part || []).join(", ")}`;
    return `${e[2]}: ${e[5].map((p) => p[0]).join(", ")}`;
  }
  function updatePanel() {
    const info = revs.length ? revs[state.index] : null;
    document.getElementById("revision-label").textContent = info
      ? `graph revision ${info[0]} (${state.index + 1} of ${revs.length})` : "no graph revision yet";
    document.getElementById("revision-info").textContent = info
      ? `cause ${info[1]}${info[2] ? " " + info[2] : ""} · pose revision ${info[3] === null ? "none" : info[3]} · ` +
        new Date(info[4] * 1000).toISOString().replace("T", " ").slice(0, 19) + " UTC"
      : (D.meta.latest_pose_revision !== null ? `poses of pose revision ${D.meta.latest_pose_revision}` : "");
    const counts = {};
    for (const e of scene.events) counts[e[2]] = (counts[e[2]] || 0) + 1;
    document.getElementById("event-summary").textContent = scene.events.length
      ? Object.entries(counts).map(([k, n]) => `${n} ${k}`).join(" · ") : "no events";
    const list = document.getElementById("event-list");
    list.textContent = "";
    const order = ["merge", "split", "create", "delete", "update", "retransform"];
    const sorted = scene.events.slice().sort((a, b) => order.indexOf(a[2]) - order.indexOf(b[2]) || a[0] - b[0]);
    for (const e of sorted.slice(0, 200)) {
      const li = document.createElement("li");
      li.className = "ev-" + e[2];
      li.textContent = eventText(e);
      li.dataset.node = e[5].length ? e[5][0][0] : "";
      li.addEventListener("click", () => {
        const at = e[5].length ? eventPosition(e[5][0][0]) : null;
        if (at) { state.cx = vx[at.i]; state.cy = vy[at.i]; state.scale = Math.max(state.scale, 4); draw(); }
      });
      list.appendChild(li);
    }
    if (sorted.length > 200) { const li = document.createElement("li"); li.textContent = `… ${sorted.length - 200} more`; list.appendChild(li); }
  }
  function selectIndex(i) {
    const t0 = performance.now();
    state.index = Math.max(0, Math.min(revs.length - 1, i));
    computeScene(); state.timings.scene_ms = performance.now() - t0; updatePanel();
    state.timings.panel_ms = performance.now() - t0 - state.timings.scene_ms;
    state.hover = null; tooltip.hidden = true;
    draw();
  }

  // -- events -------------------------------------------------------------------------------------
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = { x: e.offsetX, y: e.offsetY, cx: state.cx, cy: state.cy, moved: false }; canvas.classList.add("dragging"); });
  window.addEventListener("mouseup", () => { drag = null; canvas.classList.remove("dragging"); });
  canvas.addEventListener("mousemove", (e) => {
    if (drag) {
      const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
      state.cx = drag.cx - dx / state.scale; state.cy = drag.cy + dy / state.scale;
      draw();
      return;
    }
    showHover(e.offsetX, e.offsetY);
  });
  canvas.addEventListener("mouseleave", () => { state.hover = null; tooltip.hidden = true; compose(); });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const [wx, wy] = toWorld(e.offsetX, e.offsetY);
    const f = Math.exp(-e.deltaY * 0.0015);
    state.scale = Math.min(500, Math.max(0.005, state.scale * f));
    state.cx = wx - (e.offsetX - W / 2) / state.scale; state.cy = wy + (e.offsetY - H / 2) / state.scale;
    draw();
  }, { passive: false });
  slider.addEventListener("input", () => selectIndex(Number(slider.value)));
  document.getElementById("fit").addEventListener("click", () => { fit(); draw(); });
  window.addEventListener("resize", () => { resize(); draw(); });

  // -- start --------------------------------------------------------------------------------------
  document.getElementById("title").textContent = D.meta.title;
  document.getElementById("source").textContent = `${D.meta.source} · ${NV} node versions · ${D.events.length} events`;
  slider.max = String(Math.max(0, revs.length - 1));
  slider.value = String(state.index);
  slider.disabled = revs.length < 2;
  buildLayerToggles();
  resize(); fit(); computeScene(); updatePanel(); draw();

  Object.assign(state, {
    ready: true,
    worldToScreen: (x, y) => toScreen(x, y),
    // CSS pixels of a node as drawn now, relative to the canvas (null when it does not exist at this revision)
    screenOf: (nodeId) => { const i = scene.byNode.get(nodeId); return i === undefined ? null : toScreen(vx[i], vy[i]); },
    aliveNodes: () => scene.alive.map((i) => D.nodes[i][0]),
    select: selectIndex,
  });
  window.viewerState = state;
})();
