/* telecath session panel: who is connected, who holds control, hand-off, arm and emergency stop.
 * Reads the state app.js keeps in window.telecath (role, participantId, session) and sends control messages
 * with telecath.send. The server checks every action against the role matrix; the buttons shown here are a
 * convenience, not the defence (docs/security.md). */
(function () {
  "use strict";
  const P = window.TelecathProtocol;
  const T = window.telecath;
  const $ = (id) => document.getElementById(id);
  let rendered = "";

  function control(action, target) { if (T.send) T.send(P.makeControl(action, target)); }

  $("take-control").onclick = () => control("take");
  $("revoke-control").onclick = () => control("revoke");
  $("arm").onclick = () => control("arm");
  $("estop").onclick = () => control("emergency_stop");
  // Feedback mode (paper 000 §III.D): coordinates, the camera's JPEG images (the paper's baseline), or both.
  for (const b of document.querySelectorAll("button[data-mode]")) {
    b.onclick = () => { if (T.send) T.send(P.makeFeedbackMode(b.dataset.mode)); };
  }
  // Instructors revoke a role's invitation (its holders are disconnected) or end the session (docs/sessions.md).
  // The server checks that the bearer is an instructor of this session.
  async function sessionAdmin(action, body) {
    const token = new URLSearchParams(location.hash.replace(/^#/, "")).get("join");
    const sid = T.session ? T.session.session_id : "";
    const r = await fetch(`/api/sessions/${encodeURIComponent(sid)}/${action}`, {
      method: "POST", headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    const d = await r.json().catch(() => ({}));
    $("session-admin").textContent = !r.ok ? `refused: ${d.detail || r.status}`
      : action === "end" ? `session ended; ${d.disconnected} disconnected`
      : `revoked the ${d.revoked.join(", ")} link; ${d.disconnected} disconnected (new link: telecath sessions invite)`;
  }
  for (const b of document.querySelectorAll("button[data-revoke]")) {
    b.onclick = () => sessionAdmin("revoke", { roles: [b.dataset.revoke] });
  }
  $("end-session").onclick = () => sessionAdmin("end", {});
  document.addEventListener("keydown", (e) => { // Escape = emergency stop: instructors and whoever holds control
    if (e.code === "Escape" && (T.role === "instructor" || T.hasControl)) control("emergency_stop");
  });

  function render() {
    const s = T.session;
    $("join-needed").hidden = !!T.role || T.socket !== "open";
    if (!s || !T.role) { requestAnimationFrame(render); return; }
    const key = JSON.stringify([s, T.role, T.participantId]);
    if (key !== rendered) {
      rendered = key;
      $("session-panel").hidden = false;
      $("session-name").textContent = s.name ? `“${s.name}”` : "";
      const token = new URLSearchParams(location.hash.replace(/^#/, "")).get("join");
      $("replay-link").href = `/replay.html#join=${encodeURIComponent(token)}&session=${encodeURIComponent(s.session_id)}`;
      const holder = s.participants.find((p) => p.id === s.controller);
      const me = s.participants.find((p) => p.id === T.participantId);
      const iHold = s.controller === T.participantId;
      T.hasControl = iHold;
      $("session-me").textContent = `you: ${me ? me.name : "?"} (${T.role})` + (iHold ? " — you have control" : "");
      $("session-armed").textContent = s.armed ? "manipulator armed" : `DISARMED: ${s.disarm_reason || ""}`;
      $("session-armed").className = s.armed ? "help" : "help disarmed";
      const ul = $("participants");
      ul.replaceChildren();
      for (const p of s.participants) {
        const li = document.createElement("li");
        if (!p.connected) li.className = "gone";
        const name = document.createElement("span");
        name.textContent = p.name;
        if (p.id === s.controller) name.className = "holder";
        const role = document.createElement("span");
        role.className = "role";
        role.textContent = p.role + (p.id === s.controller ? " · control" : "");
        li.append(name, role);
        if (T.role === "instructor" && p.connected && p.role !== "observer" && p.id !== s.controller) {
          const b = document.createElement("button");
          b.textContent = "give control";
          b.dataset.grant = p.id;
          b.onclick = () => control("grant", p.id);
          li.append(b);
        }
        ul.append(li);
      }
      const listedObservers = s.participants.filter((p) => p.role === "observer").length;
      if ((s.observers || 0) > listedObservers) { // the server names 20 observers and counts the rest
        const li = document.createElement("li");
        li.textContent = `… and ${s.observers - listedObservers} more observers`;
        ul.append(li);
      }
      for (const b of document.querySelectorAll("#session-actions [data-role]")) {
        const roles = b.dataset.role.split(" ");
        b.hidden = !(roles.includes(T.role) || (roles.includes("controller") && iHold));
      }
      T.controllerName = holder ? holder.name : null;
    }
    requestAnimationFrame(render);
  }
  requestAnimationFrame(render);

  // The other views: the 3D scene beside the chart (an iframe of /3d/ on this origin, admitted with a one-time
  // ticket of this session: app/operation_site/scene_proxy.py) and, for instructors, the delay dashboard.
  // State for tests: telecath.scene3d = {shown, url, tabUrl} or {error}.
  const joinToken = () => new URLSearchParams(location.hash.replace(/^#/, "")).get("join");
  async function show3d(on) {
    const section = $("scene3d"), frame = $("scene3d-frame"), btn = $("toggle-3d");
    section.hidden = !on;
    btn.classList.toggle("on", on);
    try { localStorage.setItem("telecath.3d", on ? "on" : "off"); } catch (e) { /* private mode */ }
    T.scene3d = Object.assign(T.scene3d || {}, { shown: on });
    if (!on || frame.src) return;
    const url = await ticketUrl();
    if (!url) return;
    T.scene3d.url = url;
    frame.src = url; // redeemed at once: the page lands on /3d/ with a cookie for that path only
  }
  // A fresh one-time ticket of this session's invitation: "/3d/?ticket=..." (null on a refusal: scene3d.error).
  async function ticketUrl() {
    const r = await fetch("/api/3d/ticket", { method: "POST", headers: { Authorization: `Bearer ${joinToken()}` } });
    if (!r.ok) {
      T.scene3d = Object.assign(T.scene3d || {}, { error: `${r.status}` });
      return null;
    }
    return (await r.json()).url;
  }
  // "3D in its own tab": a ticket of its own, so the tab works whether or not the frame beside the chart was
  // ever shown. The tab is opened on the click itself (a popup opened after an await is blocked), then pointed.
  async function open3dTab(ev) {
    ev.preventDefault();
    const win = window.open("about:blank", "_blank");
    const url = await ticketUrl().catch(() => null);
    T.scene3d = Object.assign(T.scene3d || {}, { tabUrl: url });
    if (win && url) win.location.href = url;
    else if (win) win.close();
  }
  (async function views() {
    try {
      const v = await (await fetch("/api/views", { cache: "no-store", headers: { Authorization: `Bearer ${joinToken()}` } })).json();
      const waitRole = () => (T.role ? Promise.resolve() : new Promise((r) => setTimeout(() => r(waitRole()), 200)));
      await waitRole();
      if (v.scene) {
        const btn = $("toggle-3d");
        btn.hidden = false;
        btn.onclick = () => show3d($("scene3d").hidden);
        let pref = null;
        try { pref = localStorage.getItem("telecath.3d"); } catch (e) { /* private mode */ }
        await show3d(pref !== "off");
        const tab = $("view-3d");
        tab.onclick = open3dTab;
        tab.hidden = false;
      }
      if (T.role === "instructor") {
        const a = $("view-dashboard");
        a.href = `${v.dashboard}#join=${encodeURIComponent(joinToken())}`;
        a.hidden = false;
      }
    } catch (e) { /* the chart page works without the other views */ }
  })();
})();
