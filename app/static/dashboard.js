// telecath instructor dashboard: polls /api/delays, redraws the uPlot charts on the next animation frame.
// Data layout: app/net/delay_stats.py (DelayTracker.snapshot and .series); docs/delay.md explains each delay.
"use strict";
(function () {
  // Instructors open /dashboard#join=<instructor invitation> (or #key=<instructor key>); the secret stays in
  // the fragment (never sent in a URL) and goes to the API as a bearer token.
  const FRAG = new URLSearchParams(location.hash.replace(/^#/, ""));
  const SECRET = FRAG.get("join") || FRAG.get("key") || "";
  const AUTH = SECRET ? { Authorization: `Bearer ${SECRET}` } : {};
  document.addEventListener("DOMContentLoaded", () => {
    const a = document.getElementById("csv");
    if (!a) return;
    a.addEventListener("click", async (e) => {
      e.preventDefault();
      const r = await fetch("/api/delays.csv", { headers: AUTH });
      const url = URL.createObjectURL(new Blob([await r.text()], { type: r.ok ? "text/csv" : "text/plain" }));
      const link = document.createElement("a");
      link.href = url; link.download = "telecath-delays.csv"; link.click();
    });
  });
  const POLL_MS = 250;
  const STAGES = ["track", "reconstruct", "encode", "send", "net_so", "relay", "net_ob", "draw"];
  const LABELS = {
    track: "capture → tracked", reconstruct: "tracked → 3D", encode: "capture → JPEG", send: "→ socket",
    net_so: "net surgery → operation", relay: "relay", net_ob: "net operation → browser", draw: "received → drawn",
    feedback: "feedback (capture → drawn)", command: "command (press → applied)", loop: "loop (press → seen)",
  };
  const COLORS = ["#5cc8ff", "#ffb347", "#c792ea", "#5cdb8b", "#ff5c5c", "#f6e05e", "#4fd1c5", "#f687b3", "#a0aec0"];
  const state = { data: null, dirty: false, polls: 0, draws: 0, trainee: "", jitter: [[], [], [], [], []], t0: null };
  const $ = (id) => document.getElementById(id);
  window.__dashboard = state;

  function width(el) { return Math.max(300, el.clientWidth || 480); }
  const axes = (unit) => [
    { stroke: "#8aa0b2", grid: { stroke: "#24323f" } },
    { stroke: "#8aa0b2", grid: { stroke: "#24323f" }, label: unit, size: 55 },
  ];
  function makePlot(id, names, unit, extra) {
    const el = $(id);
    const series = [{ label: "t (s)" }].concat(names.map((n, i) => Object.assign(
      { label: LABELS[n] || n, stroke: COLORS[i % COLORS.length], width: 1.5, points: { show: false }, spanGaps: true },
      (extra && extra[n]) || {})));
    const opts = { width: width(el), height: 220, series, axes: axes(unit), scales: { x: { time: false } },
      legend: { live: true } };
    if (extra && extra.__axes) { opts.axes = extra.__axes; opts.scales = Object.assign(opts.scales, extra.__scales); }
    const empty = [[]].concat(names.map(() => []));
    return new uPlot(opts, empty, el);
  }
  const plots = {
    stages: makePlot("plot-stages", STAGES, "ms"),
    e2e: makePlot("plot-e2e", ["feedback", "command", "loop"], "ms"),
    jitter: makePlot("plot-jitter", ["fb_coordinates", "fb_images", "net_coordinates", "net_images"], "ms"),
    rates: makePlot("plot-rates", ["B/s coordinates", "B/s images", "fps coordinates", "fps images"], "B/s", {
      "fps coordinates": { scale: "fps", dash: [4, 3] }, "fps images": { scale: "fps", dash: [4, 3] },
      __axes: [axes("")[0], { stroke: "#8aa0b2", grid: { stroke: "#24323f" }, label: "bytes/s", size: 70 },
        { side: 1, scale: "fps", stroke: "#8aa0b2", grid: { show: false }, label: "frames/s" }],
      __scales: { fps: { auto: true } },
    }),
  };
  state.plots = plots;

  // Join two tables with different x (feedback per frame, command/loop per command) into one aligned table.
  function join(xa, ya, xb, yb) {
    const x = [], outA = ya.map(() => []), outB = yb.map(() => []);
    let i = 0, j = 0;
    while (i < xa.length || j < xb.length) {
      const takeA = j >= xb.length || (i < xa.length && xa[i] <= xb[j]);
      x.push(takeA ? xa[i] : xb[j]);
      ya.forEach((s, k) => outA[k].push(takeA ? s[i] : null));
      yb.forEach((s, k) => outB[k].push(takeA ? null : s[j]));
      if (takeA) i++; else j++;
    }
    return [x].concat(outA, outB);
  }

  function fmt(v) { return v === null || v === undefined ? "—" : v.toFixed(v < 10 ? 2 : 1); }

  function render() {
    const d = state.data;
    if (!d) return;
    const name = state.trainee;
    const s = name && d.series[name];
    if (s) {
      const f = s.frames, c = s.commands;
      plots.stages.setData([f.t].concat(STAGES.map((k) => f[k])));
      plots.e2e.setData(join(f.t, [f.feedback], c.t, [c.command, c.loop]));
      const rc = s.rates.coordinates, ri = s.rates.images;
      plots.rates.setData([rc.t, rc.bytes_s, ri.bytes_s, rc.frames_s, ri.frames_s]);
    }
    plots.jitter.setData(state.jitter);
    state.draws++;
  }

  function frame() {
    if (state.dirty) { state.dirty = false; render(); }
    requestAnimationFrame(frame);
  }

  function summary(d) {
    const tr = d.trainees[state.trainee];
    const metrics = tr ? tr.metrics : d.site.metrics;
    const body = $("summary").tBodies[0];
    body.textContent = "";
    for (const m of d.metrics) {
      const v = metrics[m];
      if (!v) continue;
      const row = body.insertRow();
      row.insertCell().textContent = LABELS[m] || m;
      for (const k of ["median", "p99", "max", "count"]) row.insertCell().textContent = k === "count" ? v[k] : fmt(v[k]);
      if (!v.count) row.className = "muted";
    }
    $("tname").textContent = state.trainee || "—";
    const where = $("where");
    where.textContent = "";
    const parts0 = STAGES.map((k, i) => [k, metrics[k] && metrics[k].median, COLORS[i % COLORS.length]])
      .filter(([, v]) => v !== null && v !== undefined && v > 0);
    const total = parts0.reduce((a, [, v]) => a + v, 0);
    for (const [k, v, c] of parts0) {
      const seg = document.createElement("div");
      seg.style.flex = `${v} 0 0`;
      seg.style.background = c;
      seg.title = `${LABELS[k] || k}: ${fmt(v)} ms`;
      seg.textContent = v / total > 0.08 ? `${k} ${fmt(v)}` : "";
      seg.dataset.stage = k;
      where.appendChild(seg);
    }
    $("window").textContent = d.window_s;
    const lost = d.site.frames_lost || {};
    const rates = tr ? tr.rates : d.site.rates;
    const parts = Object.entries(rates).map(([m, r]) =>
      `${m}: ${r.frames_s} fps, ${(r.bytes_s / 1000).toFixed(1)} kB/s, ${r.bytes_per_frame ?? "—"} B/frame`);
    parts.push(`frames lost at the operation site: ${JSON.stringify(lost)}`);
    if (tr) parts.push(`clock offset error ±${tr.offset_error_ms} ms (browser), ±${d.site.offset_error_ms} ms (sites)`);
    $("counts").textContent = parts.join(" · ");
  }

  function updateTrainees(d) {
    const sel = $("trainee"), names = Object.keys(d.trainees);
    if (!state.trainee && names.length) state.trainee = names[0];
    const have = Array.from(sel.options).map((o) => o.value);
    if (names.join() !== have.join()) {
      sel.textContent = "";
      for (const n of names) sel.add(new Option(n, n, false, n === state.trainee));
    }
  }

  function updateJitter(d) {
    if (state.t0 === null) state.t0 = d.t_s;
    const tr = d.trainees[state.trainee] || { jitter_ms: {} };
    const j = state.jitter;
    j[0].push(d.t_s);
    j[1].push(tr.jitter_ms.coordinates ?? null);
    j[2].push(tr.jitter_ms.images ?? null);
    j[3].push(d.site.jitter_ms.coordinates ?? null);
    j[4].push(d.site.jitter_ms.images ?? null);
    while (j[0].length && j[0][0] < d.t_s - d.window_s) j.forEach((a) => a.shift());
  }

  function showLink(d) {
    const info = $("linkinfo");
    if (!d.link) { info.textContent = "no impairment link"; return; }
    const st = d.link.settings;
    info.textContent = `${st.name}: down ${st.down.delay_ms} ms ±${st.down.jitter_ms}, ` +
      `${st.down.bandwidth_kbit_s ?? "∞"} kbit/s, ${st.down.loss_pct}% loss`;
    $("linkstats").textContent = `down ${d.link.down.bytes_out} B, ${d.link.down.stalls} stalls · ` +
      `up ${d.link.up.bytes_out} B, ${d.link.up.stalls} stalls · connections ${d.link.connections}`;
    const sel = $("preset");
    if (document.activeElement !== sel && sel.value !== st.name && [...sel.options].some((o) => o.value === st.name)) sel.value = st.name;
  }

  function showMode(mode) {
    for (const b of document.querySelectorAll("button.mode")) b.classList.toggle("on", b.dataset.mode === mode);
  }

  // Hold vs disarm (docs/security.md): a hold is amber and names the stall, not a red DISARMED.
  function showControl(c) {
    const el = $("control");
    if (!c) return;
    const per = `${c.holds_last_minute} hold${c.holds_last_minute === 1 ? "" : "s"}/min`;
    if (c.holding) { el.textContent = `holding: link stalled ${Math.round(c.hold_ms)} ms · ${per}`; el.className = "hold"; }
    else if (c.armed === false) { el.textContent = `disarmed · ${per} · ${c.disarms} disarms`; el.className = "bad"; }
    else { el.textContent = `armed · ${per} · ${c.disarms} disarms`; el.className = "muted"; }
    el.title = c.last || "the surgery site's hold / disarm state";
  }

  async function poll() {
    try {
      const r = await fetch("/api/delays", { cache: "no-store", headers: AUTH });
      const d = await r.json();
      state.data = d;
      state.polls++;
      updateTrainees(d);
      updateJitter(d);
      summary(d);
      showLink(d);
      showMode(d.mode);
      showControl(d.control);
      state.dirty = true;
    } catch (e) {
      $("error").textContent = `dashboard: ${e}`;
    } finally {
      setTimeout(poll, POLL_MS);
    }
  }

  async function post(url, body) {
    const r = await fetch(url, { method: "POST", headers: { "Content-Type": "application/json", ...AUTH }, body: JSON.stringify(body) });
    const d = await r.json();
    $("error").textContent = r.ok ? "" : d.error;
    return d;
  }

  async function init() {
    const r = await fetch("/api/link", { headers: AUTH });
    const link = await r.json();
    const sel = $("preset");
    for (const name of Object.keys(link.presets)) sel.add(new Option(name, name));
    if (!link.available) { sel.disabled = true; $("apply").disabled = true; }
    else if (link.settings) sel.value = link.settings.name;
    sel.addEventListener("change", () => post("/api/link", { preset: sel.value }));
    $("apply").addEventListener("click", () => {
      const dir = {};
      for (const k of ["delay_ms", "jitter_ms", "bandwidth_kbit_s", "loss_pct"]) {
        const v = $(k).value;
        if (v !== "") dir[k] = Number(v);
      }
      post("/api/link", { [$("dir").value]: dir });
    });
    for (const b of document.querySelectorAll("button.mode")) {
      b.addEventListener("click", async () => { const d = await post("/api/feedback_mode", { mode: b.dataset.mode }); if (d.mode) showMode(d.mode); });
    }
    $("trainee").addEventListener("change", (e) => { state.trainee = e.target.value; state.jitter = [[], [], [], [], []]; state.dirty = true; });
    window.addEventListener("resize", () => {
      for (const [k, p] of Object.entries(plots)) p.setSize({ width: width($("plot-" + k)), height: 220 });
    });
    state.jitter = [[], [], [], [], []];
    requestAnimationFrame(frame);
    poll();
  }
  init();
})();
