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

  // Links to the other views: the 3D scene (its own port) and, for instructors, the delay dashboard.
  (async function views() {
    try {
      const v = await (await fetch("/api/views", { cache: "no-store" })).json();
      if (v.scene) {
        const a = $("view-3d");
        a.href = v.scene.replace("127.0.0.1", location.hostname);
        a.hidden = false;
      }
      const waitRole = () => (T.role ? Promise.resolve() : new Promise((r) => setTimeout(() => r(waitRole()), 200)));
      await waitRole();
      if (T.role === "instructor") {
        const token = new URLSearchParams(location.hash.replace(/^#/, "")).get("join");
        const a = $("view-dashboard");
        a.href = `${v.dashboard}#join=${encodeURIComponent(token)}`;
        a.hidden = false;
      }
    } catch (e) { /* the chart page works without the other views */ }
  })();
})();
