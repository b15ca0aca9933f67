// auv-stack dashboard page: telemetry over a WebSocket, canvas plots, teleop and e-stop.
// Plain JS, no build step, no external assets (the robot's WiFi has no internet).
// Speeds are rad/s of each motor shaft. Positive thrust = forward, negative steer = left,
// negative ballast = take water in (sink), positive = rise (SPEC section 5).
"use strict";

const STATES = ["S", "F", "B", "L", "R", "D", "U"];
const STATE_NAMES = { S: "stop", F: "forward", B: "backward", L: "left", R: "right", D: "dive", U: "rise" };
const SERVICES = ["bridge", "sensing", "planner", "actuation", "dashboard", "sim"];
const MOTORS = ["thrust", "steer", "ballast"];
const $ = (id) => document.getElementById(id);

let info = { rate_hz: 20, history_s: 30, teleop_max_rad_s: 30, open_read: true, viser_port: 8080 };
let history = []; // rows: [t_s, planner thrust, steer, ballast, actuation thrust, steer, ballast]
let lastFrame = null;
const clientId = "tab-" + Array.from(crypto.getRandomValues(new Uint8Array(6)), (b) => b.toString(16).padStart(2, "0")).join("");

// ------------------------------------------------------------------ token
function takeTokenFromFragment() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    localStorage.setItem("auv-token", decodeURIComponent(m[1]));
    history_replace();
  }
  $("token").value = localStorage.getItem("auv-token") || "";
}
function history_replace() { window.history.replaceState(null, "", location.pathname + location.search); }
function token() { return $("token").value.trim(); }
function authHeaders(extra) {
  const h = Object.assign({}, extra || {});
  if (token()) h["Authorization"] = "Bearer " + token();
  return h;
}
function say(text, bad) { const m = $("msg"); m.textContent = text; m.style.color = bad ? "#f77" : "#9fb3c8"; }

// ------------------------------------------------------------------ panels
function buildBars() {
  const bars = $("bars");
  for (const s of STATES) {
    const row = document.createElement("div");
    row.className = "bar"; row.id = "bar-" + s;
    row.innerHTML = `<b>${s}</b><div class="track"><div class="fill"></div></div><span class="v">–</span>`;
    row.title = STATE_NAMES[s];
    bars.appendChild(row);
  }
  const h = $("health");
  for (const s of SERVICES) {
    const el = document.createElement("span");
    el.className = "svc"; el.id = "svc-" + s;
    el.innerHTML = `<span class="dot"></span>${s}`;
    h.appendChild(el);
  }
}
function chip(id, text, cls) { const el = $(id); el.textContent = text; el.className = "chip " + (cls || ""); }
function fmt(x, unit, d) { return x === null || x === undefined ? "–" : x.toFixed(d === undefined ? 2 : d) + " " + unit; }

function renderFrame(f) {
  const st = f.status;
  chip("mode", "mode " + (st.mode || "–"));
  const src = st.source || "–";
  chip("source", "source " + src, src === "auto" ? "ok" : src === "teleop" ? "warn" : src === "–" ? "" : "bad");
  const e = st.estop;
  if (!e.known) chip("estop-state", "e-stop ?", "warn");
  else chip("estop-state", e.engaged ? "E-STOP ENGAGED" : "e-stop clear", e.engaged ? "bad" : "ok");
  const tl = st.teleop;
  chip("teleop-state", tl ? `teleop ${tl.client === clientId ? "(you)" : tl.client}` : "teleop free", tl ? "warn" : "");
  $("depth").textContent = fmt(st.depth_m, "m");
  $("surge").textContent = fmt(st.surge_m_s, "m/s");
  $("nominal").textContent = st.nominal || "–";
  $("reason").textContent = st.reason || "–";
  $("pose-src").textContent = f.pose ? f.pose.source + " (" + f.pose.position_m.map((v) => v.toFixed(2)).join(", ") + ")" : "–";
  for (const s of SERVICES) {
    const on = !!(st.health && st.health[s]);
    $("svc-" + s).firstChild.className = "dot" + (on ? " on" : "");
  }
  const b = st.bridge;
  if (b) {
    const rows = ["connected", "port", "firmware", "frames_rx", "frames_tx", "bad_frames", "reconnects", "watchdog_tripped",
      "fw_crc_errors", "fw_framing_errors", "fw_rx_overruns", "fw_loop_overruns", "fw_reset_cause", "fw_watchdog_reset"];
    $("bridge").innerHTML = rows.map((k) => `<tr><td>${k.replace(/_/g, " ")}</td><td>${String(b[k])}</td></tr>`).join("");
  }
  const c = f.chain;
  for (const s of STATES) {
    const row = $("bar-" + s);
    const q = c ? c.q[s] || 0 : 0;
    row.querySelector(".fill").style.width = (100 * q).toFixed(1) + "%";
    row.querySelector(".v").textContent = c ? q.toFixed(3) : "–";
    row.className = "bar" + (c && c.most === s ? " most" : "");
  }
  $("most").textContent = c ? `most likely ${c.most} (${STATE_NAMES[c.most]}), then ${c.second}` + (c.escape ? ` · escape: ${c.escape}` : "") : "–";
  if (f.motors) {
    history.push(f.motors);
    const t0 = f.motors[0] - info.history_s;
    while (history.length && history[0][0] < t0) history.shift();
  }
}

function drawPlots() {
  const now = history.length ? history[history.length - 1][0] : 0;
  MOTORS.forEach((m, i) => {
    const cv = $("plot-" + m);
    const ctx = cv.getContext("2d");
    const W = cv.width, H = cv.height;
    ctx.clearRect(0, 0, W, H);
    let lim = 1;
    for (const r of history) for (const v of [r[1 + i], r[4 + i]]) if (v !== null && Math.abs(v) > lim) lim = Math.abs(v);
    lim *= 1.1;
    const X = (t) => W - ((now - t) / info.history_s) * W;
    const Y = (v) => H / 2 - (v / lim) * (H / 2 - 4);
    ctx.strokeStyle = "#2b3744"; ctx.beginPath(); ctx.moveTo(0, H / 2); ctx.lineTo(W, H / 2); ctx.stroke();
    const line = (col, colour, dash) => {
      ctx.strokeStyle = colour; ctx.setLineDash(dash); ctx.lineWidth = 1.6; ctx.beginPath();
      let pen = false;
      for (const r of history) {
        const v = r[col];
        if (v === null) { pen = false; continue; }
        if (pen) ctx.lineTo(X(r[0]), Y(v)); else ctx.moveTo(X(r[0]), Y(v));
        pen = true;
      }
      ctx.stroke(); ctx.setLineDash([]);
    };
    line(1 + i, "#7fb6ff", [5, 4]);
    line(4 + i, "#ffb347", []);
    const last = history.length ? history[history.length - 1] : null;
    ctx.fillStyle = "#9fb3c8"; ctx.font = "11px system-ui";
    const fv = (v) => (v === null || v === undefined ? "–" : v.toFixed(1));
    ctx.fillText(`${m}  plan ${fv(last && last[1 + i])}  sent ${fv(last && last[4 + i])}  (±${lim.toFixed(0)})`, 4, 12);
  });
}

// ------------------------------------------------------------------ WebSocket
let ws = null, wsDelay = 500, dirty = false;
function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const q = !info.open_read && token() ? "?token=" + encodeURIComponent(token()) : "";
  ws = new WebSocket(`${proto}//${location.host}/api/ws${q}`);
  ws.onopen = () => { chip("conn", "live", "ok"); wsDelay = 500; };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "history") { history = msg.rows; return; }
    lastFrame = msg; renderFrame(msg); dirty = true;
  };
  ws.onclose = () => {
    chip("conn", "reconnecting", "bad");
    setTimeout(connect, wsDelay);
    wsDelay = Math.min(wsDelay * 2, 5000);
  };
  ws.onerror = () => ws.close();
}
function frameLoop() { if (dirty) { drawPlots(); dirty = false; } requestAnimationFrame(frameLoop); }

// ------------------------------------------------------------------ control
async function post(path, body, method) {
  const r = await fetch(path, {
    method: method || "POST",
    headers: authHeaders(body === undefined ? {} : { "Content-Type": "application/json" }),
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  let data = null;
  try { data = await r.json(); } catch (e) { /* empty body */ }
  return { ok: r.ok, status: r.status, data };
}
async function estop() {
  const r = await post("/api/estop", { reason: "dashboard button" });
  say(r.ok ? "e-stop requested" : `e-stop refused: HTTP ${r.status}` + (r.status === 401 ? " (token?)" : ""), !r.ok);
}
async function estopClear() {
  const r = await post("/api/estop/clear");
  say(r.ok ? "e-stop clear requested" : `clear refused: HTTP ${r.status}`, !r.ok);
}
async function mission() {
  const r = await post("/api/mission", { nominal: $("nominal-sel").value, mode: $("mode-sel").value });
  say(r.ok ? `mission sent: ${$("nominal-sel").value} / ${$("mode-sel").value}` : `mission refused: HTTP ${r.status}`, !r.ok);
}

// Teleop: sent only while fresh. Losing focus, hiding the page or unplugging the gamepad
// stops sending and releases the lease; actuation drops the override when the ttl lapses.
// The requests themselves go from a Web Worker (teleop-worker.js) at 10 Hz.
const keys = new Set();
const KEYMAP = { w: ["thrust", 1], s: ["thrust", -1], a: ["steer", -1], d: ["steer", 1], r: ["ballast", 1], f: ["ballast", -1] };
let padIndex = null, holding = false, sending = false;
const worker = new Worker("/static/teleop-worker.js");
worker.onmessage = (ev) => {
  const m = ev.data;
  if (m.type === "result") {
    if (m.status === 200) return;
    const d = m.data && m.data.detail;
    if (m.status === 409 && d && d.error === "stale") return;
    say(m.status === 409 && d && d.error === "busy" ? `teleop held by ${d.holder}` : `teleop refused: HTTP ${m.status}` + (m.status === 401 ? " (token?)" : ""), true);
    stopTeleop("refused");
  } else if (m.type === "released") {
    say(`teleop released (${m.why})` + (m.status === 200 ? "" : `: HTTP ${m.status}`), m.status !== 200);
  } else if (m.type === "quiet") {
    stopTeleop("page went quiet");
  }
};
function fresh() { return document.visibilityState === "visible" && document.hasFocus(); }
function readInput() {
  const out = { thrust: 0, steer: 0, ballast: 0 };
  let active = false;
  for (const k of keys) { const m = KEYMAP[k]; if (m) { out[m[0]] += m[1]; active = true; } }
  if (padIndex !== null) {
    const gp = navigator.getGamepads()[padIndex];
    if (gp) {
      const dz = (v) => (Math.abs(v) < 0.12 ? 0 : v);
      const th = -dz(gp.axes[1] || 0), stv = dz(gp.axes[0] || 0), ba = -dz(gp.axes[3] || 0);
      if (th || stv || ba) active = true;
      out.thrust += th; out.steer += stv; out.ballast += ba;
    }
  }
  const scale = (info.teleop_max_rad_s * Number($("speed").value)) / 100;
  for (const m of MOTORS) out[m] = Math.max(-1, Math.min(1, out[m])) * scale;
  return { out, active };
}
function stopTeleop(why) {
  holding = false;
  $("teleop").checked = false;
  if (!sending) return;
  sending = false;
  $("cmd").textContent = "teleop off";
  worker.postMessage({ type: "stop", why, token: token(), client: clientId });
}
function teleopTick() {
  const { out, active } = readInput();
  if (active && !holding) { holding = true; $("teleop").checked = true; }
  if (!fresh()) { if (sending || holding) stopTeleop("page lost focus"); return; }
  if (!holding) { if (sending) stopTeleop("teleop off"); return; }
  sending = true;
  $("cmd").textContent = `teleop → thrust ${out.thrust.toFixed(1)}, steer ${out.steer.toFixed(1)}, ballast ${out.ballast.toFixed(1)} rad/s`;
  worker.postMessage(Object.assign({ type: "input", token: token(), client: clientId, ttl_ms: 500 }, out));
}

function bindInput() {
  $("estop").onclick = estop;
  $("estop-clear").onclick = estopClear;
  $("mission").onclick = mission;
  $("token").onchange = () => { localStorage.setItem("auv-token", token()); if (!info.open_read && ws) ws.close(); };
  $("speed").oninput = () => { $("speed-val").textContent = $("speed").value + "%"; };
  $("teleop").onchange = () => { holding = $("teleop").checked; if (!holding) stopTeleop("teleop off"); };
  window.addEventListener("keydown", (ev) => {
    if (ev.target instanceof HTMLInputElement && ev.target.type !== "checkbox" && ev.target.type !== "range") return;
    const k = ev.key.toLowerCase();
    if (k === " ") { ev.preventDefault(); estop(); return; }
    if (k === "escape") { keys.clear(); stopTeleop("Esc"); return; }
    if (k === "t") { $("teleop").checked = !$("teleop").checked; $("teleop").onchange(); return; }
    if (KEYMAP[k]) { keys.add(k); ev.preventDefault(); }
  });
  window.addEventListener("keyup", (ev) => keys.delete(ev.key.toLowerCase()));
  window.addEventListener("blur", () => { keys.clear(); setTimeout(() => { if (!fresh()) stopTeleop("page lost focus"); }, 0); });
  document.addEventListener("visibilitychange", () => { if (document.visibilityState !== "visible") { keys.clear(); stopTeleop("page hidden"); } });
  window.addEventListener("gamepadconnected", (ev) => { padIndex = ev.gamepad.index; $("pad").textContent = "gamepad: " + ev.gamepad.id; });
  window.addEventListener("gamepaddisconnected", () => { padIndex = null; $("pad").textContent = "no gamepad"; stopTeleop("gamepad disconnected"); });
}

async function main() {
  takeTokenFromFragment();
  buildBars();
  bindInput();
  try { info = await (await fetch("/api/info")).json(); } catch (e) { say("cannot read /api/info", true); }
  $("robot").textContent = info.robot || "";
  $("span").textContent = String(info.history_s);
  $("viser").src = `${location.protocol}//${location.hostname}:${info.viser_port}/`;
  connect();
  requestAnimationFrame(frameLoop);
  setInterval(teleopTick, 100);
}
main();
