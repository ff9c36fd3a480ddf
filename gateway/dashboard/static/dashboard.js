// rodfeed dashboard: renders the server-sent sections of /events; no framework, no build.
// Everything that came from the broker is put in with textContent, never as HTML.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const view = { rig: null, source: null, layout: null, session: null, sections: {}, ages: [], at: {}, stale: {} };

// -- small helpers ------------------------------------------------------------------------

function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) if (c !== null && c !== undefined) el.append(c);
  return el;
}

function s(tag, attrs, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) if (v !== null && v !== undefined) el.setAttribute(k, String(v));
  for (const c of children) el.append(c);
  return el;
}

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 1) => (typeof v === "number" && isFinite(v) ? v.toFixed(d) : "—");

function clock(iso) {
  if (!iso) return "";
  const t = new Date(iso);
  return isNaN(t) ? String(iso) : t.toLocaleTimeString([], { hour12: false });
}

function ageText(ms) {
  if (ms === null || ms === undefined) return "age —";
  if (ms < 1000) return `age ${Math.round(ms)} ms`;
  if (ms < 120000) return `age ${(ms / 1000).toFixed(1)} s`;
  return `age ${Math.round(ms / 60000)} min`;
}

function badge(level, word, cls = "badge") {
  return h("span", { class: `${cls} mark`, "data-level": level, text: word });
}

// -- the stream ---------------------------------------------------------------------------

function chooseRig(rig) {
  if (rig === view.rig && view.source) return;
  view.rig = rig;
  if (rig) history.replaceState(null, "", `#rig=${encodeURIComponent(rig)}`);
  connect();
}

function connect() {
  if (view.source) view.source.close();
  const url = "/events" + (view.rig ? `?rig=${encodeURIComponent(view.rig)}` : "");
  const source = new EventSource(url);
  view.source = source;
  for (const [name, render] of Object.entries(RENDER)) {
    source.addEventListener(name, (e) => {
      const data = JSON.parse(e.data);
      view.sections[name] = data;
      // When it came, by this page's clock: what it says ages from here, also when
      // nothing more comes (a stream that stops must not leave a value looking fresh).
      view.at[name] = performance.now();
      render(data);
    });
  }
  source.onopen = () => setPill($("link"), "ok", "page: live");
  source.onerror = () => setPill($("link"), "bad", "page: reconnecting");
}

function setPill(el, level, text) {
  el.dataset.level = level;
  el.replaceChildren(h("span", { class: "mark", text }));
}

// -- sections -----------------------------------------------------------------------------

const STATE_LEVEL = { ready: "ok", feeding: "info", degraded: "warn", starting: "info", fault: "bad", stopping: "warn" };

function renderRigs(rigs) {
  const nav = $("rigs");
  nav.replaceChildren();
  if (!rigs.length) {
    nav.append(h("span", { class: "muted", text: "no rig on the broker yet" }));
    return;
  }
  for (const r of rigs) {
    const online = r.status === "online";
    // The server says when a rig's state goes stale (model.sweep), for every rig.
    const old = r.problem || r.stale;
    const level = online ? (old ? "unknown" : STATE_LEVEL[r.state] || "unknown") : "bad";
    const button = h(
      "button",
      { class: "rig-btn", type: "button", "data-level": level, "data-rig": r.rig, "aria-pressed": r.rig === view.rig ? "true" : "false" },
      h("span", { class: "dot", "aria-hidden": "true" }),
      h("span", { text: r.rig }),
      h("span", { class: "sub", text: online ? (r.problem ? "state unreadable" : r.age_s === null ? "no state yet" : old ? "no news" : r.state || "online") : r.status }),
    );
    button.addEventListener("click", () => chooseRig(r.rig));
    nav.append(button);
  }
  if (!view.rig || !rigs.some((r) => r.rig === view.rig)) {
    const first = rigs.find((r) => r.status === "online") || rigs[0];
    if (!view.rig) chooseRig(first.rig);
  }
}

function renderBroker(b) {
  if (b.connected) setPill($("broker"), "ok", "broker: connected");
  else setPill($("broker"), "bad", b.error ? "broker: lost — last known values" : "broker: connecting");
  $("broker").title = b.error || b.url || "";
}

// Seconds since a section's value was made, by the server's `age` when it was sent and
// this page's clock since; null when it is within `limit` (fresh), else the age.
function staleFor(ageS, limitS, section) {
  if (ageS === null || ageS === undefined) return Infinity;
  const since = (performance.now() - (view.at[section] || performance.now())) / 1000;
  const age = ageS + since;
  return limitS && age > limitS ? age : null;
}

function sinceText(secondsAgo) {
  return new Date(Date.now() - secondsAgo * 1000).toLocaleTimeString([], { hour12: false });
}

function durationText(s) {
  return s < 120 ? `${Math.round(s)} s` : `${Math.round(s / 60)} min`;
}

// Why the state shown is not now, in words; null when it is.
function stateStaleness(st) {
  const unreadable = (st.problems || []).find((p) => p.topic === "state");
  if (unreadable) {
    const since = unreadable.since_s_ago + (performance.now() - (view.at.state || 0)) / 1000;
    return `state of rig ${st.rig} ${unreadable.text.replace(/^state /, "")} since ${sinceText(since)}`;
  }
  if (st.age_s === null || st.age_s === undefined) return `no state from rig ${st.rig} yet`;
  const age = staleFor(st.age_s, st.stale_after_s, "state");
  if (age === null) return null;
  return `no state from rig ${st.rig} for ${durationText(age)} (last at ${sinceText(age)}): what it said then is not shown as now`;
}

function renderState(st) {
  $("rig-name").textContent = st ? st.rig : "";
  const word = $("state-word");
  const why = $("why");
  const meta = $("state-meta");
  why.replaceChildren();
  meta.replaceChildren();
  if (!st) {
    word.dataset.level = "unknown";
    word.textContent = "no rig";
    view.stale.state = null;
    return;
  }
  const offline = st.status !== "online";
  const stale = offline ? null : stateStaleness(st);
  view.stale.state = stale;
  $("state-card").dataset.stale = stale || offline ? "yes" : "no";
  word.dataset.level = offline ? "bad" : stale ? "unknown" : (STATE_LEVEL[st.state] || "unknown");
  word.textContent = offline ? `offline` : stale ? "state unknown" : (st.state || "no state yet");
  if (offline) why.append(h("li", { text: st.state ? `gateway offline; last said: ${st.state}` : "gateway offline" }));
  if (stale) why.append(h("li", { class: "stale", text: stale }));
  if (stale && st.state) why.append(h("li", { class: "muted", text: `last said: ${st.state}${st.time ? ` at ${clock(st.time)}` : ""}` }));
  for (const p of st.problems || []) {
    if (p.topic === "state") continue;
    const since = p.since_s_ago + (performance.now() - (view.at.state || 0)) / 1000;
    why.append(h("li", { class: "warning", text: `${p.topic} of rig ${st.rig}: ${p.text.replace(`${p.topic} `, "")} since ${sinceText(since)}` }));
  }
  if (!stale) for (const w of st.why || []) why.append(h("li", { text: w }));
  if (!stale) for (const v of Object.values(st.warnings || {})) why.append(h("li", { class: "warning", text: v }));
  const bits = [];
  if (st.model) bits.push(`model ${st.model.method || "?"} ${st.model.id || ""}`);
  else bits.push("no compensation model");
  if (st.version) bits.push(`rodfeed ${st.version}`);
  if (st.time) bits.push(`state at ${clock(st.time)}`);
  meta.textContent = bits.join(" · ");
  renderRobot(st.robot || {}, offline, stale);
}

const HEALTH_LEVEL = { ok: "ok", stale: "bad", missing: "bad", implausible: "bad", emergency: "bad" };
const SENSOR_NAMES = { lift: "Lift H", translation: "Translation L", angle: "Angle θ" };

function sensorStale(x) {
  if (x.stale && !view.at.sensors) return Infinity;
  const since = (performance.now() - (view.at.sensors || performance.now())) / 1000;
  const age = x.received_ms_ago / 1000 + since;
  return x.stale || age * 1000 > x.stale_after_ms ? age : null;
}

function renderSensors(list) {
  const row = $("sensors");
  row.replaceChildren();
  view.ages = [];
  view.stale.sensors = null;
  if (!list || !list.length) {
    row.append(h("p", { class: "muted", text: "no sensor values yet" }));
    return;
  }
  const now = performance.now();
  const offline = view.sections.state && view.sections.state.status !== "online";
  for (const x of list) {
    const old = sensorStale(x);
    if (old !== null) view.stale.sensors = old;
    const level = old !== null ? "unknown" : HEALTH_LEVEL[x.health] || (x.health ? "warn" : "unknown");
    const age = h("div", { class: "age num" });
    if (old === null) view.ages.push({ el: age, base: x.age_ms, at: now });
    else age.textContent = offline ? "gateway offline" : isFinite(old) ? `no value for ${durationText(old)}` : "no value";
    const digits = x.unit === "°" ? 2 : 1;
    row.append(
      h("div", { class: "sensor", "data-level": level, "data-sensor": x.name, "data-stale": old !== null ? "yes" : "no" },
        h("div", { class: "name", text: SENSOR_NAMES[x.name] || x.name }),
        h("div", { class: "value num" }, h("span", { class: "v", text: old !== null ? "—" : fmt(x.value, digits) }), h("span", { class: "unit", text: x.unit })),
        h("div", { class: "health mark", text: old !== null ? "unknown" : x.health || "unknown" }),
        age,
        old === null && x.detail && x.detail !== x.health && x.detail !== "ok" ? h("div", { class: "detail", text: x.detail }) : null,
      ),
    );
  }
  tickAges();
  moveCurrent();
}

function tickAges() {
  const now = performance.now();
  for (const a of view.ages) a.el.textContent = ageText(a.base === null ? null : a.base + (now - a.at));
}

// What was fresh when it came goes stale by this page's clock: drawn again when it does.
function tickStale() {
  const st = view.sections.state;
  if (st && st.status === "online" && (stateStaleness(st) === null) !== (view.stale.state === null)) renderState(st);
  const list = view.sections.sensors;
  if (list && list.some((x) => (sensorStale(x) === null) !== (view.stale.sensors === null))) renderSensors(list);
}

// The modes in which the gateway may move the robot (drivers/efort/telegram.py).
const MODE_LEVEL = { remote: "ok", automatic: "ok", manual: "bad" };

function tile(label, level, word, wide = false) {
  return h("div", { class: `tile${wide ? " wide" : ""}`, "data-level": level },
    h("div", { class: "label", text: label }), h("div", { class: "word mark", text: word }));
}

function renderRobot(r, offline, stale) {
  const box = $("robot");
  box.replaceChildren();
  if (stale) {
    // The interlocks of a state that is not now are not shown: e-stop "clear" from a
    // minute ago is not an e-stop that is clear.
    const why = "unknown";
    for (const label of ["link", "mode", "servo", "e-stop", "alarm", "ready to move"]) box.append(tile(label, "unknown", why));
    box.append(tile("interlocks", "unknown", "no fresh state from the gateway", true));
    return;
  }
  const known = (v) => v !== null && v !== undefined;
  box.append(
    tile("link", r.connected ? "ok" : "bad", r.connected ? "connected" : "not connected"),
    tile("mode", MODE_LEVEL[r.mode] || (known(r.mode) ? "warn" : "unknown"), r.mode || "unknown"),
    tile("servo", r.servo ? "ok" : known(r.servo) ? "bad" : "unknown", r.servo ? "on" : known(r.servo) ? "off" : "unknown"),
    tile("e-stop", r.estop ? "bad" : known(r.estop) ? "ok" : "unknown", r.estop ? "PRESSED" : known(r.estop) ? "clear" : "unknown"),
    tile("alarm", r.alarm ? "bad" : known(r.alarm) ? "ok" : "unknown", r.alarm ? "ALARM" : known(r.alarm) ? "none" : "unknown"),
    tile("ready to move", r.not_ready || offline ? "bad" : "ok", r.not_ready || offline ? "no" : "yes"),
  );
  if (r.not_ready) box.append(tile("not ready because", "bad", r.not_ready, true));
}

function renderFeeds(feeds) {
  const list = $("feeds");
  list.replaceChildren();
  if (!feeds || !feeds.length) {
    list.append(h("li", { class: "muted", text: "no feed seen yet" }));
    return;
  }
  for (const f of feeds) {
    const level = f.ok === true ? "ok" : f.ok === false ? "bad" : "info";
    const word = f.ok === true ? "placed" : f.ok === false ? "refused" : f.outcome;
    list.append(
      h("li", { class: "feed", "data-outcome": f.stage },
        badge(level, word),
        h("span", { class: "what", text: `${f.name}${f.source ? ` · ${f.source}` : ""}` }),
        h("span", { class: "when num", text: clock(f.time) }),
        f.why ? h("span", { class: "why-text", text: f.why }) : null,
      ),
    );
  }
}

function renderLog(log) {
  const list = $("log");
  list.replaceChildren();
  for (const e of (log && log.events) || []) {
    list.append(h("li", { class: e.bad ? "bad" : "" }, h("span", { class: "when num", text: clock(e.time) }), h("span", { text: e.text })));
  }
  $("missed").textContent = log && log.missed ? `(${log.missed} missed)` : "";
}

function renderTarget() {}

// -- the working range: H × θ, coloured by L -------------------------------------------

function ramp(t) {
  // A perceptual ramp (viridis-like): dark blue → teal → yellow.
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.min(1, Math.max(0, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(x));
  const f = x - i;
  const c = stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * f));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

function renderPlot(t) {
  const lay = view.layout;
  const wrap = $("plot-wrap");
  if (!lay || !t) return;
  const W = 520, H = 400, m = { l: 62, r: 16, t: 12, b: 46 };
  const wr = lay.working_range;
  const a0 = wr.angle_deg.min, a1 = wr.angle_deg.max, h0 = wr.height_mm.min, h1 = wr.height_mm.max;
  const l0 = wr.translation_mm.min, l1 = wr.translation_mm.max;
  const x = (a) => m.l + ((a - a0) / (a1 - a0)) * (W - m.l - m.r);
  const y = (hh) => H - m.b - ((hh - h0) / (h1 - h0)) * (H - m.t - m.b);
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": "taught poses, height against angle, coloured by translation" });
  svg.append(s("rect", { x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b, fill: "#0b0f14", stroke: "#2a313c" }));
  const sec = lay.sectors || {};
  const every = (step, span, px) => Math.max(1, Math.ceil(48 / ((step / span) * px)));
  if (sec.angle_step_deg > 0) {
    const k = every(sec.angle_step_deg, a1 - a0, W - m.l - m.r);
    let i = 0;
    for (let a = a0; a <= a1 + 1e-9; a += sec.angle_step_deg, i++) {
      svg.append(s("line", { x1: x(a), x2: x(a), y1: m.t, y2: H - m.b, stroke: "#222a35" }));
      if (i % k === 0) svg.append(s("text", { x: x(a), y: H - m.b + 20, "text-anchor": "middle" }, document.createTextNode(`${Math.round(a)}°`)));
    }
  }
  if (sec.height_step_mm > 0) for (let hh = h0; hh <= h1 + 1e-9; hh += sec.height_step_mm) {
    svg.append(s("line", { x1: m.l, x2: W - m.r, y1: y(hh), y2: y(hh), stroke: "#222a35" }));
    svg.append(s("text", { x: m.l - 6, y: y(hh) + 4, "text-anchor": "end" }, document.createTextNode(`${Math.round(hh)}`)));
  }
  for (const ex of lay.exclusions || []) {
    if (!ex.height_mm && !ex.angle_deg) continue;
    const ea = ex.angle_deg || { min: a0, max: a1 }, eh = ex.height_mm || { min: h0, max: h1 };
    svg.append(s("rect", { x: x(Math.max(a0, ea.min)), y: y(Math.min(h1, eh.max)), width: x(Math.min(a1, ea.max)) - x(Math.max(a0, ea.min)), height: y(Math.max(h0, eh.min)) - y(Math.min(h1, eh.max)), fill: "#ff6b6122", stroke: "#ff6b6166" }));
  }
  svg.append(s("text", { x: (W + m.l) / 2, y: H - 6, "text-anchor": "middle" }, document.createTextNode("angle θ (°)")));
  svg.append(s("text", { x: 16, y: (H - m.b) / 2, transform: `rotate(-90 16 ${(H - m.b) / 2})`, "text-anchor": "middle" }, document.createTextNode("height H (mm)")));
  const colour = (l) => (typeof l === "number" ? ramp((l - l0) / (l1 - l0)) : "#8b98a5");
  for (const p of t.points || []) {
    const tip = `H ${fmt(p.height_mm)} mm · L ${fmt(p.translation_mm)} mm · θ ${fmt(p.angle_deg, 2)}°${p.label ? ` (${p.label})` : ""}`;
    svg.append(s("circle", { cx: x(p.angle_deg), cy: y(p.height_mm), r: 8, fill: colour(p.translation_mm), stroke: "#0d1117", "stroke-width": 2, class: "taught" }, s("title", {}, document.createTextNode(tip))));
  }
  if (t.next) {
    const nx = x(t.next.angle_deg), ny = y(t.next.height_mm);
    svg.append(s("path", { d: `M${nx} ${ny - 11} L${nx + 11} ${ny} L${nx} ${ny + 11} L${nx - 11} ${ny} Z`, fill: "none", stroke: "#e3b341", "stroke-width": 2.5, "stroke-dasharray": "4 3", class: "next" }));
    svg.append(s("text", { x: nx + 14, y: ny - 8, fill: "#e3b341" }, document.createTextNode("next")));
  }
  const marker = s("g", { class: "current", visibility: "hidden" },
    s("circle", { r: 10, fill: "none", stroke: "#58a6ff", "stroke-width": 2.5 }),
    s("line", { x1: -16, x2: 16, y1: 0, y2: 0, stroke: "#58a6ff", "stroke-width": 1.5 }),
    s("line", { x1: 0, x2: 0, y1: -16, y2: 16, stroke: "#58a6ff", "stroke-width": 1.5 }));
  svg.append(marker);
  view.plot = { x, y, marker, fallback: t.current };
  moveCurrent();
  wrap.replaceChildren(svg);
  const n = (t.points || []).length;
  const filed = typeof t.rows === "number" ? `${t.rows} in the teaching file${t.truncated ? `, the last ${n} drawn` : ""}` : `${Math.max(n, t.seen || 0)} seen taught`;
  const count = t.k !== null && t.k !== undefined && t.n ? `${t.k} of ${t.n} taught · ${filed}` : filed;
  $("taught-count").textContent = `(${count})`;
  const legend = $("plot-legend");
  const bar = h("span", { class: "ramp" });
  bar.style.background = `linear-gradient(90deg, ${[0, 0.25, 0.5, 0.75, 1].map(ramp).join(",")})`;
  const keys = [
    h("span", { class: "key" }, h("span", { text: `L ${Math.round(l0)} mm` }), bar, h("span", { text: `${Math.round(l1)} mm` })),
    h("span", { class: "key", text: "⊕ rig now (blue)" }),
  ];
  if (t.next) keys.push(h("span", { class: "key", text: "◇ next pose (amber)" }));
  if ((lay.exclusions || []).length) keys.push(h("span", { class: "key", text: "▨ excluded" }));
  legend.replaceChildren(...keys);
}

function moveCurrent() {
  const p = view.plot;
  if (!p) return;
  // Where the rig is now: not drawn from values that are not now.
  const list = view.sections.sensors || [];
  const old = list.some((x) => sensorStale(x) !== null);
  const c = old ? null : currentFromSensors() || p.fallback;
  if (!c) { p.marker.setAttribute("visibility", "hidden"); return; }
  p.marker.setAttribute("transform", `translate(${p.x(c.angle_deg).toFixed(1)} ${p.y(c.height_mm).toFixed(1)})`);
  p.marker.setAttribute("visibility", "visible");
}

function currentFromSensors() {
  const v = {};
  for (const x of view.sections.sensors || []) v[x.name] = x.value;
  if (typeof v.lift !== "number" || typeof v.angle !== "number") return null;
  return { height_mm: v.lift, angle_deg: v.angle, translation_mm: v.translation };
}

// -- the commissioning guide --------------------------------------------------------------

const AXES = { height_mm: ["ΔH", "mm", 1], translation_mm: ["ΔL", "mm", 1], angle_deg: ["Δθ", "°", 2] };

function signed(v, d) {
  return typeof v === "number" && isFinite(v) ? `${v >= 0 ? "+" : "−"}${Math.abs(v).toFixed(d)}` : "—";
}

function distanceText(d) {
  if (d === null || d === undefined) return "—";
  if (typeof d === "number") return fmt(d, 1);
  return Object.entries(d).map(([k, v]) => {
    const [name, unit, digits] = AXES[k] || [k.replace(/_/g, " "), "", 2];
    return `${name} ${signed(v, digits)}${unit === "°" ? unit : ` ${unit}`}`.trim();
  }).join(" · ");
}

function verdictText(v) {
  if (typeof v === "string") return v;
  if (v.line) return v.line;
  return Object.entries(v).filter(([, x]) => typeof x !== "object").map(([a, x]) => `${a.replace(/_/g, " ")}: ${x}`).join(" · ");
}

function renderGuide(g) {
  const box = $("guide");
  box.replaceChildren();
  $("guide-card").dataset.active = g ? "yes" : "no";
  if (!g) {
    box.append(h("p", { class: "muted", text: "no commissioning in progress" }));
    return;
  }
  const k = g.k ?? 0, n = g.n ?? 0;
  const bar = h("div");
  bar.style.width = n ? `${Math.min(100, (100 * k) / n)}%` : "0";
  box.append(
    h("div", { class: "guide-head" },
      h("span", { class: "guide-k num", id: "guide-k", text: n ? `${k} of ${n}` : `${k}` }),
      h("span", { class: "guide-phase", id: "guide-phase", text: g.phase || "" }),
    ),
    h("div", { class: "progress", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": n, "aria-valuenow": k }, bar),
  );
  if (g.verdict) {
    const ready = typeof g.verdict === "object" ? g.verdict.ready : null;
    box.append(h("div", { class: "guide-banner mark", id: "guide-banner", "data-level": ready === false ? "bad" : ready === true ? "ok" : "info", text: verdictText(g.verdict) }));
  } else if (g.next) {
    const there = g.within_tolerance;
    const hold = g.auto ? `in position: hold still${g.still_s ? ` (${fmt(g.still_s, 1)} s)` : ""}, the guide teaches it` : "in position: teach this pose now";
    box.append(h("div", { class: "guide-banner mark", id: "guide-banner", "data-level": there ? "ok" : "warn", text: there ? hold : "move the rig to the next pose" }));
  } else if (g.phase) {
    box.append(h("div", { class: "guide-banner mark", id: "guide-banner", "data-level": "info", text: g.message || g.phase }));
  }
  const dl = h("dl", { class: "kv" });
  const row = (a, b) => dl.append(h("dt", { text: a }), h("dd", { class: "num", text: b }));
  if (g.next) {
    const what = g.next_kind === "check" ? "next pose (kept back for the check)" : "next pose";
    row(what, `H ${fmt(g.next.height_mm)} mm · L ${fmt(g.next.translation_mm)} mm · θ ${fmt(g.next.angle_deg, 2)}°`);
    if (g.next_label) row("label", g.next_label);
    row("to go", distanceText(g.distance));
  }
  if (g.tolerance) {
    row("tolerance", Object.entries(g.tolerance).map(([a, v]) => {
      const [name, unit] = AXES[a] || [a, ""];
      return `${name.replace("Δ", "")} ±${v}${unit === "°" ? unit : ` ${unit}`}`;
    }).join(" · "));
  }
  if (g.taught !== null && g.to_teach !== null) row("taught", `${g.taught} of ${g.to_teach}${g.kept_back ? `, ${g.kept_back} kept back for the check` : ""}`);
  if (g.message && !(g.phase && !g.next && !g.verdict)) row("guide says", g.message);
  if (g.plan) row("plan", String(g.plan));
  for (const [a, b] of Object.entries(g.more || {})) row(a.replace(/_/g, " "), typeof b === "number" ? fmt(b, 2) : String(b));
  if (g.time) row("updated", clock(g.time));
  box.append(dl);
}

// The list of rigs comes whole when the stream opens (`rigs`), then as the entries of
// the rigs that changed (`rig-updates`), merged here into the list.
function mergeRigs(changed) {
  const byName = new Map((view.sections.rigs || []).map((r) => [r.rig, r]));
  for (const r of changed) byName.set(r.rig, r);
  const rigs = [...byName.values()].sort((a, b) => (a.rig < b.rig ? -1 : a.rig > b.rig ? 1 : 0));
  view.sections.rigs = rigs;
  view.at.rigs = performance.now();
  renderRigs(rigs);
}

const RENDER = {
  rigs: renderRigs,
  "rig-updates": mergeRigs,
  broker: renderBroker,
  state: renderState,
  sensors: renderSensors,
  feeds: renderFeeds,
  taught: renderPlot,
  commissioning: renderGuide,
  log: renderLog,
  target: renderTarget,
};

// -- login and commands -------------------------------------------------------------------

async function post(path, body) {
  const headers = { "Content-Type": "application/json" };
  if (view.session && view.session.csrf) headers["X-CSRF-Token"] = view.session.csrf;
  const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body || {}), credentials: "same-origin" });
  let data = {};
  try { data = await r.json(); } catch (e) { data = { ok: false, error: `HTTP ${r.status}` }; }
  return { status: r.status, data };
}

async function loadSession() {
  const r = await fetch("/api/session", { credentials: "same-origin" });
  view.session = await r.json();
  const on = view.session.commands;
  const operator = on && view.session.logged_in;
  $("login-open").hidden = !on || view.session.logged_in;
  $("logout").hidden = !on || !view.session.logged_in;
  // Abort is for anyone who has the page: stopping is never behind a login.
  $("controls").hidden = !on;
  for (const row of document.querySelectorAll(".operator-only")) row.hidden = !operator;
}

function say(text, ok) {
  const el = $("cmd-result");
  el.textContent = text;
  el.className = `result ${ok ? "ok" : "bad"}`;
}

async function command(name, fields) {
  if (!view.rig) return say("choose a rig first", false);
  say(`${name}: sent to ${view.rig}, waiting for the gateway…`, true);
  const { status, data } = await post(`/api/command/${name}`, { rig: view.rig, fields });
  if (status === 401 || status === 403) await loadSession();
  if (data.ok) say(`${name}: done${data.result && data.result.outcome ? ` (${data.result.outcome})` : ""}`, true);
  else say(`${name}: ${data.error || "refused"}`, false);
}

function armed(button, action) {
  // Two taps for what moves the robot or changes the model: one tap arms for 3 s.
  button.addEventListener("click", () => {
    if (button.classList.contains("armed")) {
      button.classList.remove("armed");
      button.textContent = button.dataset.label;
      action();
      return;
    }
    button.dataset.label = button.dataset.label || button.textContent;
    button.classList.add("armed");
    button.textContent = button.dataset.confirm;
    setTimeout(() => { button.classList.remove("armed"); button.textContent = button.dataset.label; }, 3000);
  });
}

function rod() {
  const v = $("rod").value.trim();
  return v === "" ? {} : { rod: Number(v) };
}

function setupControls() {
  $("cmd-abort").addEventListener("click", () => command("abort", {}));
  armed($("cmd-feed"), () => command("feed", rod()));
  armed($("cmd-unload"), () => command("unload", rod()));
  armed($("cmd-teach"), () => command("teach", $("label").value ? { label: $("label").value } : {}));
  $("login-open").addEventListener("click", () => { $("login-error").textContent = ""; $("login").showModal(); $("password").focus(); });
  $("login-cancel").addEventListener("click", () => $("login").close());
  $("login-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const { data } = await post("/api/login", { password: $("password").value });
    $("password").value = "";
    if (data.ok) { $("login").close(); await loadSession(); say("logged in as the operator", true); }
    else $("login-error").textContent = data.error || "login failed";
  });
  $("logout").addEventListener("click", async () => { await post("/api/logout", {}); await loadSession(); });
}

async function start() {
  const m = /rig=([^&]+)/.exec(location.hash);
  view.rig = m ? decodeURIComponent(m[1]) : null;
  try { view.layout = await (await fetch("/api/layout")).json(); } catch (e) { view.layout = null; }
  setupControls();
  await loadSession().catch(() => {});
  connect();
  setInterval(() => { tickAges(); tickStale(); }, 250);
}

document.addEventListener("DOMContentLoaded", start);
