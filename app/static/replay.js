/* telecath replay: a recorded session played back on its navigation chart at 0.25x-4x with a timeline.
 * Opened as /replay.html#join=TOKEN&session=ID; the token (from the fragment, never sent in a URL) is the
 * Authorization of the API call. State for tests: window.replay. */
(function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const token = params.get("join");
  const sessionId = params.get("session");
  const canvas = $("chart");
  const ctx = canvas.getContext("2d");
  const R = { loaded: false, frames: [], t: 0, duration: 0, playing: false, speed: 1, index: 0, drawnPath: 0 };
  window.replay = R;
  let chart = null;
  let lastWall = null;

  async function load() {
    const resp = await fetch(`/api/recordings/${encodeURIComponent(sessionId)}`, {
      headers: { Authorization: `Bearer ${token}` },
    });
    if (!resp.ok) { $("replay-title").textContent = `cannot load: ${resp.status} ${await resp.text()}`; return; }
    const doc = await resp.json();
    const t0 = doc.telemetry.length ? doc.telemetry[0].t_ns : 0;
    R.frames = doc.telemetry.map((f) => ({ ...f, t: (f.t_ns - t0) / 1e9 }));
    R.duration = R.frames.length ? R.frames[R.frames.length - 1].t : 0;
    R.events = doc.events.filter((e) => e.kind !== "chart").map((e) => ({ ...e, t: (e.t_ns - t0) / 1e9 }));
    R.metrics = doc.metrics;
    $("replay-title").textContent = `${doc.session.name} (${doc.session.session_id}) · ${R.frames.length} frames`;
    const dl = $("metrics");
    const fmt = (v) => (v === null ? "—" : typeof v === "number" ? String(+v.toFixed(3)) : String(v));
    for (const [k, v] of Object.entries(doc.metrics)) {
      const rows = v !== null && typeof v === "object"
        ? Object.entries(v).map(([b, x]) => [`${k.replace("_s", "").replaceAll("_", " ")} ${b.replaceAll("_", " ")} (s)`, x])
        : [[k.replaceAll("_", " "), v]];
      for (const [label, x] of rows) {
        const dt = document.createElement("dt"); dt.textContent = label;
        const dd = document.createElement("dd"); dd.textContent = fmt(x);
        dl.append(dt, dd);
      }
    }
    const chartEv = doc.events.find((e) => e.kind === "chart");
    if (chartEv) {
      canvas.width = chartEv.detail.width; canvas.height = chartEv.detail.height;
      const img = new Image();
      img.onload = () => { chart = img; R.chartLoaded = true; };
      img.src = "data:image/png;base64," + chartEv.detail.png_b64;
    }
    $("csv").onclick = async (e) => {
      e.preventDefault();
      const r = await fetch(`/api/recordings/${encodeURIComponent(sessionId)}/export.csv`,
        { headers: { Authorization: `Bearer ${token}` } });
      const blob = new Blob([await r.text()], { type: r.ok ? "text/csv" : "text/plain" });
      const a = document.createElement("a");
      a.href = URL.createObjectURL(blob); a.download = `telecath-${sessionId}.csv`; a.click();
    };
    R.loaded = true;
  }

  function seek(t) {
    R.t = Math.max(0, Math.min(R.duration, t));
    let i = 0;
    while (i + 1 < R.frames.length && R.frames[i + 1].t <= R.t) i++;
    R.index = i;
  }

  function draw(wall) {
    if (R.playing && lastWall !== null) {
      seek(R.t + ((wall - lastWall) / 1000) * R.speed);
      if (R.t >= R.duration) { R.playing = false; $("play").textContent = "▶ play"; }
    }
    lastWall = wall;
    ctx.fillStyle = "#05090d";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (chart) { ctx.globalAlpha = 0.8; ctx.drawImage(chart, 0, 0); ctx.globalAlpha = 1; }
    ctx.strokeStyle = "rgba(255, 179, 71, 0.9)";
    ctx.lineWidth = 2;
    ctx.beginPath();
    let n = 0;
    for (let i = 0; i <= R.index && i < R.frames.length; i++) {
      const f = R.frames[i];
      if (f.tip_x === null) continue;
      if (n++ === 0) ctx.moveTo(f.tip_x, f.tip_y); else ctx.lineTo(f.tip_x, f.tip_y);
    }
    ctx.stroke();
    R.drawnPath = n;
    const f = R.frames[R.index];
    if (f) {
      if (f.tip_x !== null) {
        ctx.fillStyle = "#ff5c5c";
        ctx.beginPath(); ctx.arc(f.tip_x, f.tip_y, 5, 0, 2 * Math.PI); ctx.fill();
      }
      $("r-tip").textContent = f.tip_x === null ? "lost" : `${f.tip_x.toFixed(1)}, ${f.tip_y.toFixed(1)} px`;
      $("r-depth").textContent = f.depth_mm === null ? "—" : `${f.depth_mm.toFixed(1)} mm`;
      $("r-force").textContent = f.force_n === null ? "—" : `${f.force_n.toFixed(2)} N`;
      $("r-delay").textContent = f.delay_ms === null ? "—" : `${f.delay_ms.toFixed(1)} ms`;
      R.tip = f.tip_x === null ? null : [f.tip_x, f.tip_y];
    }
    $("replay-clock").textContent = `${R.t.toFixed(1)} / ${R.duration.toFixed(1)} s`;
    if (R.duration > 0 && document.activeElement !== $("scrub")) $("scrub").value = String(Math.round((R.t / R.duration) * 1000));
    const ol = $("events");
    const shown = (R.events || []).filter((e) => e.t <= R.t);
    if (ol.children.length !== shown.length) {
      ol.replaceChildren(...shown.slice(-30).reverse().map((e) => {
        const li = document.createElement("li");
        li.textContent = `${e.t.toFixed(1)} s ${e.kind}: ${typeof e.detail === "string" ? e.detail : JSON.stringify(e.detail)}`;
        if (e.kind.includes("stop")) li.className = "error";
        return li;
      }));
    }
    requestAnimationFrame(draw);
  }

  $("play").onclick = () => {
    if (R.t >= R.duration) seek(0);
    R.playing = !R.playing;
    $("play").textContent = R.playing ? "❚❚ pause" : "▶ play";
  };
  $("scrub").oninput = (e) => seek((Number(e.target.value) / 1000) * R.duration);
  $("speed").onchange = (e) => { R.speed = Number(e.target.value); };
  R.play = (speed) => { R.speed = speed; seek(0); R.playing = true; };

  // "open in 3D": the operation site starts a 3D replay (POST .../replay3d) and answers its URL on this origin
  // (/3d/replay/<id>/?ticket=..., a one-time ticket that becomes a cookie for that path). The window is opened on the click itself (a popup opened after an await is blocked) and pointed
  // at the URL once known. State for tests: replay.scene3d = {url} or {error}.
  async function open3d() {
    const status = $("open-3d-status");
    status.textContent = "starting…";
    status.style.color = "";
    const win = window.open("about:blank", "_blank");
    try {
      const resp = await fetch(`/api/recordings/${encodeURIComponent(sessionId)}/replay3d`, {
        method: "POST", headers: { Authorization: `Bearer ${token}` },
      });
      const body = await resp.json().catch(() => ({}));
      if (!resp.ok) throw new Error(`${resp.status}: ${body.detail || resp.statusText}`);
      R.scene3d = { url: body.url };
      if (win) win.location.href = body.url;
      status.textContent = win ? "opened in a new window" : "";
      if (!win) {  // popups blocked: offer the link instead
        const a = document.createElement("a");
        a.href = body.url; a.target = "_blank"; a.textContent = body.url;
        status.replaceChildren("open ", a);
      }
    } catch (err) {
      if (win) win.close();
      R.scene3d = { error: String(err.message || err) };
      status.textContent = `cannot open in 3D: ${R.scene3d.error}`;
      status.style.color = "var(--bad)";
    }
  }
  $("open-3d").onclick = open3d;

  if (!token || !sessionId) $("replay-title").textContent = "open this page from the session's replay link";
  else load();
  requestAnimationFrame(draw);
})();
