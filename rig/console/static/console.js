// rig console: the page's script. Plain canvas charts; data from the server's event stream.
// Everything is fetched from the server that served this page, with the page's own token.
"use strict";
(function () {
  const TOKEN = new URLSearchParams(location.search).get("token") || "";
  const COLORS = ["#1f5fbf", "#d9480f", "#2b8a3e", "#862e9c", "#c92a2a", "#5c940d"];
  const CELL = { heard: "#3a9a4f", late: "#e59a1d", lost: "#c8322a", "-": "#d9dde3" };
  const NODE_COLORS = ["#4c6ef5", "#12b886", "#fab005", "#e64980", "#7950f2", "#15aabf", "#fd7e14", "#82c91e"];
  // what the tests read: events by kind, and per chart the batches that brought it new points
  const stats = { events: { init: 0, batch: 0, status: 0 }, panels: {}, errors: 0, lastBatch: 0 };
  window.rigConsole = { stats: stats };

  const $ = (id) => document.getElementById(id);
  const el = (tag, attrs, text) => {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  };
  const fmt = (v, d) => (v === null || v === undefined) ? "-" : (typeof v === "number" ? v.toFixed(d === undefined ? 1 : d) : String(v));

  let meta = null;          // the init event
  let series = {};          // key -> {t: [], v: []}
  let intervals = [];       // fault intervals (wall clock)
  let cycles = [];          // membership rows, oldest first
  let tNow = 0;             // server time of the last batch
  let charts = [];          // {panel, canvas, keys}
  let drawPending = false;

  // ------------------------------------------------------------------ requests
  function post(path, body) {
    return fetch(path + "?token=" + encodeURIComponent(TOKEN), {
      method: "POST", headers: { "Content-Type": "application/json", "X-Rig-Token": TOKEN },
      body: JSON.stringify(body || {}),
    }).then((r) => r.json().catch(() => ({ ok: false, error: "error: HTTP " + r.status })));
  }

  function show(id, res) {
    const box = $(id);
    if (res.error) { box.className = "msg error"; box.textContent = res.error; return; }
    box.className = "msg " + (res.ok === false ? "error" : "ok");
    box.textContent = (res.lines || []).join("\n");
  }

  // ------------------------------------------------------------------ charts
  function buildCharts() {
    const box = $("charts");
    box.textContent = "";
    charts = [];
    for (const p of meta.panels) {
      const div = el("div", { class: "chart", "data-panel": p.title });
      div.appendChild(el("h3", {}, p.title + " — " + p.label));
      const canvas = el("canvas", { width: 480, height: 150 });
      div.appendChild(canvas);
      const leg = el("div", { class: "legend" });
      p.series.forEach((s, i) => {
        const sp = el("span", {}, "▬ " + s.key + " (" + s.name + ")");
        sp.style.color = COLORS[i % COLORS.length];
        leg.appendChild(sp);
      });
      div.appendChild(leg);
      box.appendChild(div);
      charts.push({ panel: p, canvas: canvas, keys: p.series.map((s) => s.key) });
      stats.panels[p.title] = stats.panels[p.title] || 0;
    }
  }

  function addPoints(key, pts) {
    const s = series[key] || (series[key] = { t: [], v: [] });
    for (const [t, v] of pts) { s.t.push(t); s.v.push(v); }
    const keepFrom = (pts.length ? pts[pts.length - 1][0] : tNow) - meta.history_s - 1;
    let k = 0;
    while (k < s.t.length && s.t[k] < keepFrom) k++;
    if (k) { s.t.splice(0, k); s.v.splice(0, k); }
  }

  function drawChart(c) {
    const cv = c.canvas, ctx = cv.getContext("2d");
    const W = cv.width, H = cv.height, L = 44, R = 6, T = 6, B = 16;
    ctx.clearRect(0, 0, W, H);
    const t1 = tNow, t0 = t1 - meta.history_s;
    let lo = Infinity, hi = -Infinity;
    for (const k of c.keys) {
      const s = series[k]; if (!s) continue;
      for (let i = 0; i < s.v.length; i++) if (s.t[i] >= t0) { lo = Math.min(lo, s.v[i]); hi = Math.max(hi, s.v[i]); }
    }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
    const pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
    const x = (t) => L + (t - t0) / (t1 - t0) * (W - L - R);
    const y = (v) => T + (hi - v) / (hi - lo) * (H - T - B);
    // fault intervals, shaded as rig plot shades them
    ctx.font = "10px sans-serif";
    for (const iv of intervals) {
      const a = Math.max(x(iv.t0), L), b = Math.min(x(iv.t1), W - R);
      if (b <= L || a >= W - R) continue;
      ctx.fillStyle = iv.intermittent ? "rgba(230,120,20,0.12)" : "rgba(200,50,40,0.13)";
      ctx.fillRect(a, T, Math.max(1, b - a), H - T - B);
      ctx.fillStyle = "#a61e14";
      ctx.fillText(iv.label, a + 3, T + 10);
    }
    // axes
    ctx.strokeStyle = "#c4c9d1"; ctx.fillStyle = "#5a6372"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
    for (let i = 0; i <= 4; i++) {
      const v = lo + (hi - lo) * i / 4, yy = y(v);
      ctx.fillText(v.toPrecision(3), 2, yy + 3);
      ctx.strokeStyle = "#eef0f3"; ctx.beginPath(); ctx.moveTo(L + 1, yy); ctx.lineTo(W - R, yy); ctx.stroke();
    }
    for (let s = 0; s <= meta.history_s; s += 5) ctx.fillText("-" + (meta.history_s - s) + " s", x(t0 + s) - 10, H - 3);
    // the series
    c.keys.forEach((k, i) => {
      const s = series[k]; if (!s || !s.t.length) return;
      ctx.strokeStyle = COLORS[i % COLORS.length]; ctx.lineWidth = i === 0 ? 1.6 : 1.2;
      ctx.beginPath();
      let started = false;
      for (let j = 0; j < s.t.length; j++) {
        if (s.t[j] < t0) continue;
        const xx = x(s.t[j]), yy = y(s.v[j]);
        if (!started) { ctx.moveTo(xx, yy); started = true; } else ctx.lineTo(xx, yy);
      }
      ctx.stroke();
    });
  }

  // ------------------------------------------------------------------ schedule
  function nodeColor(name) {
    const nodes = (meta.schedule && meta.schedule.nodes) || [];
    const i = nodes.indexOf(name);
    return NODE_COLORS[(i < 0 ? 7 : i) % NODE_COLORS.length];
  }

  function drawCycle() {
    const sch = meta.schedule, cv = $("cycle"), ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, cv.width, cv.height);
    if (!sch) { ctx.fillText("no time-triggered schedule", 4, 14); return; }
    const W = cv.width, x = (us) => 4 + us / sch.cycle_us * (W - 8);
    ctx.font = "10px sans-serif";
    for (const w of sch.windows) {
      const a = x(w.offset_us), b = x(w.offset_us + w.width_us);
      ctx.fillStyle = w.kind === "exclusive" ? nodeColor(w.owner) : (w.kind === "reference" ? "#404652" : "#adb5bd");
      ctx.fillRect(a, 6, Math.max(2, b - a - 1), 26);
      if (w.kind === "exclusive") { ctx.fillStyle = "rgba(0,0,0,0.25)"; ctx.fillRect(a, 28, Math.max(1, x(w.offset_us + w.tx_enable_us) - a), 4); }
      ctx.fillStyle = "#1d2430";
      ctx.save(); ctx.translate(a + 2, 44); ctx.fillText(w.kind === "exclusive" ? w.owner : w.name, 0, 0); ctx.restore();
    }
    ctx.fillStyle = "#5a6372";
    ctx.fillText("0", 2, 60); ctx.fillText((sch.cycle_us / 1000).toFixed(1) + " ms", W - 40, 60);
  }

  function drawMatrix() {
    const sch = meta.schedule, cv = $("matrix"), ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, cv.width, cv.height);
    if (!sch) return;
    const nodes = sch.nodes, L = 70, n = 100, W = cv.width - L - 4;
    const cw = W / n, ch = Math.min(18, (cv.height - 14) / Math.max(1, nodes.length));
    ctx.font = "11px sans-serif";
    nodes.forEach((name, r) => { ctx.fillStyle = "#1d2430"; ctx.fillText(name, 2, 10 + r * ch + ch / 2); });
    const rows = cycles.slice(-n);
    rows.forEach((row, c) => {
      nodes.forEach((name, r) => {
        ctx.fillStyle = row.gap ? "#404652" : (CELL[row.cells[name]] || CELL["-"]);
        ctx.fillRect(L + c * cw, 4 + r * ch, Math.max(1, cw - 1), ch - 2);
      });
    });
    ctx.fillStyle = "#5a6372";
    ctx.fillText("last " + rows.length + " cycles →", L, cv.height - 2);
  }

  // ------------------------------------------------------------------ drawing
  function requestDraw() {
    if (drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => {
      drawPending = false;
      for (const c of charts) drawChart(c);
      drawMatrix();
    });
  }

  // ------------------------------------------------------------------ events
  function onInit(m) {
    meta = m;
    stats.events.init++;
    $("rig-name").textContent = '"' + m.rig + '"';
    series = {}; cycles = m.cycles || [];
    buildCharts();
    let tmax = 0;
    for (const [k, pts] of Object.entries(m.history || {})) {
      addPoints(k, pts);
      if (pts.length) tmax = Math.max(tmax, pts[pts.length - 1][0]);
    }
    tNow = tmax || Date.now() / 1000;
    buildFaultForm(m.catalogue);
    buildCommands(m.commands);
    drawCycle();
    requestDraw();
  }

  function onBatch(b) {
    if (!meta) return;
    stats.events.batch++;
    stats.lastBatch = Date.now();
    tNow = b.t;
    for (const [k, pts] of Object.entries(b.series)) addPoints(k, pts);
    for (const c of charts) if (c.keys.some((k) => b.series[k] && b.series[k].length)) stats.panels[c.panel.title]++;
    intervals = b.intervals || [];
    if (b.cycles && b.cycles.length) { cycles = cycles.concat(b.cycles).slice(-100); }
    const ro = $("readouts"); ro.textContent = "";
    for (const k of meta.readouts) {
      if (b.readouts[k] === undefined) continue;
      ro.appendChild(el("span", {}, k + ": " + fmt(b.readouts[k], 3)));
    }
    $("fault-mask").textContent = meta.fault_status && b.fault_mask !== null && b.fault_mask !== undefined ?
      meta.fault_status.message + " " + meta.fault_status.mask + " 0x" + (b.fault_mask >>> 0).toString(16).toUpperCase().padStart(8, "0") +
      " (bits " + bits(b.fault_mask).join(", ") + ")" : "";
    requestDraw();
  }

  function bits(mask) {
    const out = [];
    for (let i = 0; i < 32; i++) if ((mask >>> i) & 1) out.push(i);
    return out.length ? out : ["none"];
  }

  function onStatus(s) {
    stats.events.status++;
    $("conn").textContent = s.up ? "up" : "not up";
    $("conn").className = "pill " + (s.up ? "ok" : "bad");
    $("phase").textContent = fmt(s.phase);
    $("master").textContent = fmt(s.time_master);
    $("law").textContent = fmt(s.law);
    $("mode").textContent = fmt(s.mode);
    const tb = $("node-table").tBodies[0]; tb.textContent = "";
    for (const [name, n] of Object.entries(s.nodes || {})) {
      const tr = el("tr", { class: n.state || "", "data-node": name });
      const cells = [name, n.state, n.pid, n.restarts, n.lost_slots, fmt(n.tet_p99_us, 0), n.overruns,
        fmt(n.ref_jitter_p99_us, 0), n.reason || n.last_exit || "-"];
      cells.forEach((v, i) => tr.appendChild(el("td", i === 1 ? { class: "state" } : {}, v === null || v === undefined ? "-" : v)));
      tb.appendChild(tr);
    }
    const master = s.time_master && s.nodes ? s.nodes[s.time_master] : null;
    const f = $("sched-figures"); f.textContent = "";
    const add = (k, v) => { const sp = el("span", {}); sp.appendChild(document.createTextNode(k + " ")); sp.appendChild(el("b", {}, v)); f.appendChild(sp); };
    add("time master", fmt(s.time_master));
    add("cycle count", master ? fmt(master.cycle_count, 0) : "-");
    add("REF jitter p99", master ? fmt(master.ref_jitter_p99_us, 0) + " us" : "-");
    for (const [bus, load] of Object.entries(s.bus_load_pct || {})) add("bus load " + bus, fmt(load, 1) + " %");
    add("membership", s.membership_full ? "full" : "not full");
    const ft = $("fault-table").tBodies[0]; ft.textContent = "";
    for (const r of s.faults || []) {
      const tr = el("tr", { "data-fault": r.fault + " " + r.target, "data-confirmed": r.confirmed ? "yes" : "no" });
      const params = ["value", "value2"].filter((k) => r[k] !== null && r[k] !== undefined).map((k) => k + "=" + r[k]);
      if (r.on_ms) params.push("intermittent " + r.on_ms + "/" + r.off_ms + " ms");
      [r.fault, r.target, r.owner, r.active ? "active" : "off", params.join(", ") || "-"].forEach((v) => tr.appendChild(el("td", {}, v)));
      tr.appendChild(el("td", { class: r.confirmed ? "yes" : "no" }, (r.confirmed ? "confirmed: " : "not confirmed: ") + r.confirmation));
      ft.appendChild(tr);
    }
    $("c-rec-state").textContent = s.recording ? "recording to " + s.recording : "not recording";
    const ul = $("recordings"); ul.textContent = "";
    for (const r of s.recordings || []) {
      const li = el("li", {});
      const a = el("a", { href: "/recordings/" + encodeURIComponent(r.name) + "?token=" + encodeURIComponent(TOKEN), download: r.name }, r.name);
      li.appendChild(a);
      li.appendChild(document.createTextNode(" (" + (r.bytes / 1024).toFixed(0) + " KiB" + (r.active ? ", recording" : "") + ")"));
      ul.appendChild(li);
    }
  }

  // ------------------------------------------------------------------ the fault form
  function buildFaultForm(cat) {
    const fs = $("f-fault"); fs.textContent = "";
    const names = [...new Set(cat.faults.map((f) => f.name))];
    for (const n of names) fs.appendChild(el("option", { value: n }, n));
    fs.onchange = () => fillTargets(cat);
    fillTargets(cat);
    $("f-target").onchange = () => hint(cat);
  }

  function fillTargets(cat) {
    const name = $("f-fault").value, ts = $("f-target"), keep = ts.value;
    ts.textContent = "";
    const targets = [];
    for (const f of cat.faults) if (f.name === name) for (const t of f.targets) if (!targets.includes(t)) targets.push(t);
    for (const t of targets) ts.appendChild(el("option", { value: t }, t));
    if (targets.includes(keep)) ts.value = keep;
    hint(cat);
  }

  function hint(cat) {
    const name = $("f-fault").value, target = $("f-target").value;
    const f = cat.faults.find((x) => x.name === name && x.targets.includes(target));
    if (!f) { $("f-hint").textContent = ""; return; }
    const ps = f.params.map((p) => {
      const r = p.ranges[target] || {};
      return p.name + ": " + p.doc + (r.lo !== null && r.lo !== undefined ? " (" + r.lo + " .. " + r.hi + " " + (r.unit || "") + ")" : "");
    });
    $("f-hint").textContent = f.doc + (ps.length ? " — " + ps.join("; ") : "");
  }

  function faultBody() {
    const body = { fault: $("f-fault").value, target: $("f-target").value };
    for (const k of ["value", "value2", "at", "for", "intermittent"]) {
      const v = $("f-" + k).value.trim();
      if (v) body[k] = v;
    }
    return body;
  }

  // ------------------------------------------------------------------ commands
  function buildCommands(c) {
    const box = $("c-sp-fields"); box.textContent = "";
    if (!c) { $("commands").appendChild(el("p", {}, "this rig's profile has no operator commands")); return; }
    for (const k of c.setpoints) {
      const lab = el("label", {}, k + " ");
      lab.appendChild(el("input", { id: "c-sp-" + k, size: 6, value: "0" }));
      lab.appendChild(document.createTextNode(" % "));
      box.appendChild(lab);
    }
    const law = $("c-law"); law.textContent = "";
    for (const l of c.laws) law.appendChild(el("option", { value: l }, l));
    const act = $("c-fhat-act"); act.textContent = "";
    for (const a of c.actuators) act.appendChild(el("option", { value: a }, a));
    $("c-sp-send").onclick = () => {
      const body = { kind: "setpoint" };
      for (const k of c.setpoints) { const v = $("c-sp-" + k).value.trim(); if (v) body[k] = v; }
      post("/api/cmd", body).then((r) => show("cmd-msg", r));
    };
  }

  function wire() {
    $("f-inject").onclick = () => post("/api/fault/inject", faultBody()).then((r) => show("fault-msg", r));
    $("f-clear").onclick = () => post("/api/fault/clear", { fault: $("f-fault").value, target: $("f-target").value }).then((r) => show("fault-msg", r));
    $("f-clear-all").onclick = () => post("/api/fault/clear", { all: true }).then((r) => show("fault-msg", r));
    $("c-law-send").onclick = () => post("/api/cmd", { kind: "law", law: $("c-law").value }).then((r) => show("cmd-msg", r));
    $("c-fhat-send").onclick = () => post("/api/cmd", { kind: "fhat", act: $("c-fhat-act").value, value: $("c-fhat-value").value }).then((r) => show("cmd-msg", r));
    $("c-fhat-observer").onclick = () => post("/api/cmd", { kind: "fhat", observer: true }).then((r) => show("cmd-msg", r));
    $("c-rec-start").onclick = () => post("/api/record/start", {}).then((r) => show("cmd-msg", r));
    $("c-rec-stop").onclick = () => post("/api/record/stop", {}).then((r) => show("cmd-msg", r));
  }

  function connect() {
    const es = new EventSource("/events?token=" + encodeURIComponent(TOKEN));
    const parse = (fn) => (ev) => { try { fn(JSON.parse(ev.data)); } catch (e) { stats.errors++; console.error(e); } };
    es.addEventListener("init", parse(onInit));
    es.addEventListener("batch", parse(onBatch));
    es.addEventListener("status", parse(onStatus));
    es.onerror = () => { $("conn").textContent = "reconnecting"; $("conn").className = "pill bad"; };
  }

  // events per second, over the last second
  let lastCount = 0;
  setInterval(() => { $("rate").textContent = String(stats.events.batch - lastCount); lastCount = stats.events.batch; }, 1000);

  wire();
  connect();
})();
