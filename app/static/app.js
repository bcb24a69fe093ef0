/* telecath operation-site page: navigation chart, live tip and path, link state, delay readout, master handle.
 * Connects to /ws of the page's own origin. Page state for tests and tools: window.telecath. */
(function () {
  "use strict";
  const P = window.TelecathProtocol;
  const A = window.TelecathAges;
  const COMMAND_PERIOD_MS = 33; // ~30 Hz while a control is held
  // The sender's clock ticks three times a period; a command is due once the last one is a period old (less a
  // little slack for the tick's own jitter), so a late tick is caught up by the next one, not a period later.
  const SENDER_TICK_MS = COMMAND_PERIOD_MS / 3;
  const DUE_SLACK_MS = 3;
  // After a release, zero commands keep coming at the full rate for a second: the stop is repeated if one is
  // lost, and the surgery site's watchdog (which acts while the catheter still moves, i.e. while it decelerates)
  // keeps hearing from us. Idle after that: the watchdog does not act on a catheter at rest.
  const HEARTBEAT_MS = COMMAND_PERIOD_MS;
  const HEARTBEAT_FOR_MS = 1000;
  const DELAY_WINDOW_NS = 1e9;
  const MAX_PATH = 20000;
  const KEYS = { ArrowUp: [1, 0], ArrowDown: [-1, 0], ArrowLeft: [0, -1], ArrowRight: [0, 1] };

  const state = {
    link: "connecting", linkDetail: "", socket: "closed", hello: null, chartLoaded: false,
    tip: null, path: [], delayMs: null, delayP99Ms: null, framesReceived: 0, framesDrawn: 0, lastFrameId: null,
    lastFrame: null, offsetNs: null, offsetErrorNs: null, command: { insert_mm_s: 0, rotate_deg_s: 0 },
    commandsSent: 0, stopsSent: 0, errors: [], events: [], gamepad: null, fps: 0, releases: 0,
    // the sender's clock: intervals (ms) between consecutive commands while a control is held, newest last
    sender: { timer: "none", intervals: [], intervalMs: null, intervalP99Ms: null, intervalMaxMs: null, text: "idle" },
    controlText: "",
    delayLog: [], // every frame's age at display in ms (capture -> drawn, replaced frames included), capped
  };
  window.telecath = state;
  // The delay readout is the age at display of EVERY frame (app/static/ages.js): capture -> the draw that first
  // showed it or a newer frame, so frames replaced newest-wins or received between two draws count as the
  // trainee saw them. delayLog: those ages (ms, capture order, capped); ageLog: [frame id, age ms, drawn 0/1].
  state.ageLog = [];

  const $ = (id) => document.getElementById(id);
  const canvas = $("chart");
  const ctx = canvas.getContext("2d");
  let chartLayer = null; // offscreen canvas with the tinted edges
  let dirty = true; // redraw only when something new arrived (saves the CPU the sites may need)
  let ws = null;
  let retryMs = 200;
  let seq = 0;
  let pingId = 0;
  const pings = new Map();
  const clock = A.clockFilter(16); // operation clock minus browser clock (ages.js)
  const delays = []; // {t, d} browser-clock draw time and age at display, ns (the readout's window)
  let shownUpto = null; // [id, capture ns on the operation clock] of the newest frame shown
  const drawnQueue = [];
  const frameTimes = [];
  const held = new Set();

  const nowNs = () => (performance.timeOrigin + performance.now()) * 1e6;
  // An invitation (docs/sessions.md) rides in the URL fragment, which browsers never send to a server:
  // /#join=TOKEN. When present it is the first message on every (re)connection.
  const joinToken = new URLSearchParams(location.hash.replace(/^#/, "")).get("join");
  state.joined = false; // true only once the site's welcome arrived
  // A refused invitation (the site answers with error "unauthorized" and closes 1008) is final: the page says
  // so and stops reconnecting; so does a page opened without one (it never connects).
  const INVALID_INVITATION = "this invitation is not valid: ask the instructor for a new link";
  const NO_INVITATION = "this page needs an invitation link (it ends in #join=…): ask the instructor for one; " +
    "instructors get theirs from `telecath demo` or `telecath sessions create`";
  state.refused = null; // the message shown when the site refused this page (no retry after it)
  state.connectAttempts = 0;
  state.retryScheduled = false;
  let joinRefused = null; // the "unauthorized" error that came before the close

  function refuse(text, detail) {
    state.refused = text;
    setLink("refused", detail || text);
    const el = $("notice");
    if (el) { el.textContent = text; el.hidden = false; }
    logEvent(text, "error");
  }

  // ---- socket -------------------------------------------------------------------------------------------------
  function connect() {
    state.retryScheduled = false;
    if (!joinToken) { refuse(NO_INVITATION); return; }
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    state.socket = "connecting";
    state.connectAttempts++;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      state.socket = "open";
      retryMs = 200;
      if (joinToken) send(P.makeJoin(joinToken, new URLSearchParams(location.hash.replace(/^#/, "")).get("name") || ""));
      ping();
    };
    ws.onclose = (ev) => {
      state.socket = "closed";
      state.joined = false;
      if (ev.code === 1008 || joinRefused) { // policy: the site answered and refused this page; retrying cannot help
        if (joinRefused) refuse(INVALID_INVITATION, joinRefused.detail);
        else refuse("the operation site refused this page: " + (ev.reason || "policy violation"), ev.reason);
        return;
      }
      setLink("down", opened ? "connection to the operation site lost; reconnecting" : "operation site unreachable");
      state.retryScheduled = true;
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, 2000);
    };
    ws.onmessage = (ev) => {
      const t = nowNs();
      if (typeof ev.data === "string") onJson(ev.data, t);
      else onFrame(ev.data, t);
    };
  }

  function send(text) {
    if (ws && ws.readyState === WebSocket.OPEN) { ws.send(text); return true; }
    return false;
  }
  state.send = send; // for session.js (control hand-off, arm, emergency stop)

  function ping() {
    pingId = (pingId + 1) % 4294967296;
    const t0 = nowNs();
    pings.set(pingId, t0);
    if (pings.size > 32) pings.delete(pings.keys().next().value);
    send(P.makePing(pingId, t0));
  }
  let pingsSent = 0;
  (function pingLoop() {
    if (state.socket === "open") { ping(); pingsSent++; }
    setTimeout(pingLoop, pingsSent < 5 ? 100 : 500);
  })();

  function onPong(m, t3) {
    if (!pings.has(m.id)) return;
    pings.delete(m.id);
    const best = clock.add(m.t0_ns, m.t1_ns, m.t2_ns, t3);
    if (!best) return;
    state.offsetNs = best.offset;
    state.offsetErrorNs = best.delay / 2;
  }

  function setLink(s, detail) {
    state.link = s;
    state.linkDetail = detail || "";
    const el = $("link");
    el.textContent = s;
    el.className = "badge link-" + s;
    el.title = detail || "";
  }

  function logEvent(text, cls) {
    state.events.push(text);
    if (state.events.length > 50) state.events.shift();
    const li = document.createElement("li");
    li.textContent = text;
    if (cls) li.className = cls;
    const ol = $("events");
    ol.prepend(li);
    while (ol.children.length > 30) ol.lastChild.remove();
  }

  function onJson(text, t) {
    let m;
    try { m = P.parseMessage(text); } catch (e) { logEvent("bad message: " + e.message, "error"); return; }
    switch (m.type) {
      case "pong": onPong(m, t); break;
      case "link": setLink(m.state, m.detail); break;
      case "hello":
        state.hello = m;
        canvas.width = m.image_size[0];
        canvas.height = m.image_size[1];
        dirty = true;
        break;
      case "chart": loadChart(m); break;
      case "event": logEvent(`${m.kind}: ${m.detail}`, m.kind.includes("stop") || m.kind === "hold_timeout" ? "error" : m.kind === "hold" || m.kind === "resume" ? "hold" : ""); break;
      case "error":
        if (m.code === "unauthorized" && !state.joined) joinRefused = m;
        state.errors.push(m);
        if (state.errors.length > 50) state.errors.shift();
        logEvent(`error ${m.code}: ${m.detail}`, "error");
        break;
      case "status":
        state.status = m.state;
        // A hold's stall is shown growing from the moment this status said how long it already was.
        holdSince = m.state.holding ? performance.now() - (+m.state.hold_ms || 0) : null;
        if (m.state.feedback_mode) state.feedbackMode = m.state.feedback_mode;
        break;
      case "welcome":
        state.joined = true;
        state.role = m.role;
        state.participantId = m.participant_id;
        logEvent(`joined as ${m.role}`);
        break;
      case "session": state.session = m.state; break;
      default: break;
    }
  }

  function loadChart(m) {
    const img = new Image();
    img.onload = () => {
      const off = document.createElement("canvas");
      off.width = m.width;
      off.height = m.height;
      const c = off.getContext("2d");
      c.drawImage(img, 0, 0);
      const data = c.getImageData(0, 0, m.width, m.height);
      const px = data.data;
      for (let i = 0; i < px.length; i += 4) { // edges (white) -> accent colour; the rest transparent
        const on = px[i] > 127;
        px[i] = 92; px[i + 1] = 200; px[i + 2] = 255; px[i + 3] = on ? 255 : 0;
      }
      c.putImageData(data, 0, 0);
      chartLayer = off;
      state.chartLoaded = true;
      dirty = true;
    };
    img.src = "data:image/png;base64," + m.png_b64;
  }

  function onFrame(buf, tRecv) {
    let f;
    try { f = P.decodeBinary(buf); } catch (e) { logEvent("bad frame: " + e.message, "error"); return; }
    if (f.kind === P.KIND_IMAGE) { onImage(f, tRecv); return; }
    state.framesReceived++;
    state.lastFrameId = f.frame_id;
    state.lastFrame = f;
    state.lastFrameSize = buf.byteLength;
    frameTimes.push(tRecv);
    while (frameTimes.length && frameTimes[0] < tRecv - 1e9) frameTimes.shift();
    state.fps = frameTimes.length;
    if (f.tip_px) {
      const last = state.path[state.path.length - 1];
      if (!last || Math.hypot(last[0] - f.tip_px[0], last[1] - f.tip_px[1]) >= 0.5) {
        state.path.push(f.tip_px);
        if (state.path.length > MAX_PATH) state.path.shift();
      }
    }
    state.tip = f.tip_px;
    // capture on the operation site's clock (surgery -> operation by the RELAY offset); the draw is mapped there
    // by our own ping/pong offset in render()
    const cap = P.captureOnOperationClock(f);
    drawnQueue.push({ id: f.frame_id, t: tRecv, cap });
    dirty = true;
    renderSoon();
  }

  // Ages at display of the frames this draw shows: every id since the newest frame shown before, those never
  // received with a capture time interpolated between their received neighbours (the first draw counts only its
  // own frame: the frames before it are the start-up).
  function recordAges(queue, drawnOp) {
    const got = queue.filter((q) => q.cap !== null);
    if (!got.length) return;
    const newest = got[got.length - 1];
    if (shownUpto && newest.id <= shownUpto[0]) return;
    const first = !shownUpto || newest.id - shownUpto[0] > 1000 ? newest.id : shownUpto[0] + 1;
    const caps = got.map((q) => [q.id, q.cap]);
    if (shownUpto) caps.unshift(shownUpto);
    const res = A.agesAtDisplay(caps, [[newest.id, drawnOp]], first, newest.id);
    const tNow = nowNs();
    for (const [id, c, shown, by] of res.ages) {
      const d = shown - c;
      delays.push({ t: tNow, d });
      state.delayLog.push(d / 1e6);
      state.ageLog.push([id, d / 1e6, by === id ? 1 : 0]);
    }
    if (state.delayLog.length > 20000) { state.delayLog.splice(0, 10000); state.ageLog.splice(0, 10000); }
    shownUpto = [newest.id, newest.cap];
    while (delays.length && delays[0].t < tNow - DELAY_WINDOW_NS) delays.shift();
    const sorted = delays.map((x) => x.d).sort((a, b) => a - b);
    state.delayMs = sorted[Math.floor(sorted.length / 2)] / 1e6;
    state.delayP99Ms = sorted[Math.min(sorted.length - 1, Math.floor(sorted.length * 0.99))] / 1e6;
  }

  // Image feedback mode (the paper's baseline): the camera's JPEG is the background instead of the chart.
  let cameraImage = null; // ImageBitmap of the newest JPEG
  let imageDecoding = false;
  const imageQueue = [];
  function onImage(f, tRecv) {
    state.imagesReceived = (state.imagesReceived || 0) + 1;
    state.lastImageId = f.frame_id;
    if (imageDecoding) return; // newest wins: a JPEG still decoding makes this one stale anyway
    imageDecoding = true;
    createImageBitmap(new Blob([f.jpeg], { type: "image/jpeg" })).then((bmp) => {
      if (cameraImage) cameraImage.close();
      cameraImage = bmp;
      imageQueue.push({ id: f.frame_id, t: tRecv });
      dirty = true;
      renderSoon();
    }).catch((e) => logEvent("bad JPEG: " + e.message, "error")).finally(() => { imageDecoding = false; });
  }

  // ---- drawing ------------------------------------------------------------------------------------------------
  function draw() {
    const w = canvas.width, h = canvas.height;
    ctx.fillStyle = "#05090d";
    ctx.fillRect(0, 0, w, h);
    const showImage = cameraImage && state.feedbackMode !== "coordinates";
    if (showImage) ctx.drawImage(cameraImage, 0, 0, w, h);
    if (chartLayer && !showImage) ctx.drawImage(chartLayer, 0, 0);
    const path = state.path;
    if (path.length > 1) {
      ctx.strokeStyle = "rgba(255, 179, 71, 0.9)";
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(path[0][0], path[0][1]);
      for (let i = 1; i < path.length; i++) ctx.lineTo(path[i][0], path[i][1]);
      ctx.stroke();
    }
    if (state.tip) {
      ctx.fillStyle = "#ff4d4d";
      ctx.beginPath();
      ctx.arc(state.tip[0], state.tip[1], 6, 0, 2 * Math.PI);
      ctx.fill();
      ctx.strokeStyle = "#fff";
      ctx.lineWidth = 1.5;
      ctx.stroke();
    }
    state.framesDrawn++;
  }

  function updateReadouts() {
    const f = state.lastFrame;
    $("delay").textContent = state.delayMs === null ? "delay — ms" : `delay ${state.delayMs.toFixed(1)} ms`;
    $("fps").textContent = `${state.fps} fps`;
    if (!f) return;
    $("tip").textContent = f.tip_px ? `${f.tip_px[0].toFixed(1)}, ${f.tip_px[1].toFixed(1)} px` : "lost";
    $("speed").textContent = f.speed_mm_s !== null ? `${f.speed_mm_s.toFixed(1)} mm/s` : `${f.speed_px_s.toFixed(1)} px/s`;
    $("force").textContent = f.force_n !== null ? `${f.force_n.toFixed(2)} N` : "—";
    if (f.manip) {
      $("depth").textContent = `${f.manip.depth_mm.toFixed(1)} mm`;
      $("rotation").textContent = `${f.manip.rotation_deg.toFixed(0)}°`;
    }
  }

  // Draw as soon as a frame arrives, not on the next animation frame: the canvas is then up to date for the
  // compositor's next frame, which a requestAnimationFrame callback scheduled after it would miss by one frame
  // (~11 ms median in headless Chromium, bench/delay.py). "drawn" is when the canvas holds the new frame.
  let renderQueued = false;
  function renderSoon() {
    if (renderQueued) return;
    renderQueued = true;
    queueMicrotask(() => { renderQueued = false; render(); });
  }

  function animate() {
    pollGamepad();
    commandTick(); // the animation frame is the sender's second clock (a Worker's tick is the first)
    render();
    updateSenderReadouts();
    requestAnimationFrame(animate);
  }

  // Hold vs disarm (docs/security.md): a hold is amber and names the stall; only a disarm is DISARMED (session.js).
  let holdSince = null;
  function updateSenderReadouts() {
    const s = state.status;
    if (s) {
      const per = +s.holds_last_minute || 0;
      let text = s.armed === false ? "disarmed" : "armed";
      if (s.holding && holdSince !== null) text = `holding: link stalled ${Math.round(performance.now() - holdSince)} ms`;
      text += ` · ${per} hold${per === 1 ? "" : "s"}/min`;
      if (text !== state.controlText) {
        state.controlText = text;
        const el = $("control-state");
        el.textContent = text;
        el.className = s.holding ? "holding" : s.armed === false ? "disarmed" : "";
      }
    }
    const snd = state.sender;
    const text = snd.intervalMs === null || performance.now() - lastSent > 4 * COMMAND_PERIOD_MS
      ? `idle (${snd.timer} timer)`
      : `every ${snd.intervalMs.toFixed(0)} ms (p99 ${snd.intervalP99Ms.toFixed(0)}, max ${snd.intervalMaxMs.toFixed(0)})`;
    if (text !== snd.text) { snd.text = text; $("sender").textContent = text; }
  }

  function render() {
    if (!dirty) return;
    dirty = false;
    draw();
    const drawnAt = nowNs();
    // A drawn report is on the operation site's timeline only once the clock offset is known (the first pong):
    // frames drawn before it are shown but not reported, so no delay is computed across two clocks.
    const synced = state.offsetNs !== null;
    if (synced && drawnQueue.length) recordAges(drawnQueue, drawnAt + state.offsetNs);
    while (drawnQueue.length) { // one DrawnMsg for the newest frame drawn (the site counts the ones it hid)
      const d = drawnQueue.pop();
      drawnQueue.length = 0;
      if (synced) send(P.makeDrawn(d.id, d.t, drawnAt, state.offsetNs, state.offsetErrorNs));
    }
    while (imageQueue.length) {
      const d = imageQueue.pop();
      imageQueue.length = 0;
      state.imagesDrawn = (state.imagesDrawn || 0) + 1;
      if (synced) send(P.makeDrawn(d.id, d.t, drawnAt, state.offsetNs, state.offsetErrorNs, "images"));
    }
    updateReadouts();
  }

  // ---- master handle ------------------------------------------------------------------------------------------
  let padAxes = [0, 0];
  function pollGamepad() {
    // An unfocused or hidden page does not drive: its dead-man is released (releaseDeadman).
    const pads = navigator.getGamepads && document.hasFocus() && !document.hidden ? navigator.getGamepads() : [];
    let found = null;
    for (const g of pads) if (g && g.connected) { found = g; break; }
    if (!found) { padAxes = [0, 0]; state.gamepad = null; return; }
    const dz = (v) => (Math.abs(v) < 0.15 ? 0 : v);
    padAxes = [-dz(found.axes[1] || 0), dz(found.axes[0] || 0)]; // stick up = insert, right = rotate +
    if (found.buttons[0] && found.buttons[0].pressed) stop("gamepad stop button");
    state.gamepad = found.id;
    $("gamepad").textContent = "gamepad: " + found.id;
  }

  function target() {
    const lim = (state.hello && state.hello.limits) || {};
    const vIns = 0.5 * (lim.max_insert_mm_s || 20);
    const vRot = 0.5 * (lim.max_rotate_deg_s || 180);
    let ins = 0, rot = 0;
    for (const k of held) { if (KEYS[k]) { ins += KEYS[k][0]; rot += KEYS[k][1]; } }
    ins = Math.max(-1, Math.min(1, ins + padAxes[0]));
    rot = Math.max(-1, Math.min(1, rot + padAxes[1]));
    return { insert_mm_s: ins * vIns, rotate_deg_s: rot * vRot, source: padAxes[0] || padAxes[1] ? "gamepad" : "keyboard" };
  }

  // Deadline-driven: called by the sender's clock (a Worker's tick, three a period) and by every animation
  // frame; it sends when a command is due, so whichever clock runs first sends it and a late one adds nothing.
  let lastActive = -Infinity, lastSent = -Infinity, wasActive = false, lastActiveSent = null;
  let lastCommandText = "";
  function commandTick() {
    const now = performance.now();
    const t = target();
    const active = t.insert_mm_s !== 0 || t.rotate_deg_s !== 0;
    state.command = { insert_mm_s: t.insert_mm_s, rotate_deg_s: t.rotate_deg_s };
    const ctext = `${t.insert_mm_s.toFixed(1)} mm/s · ${t.rotate_deg_s.toFixed(0)} °/s`;
    if (ctext !== lastCommandText) { lastCommandText = ctext; $("command").textContent = ctext; }
    let due = false;
    const periodDue = now - lastSent >= COMMAND_PERIOD_MS - DUE_SLACK_MS;
    if (active) { due = periodDue || !wasActive; lastActive = now; } // pressed: at once, then every period
    else if (wasActive) due = true; // released: send the zero at once
    else if (now - lastActive < HEARTBEAT_FOR_MS && now - lastSent >= HEARTBEAT_MS - DUE_SLACK_MS) due = true;
    wasActive = active;
    if (due && state.link === "up") {
      seq = (seq + 1) % 4294967296;
      // deadman: true only while a control is held; the release and the heartbeats after it carry false.
      if (send(P.makeCommand(seq, t.insert_mm_s, t.rotate_deg_s, nowNs(), t.source, active))) {
        state.commandsSent++;
        lastSent = now;
        if (active && lastActiveSent !== null) noteInterval(now - lastActiveSent);
        lastActiveSent = active ? now : null;
      }
    }
  }

  function noteInterval(ms) {
    const snd = state.sender;
    snd.intervals.push(ms);
    if (snd.intervals.length > 20000) snd.intervals.splice(0, 10000);
    const recent = snd.intervals.slice(-90).sort((a, b) => a - b); // the last ~3 s
    snd.intervalMs = recent[Math.floor(recent.length / 2)];
    snd.intervalP99Ms = recent[Math.min(recent.length - 1, Math.floor(recent.length * 0.99))];
    snd.intervalMaxMs = recent[recent.length - 1];
  }

  // The sender's clock: a dedicated Worker's timer. The page's own timers wait behind whatever its main thread
  // is doing and are throttled in the background; a Worker's keep time (its ticks still run commandTick on the
  // main thread, which catches up at once because sending is deadline-driven). Self-correcting: tick k is
  // scheduled for start + k * tick, so lateness does not accumulate. Falls back to setInterval.
  function startSenderClock() {
    const src = `const P = ${SENDER_TICK_MS}; const t0 = performance.now(); let k = 0;
      function tick() { k++; postMessage(k); setTimeout(tick, Math.max(0, t0 + (k + 1) * P - performance.now())); }
      setTimeout(tick, P);`;
    try {
      const url = URL.createObjectURL(new Blob([src], { type: "text/javascript" }));
      const w = new Worker(url);
      w.onmessage = commandTick;
      w.onerror = () => { w.terminate(); fallback(); };
      state.sender.timer = "worker";
    } catch (e) {
      fallback();
    }
    function fallback() {
      state.sender.timer = "main";
      setInterval(commandTick, SENDER_TICK_MS);
    }
  }
  startSenderClock();

  function stop(reason) {
    seq = (seq + 1) % 4294967296;
    held.clear();
    if (send(P.makeStop(seq, reason, nowNs()))) state.stopsSent++;
  }

  // A hidden or unfocused page must not keep a control held (its timers would be throttled, and the operator is
  // looking elsewhere): release the dead-man with an explicit stop, if anything was held or just released.
  function releaseDeadman(why) {
    const wasDriving = held.size > 0 || wasActive || padAxes[0] !== 0 || padAxes[1] !== 0;
    padAxes = [0, 0];
    for (const b of document.querySelectorAll(".pad button.active")) b.classList.remove("active");
    if (!wasDriving) { held.clear(); return; }
    state.releases++;
    stop(why);
    logEvent(`dead-man released: ${why}`);
  }

  window.addEventListener("keydown", (e) => {
    if (e.code === "Space") { e.preventDefault(); if (!e.repeat) stop("operator stop (Space)"); return; }
    if (KEYS[e.code]) { e.preventDefault(); held.add(e.code); }
  });
  window.addEventListener("keyup", (e) => { if (KEYS[e.code]) { e.preventDefault(); held.delete(e.code); } });
  window.addEventListener("blur", () => releaseDeadman("the page lost focus"));
  document.addEventListener("visibilitychange", () => { if (document.hidden) releaseDeadman("the page was hidden"); });
  window.addEventListener("pagehide", () => releaseDeadman("the page was closed"));
  for (const b of document.querySelectorAll(".pad button")) {
    const key = b.dataset.key;
    b.addEventListener("pointerdown", (e) => {
      e.preventDefault();
      if (key === "Space") { stop("operator stop (button)"); return; }
      held.add(key); b.classList.add("active");
    });
    const up = () => { held.delete(key); b.classList.remove("active"); };
    b.addEventListener("pointerup", up);
    b.addEventListener("pointerleave", up);
    b.addEventListener("pointercancel", up);
  }

  connect();
  requestAnimationFrame(animate);
})();
