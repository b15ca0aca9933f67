// Teleop sender, in a Web Worker so that a busy page (3D drawing in software, a slow
// laptop) cannot starve the lease renewals. The page posts the operator's input several
// times a second while it is fresh (focused, visible, gamepad present); the worker sends
// POST /api/teleop at 10 Hz with the latest input and stops by itself if the page goes
// quiet for more than 1 s. A release (DELETE) waits for any request in flight, so a late
// POST can never re-take the lease after it.
"use strict";

let input = null;      // {token, client, ttl_ms, thrust, steer, ballast}
let lastBeat = 0;
let seq = 0;
let inflight = null;   // Promise of the request in flight
let held = false;      // a POST was accepted since the last release

function headers(token, json) {
  const h = {};
  if (json) h["Content-Type"] = "application/json";
  if (token) h["Authorization"] = "Bearer " + token;
  return h;
}

async function send() {
  const i = input;
  seq += 1;
  const body = { client: i.client, client_seq: seq, ttl_ms: i.ttl_ms, thrust: i.thrust, steer: i.steer, ballast: i.ballast };
  try {
    const r = await fetch("/api/teleop", { method: "POST", headers: headers(i.token, true), body: JSON.stringify(body) });
    let data = null;
    try { data = await r.json(); } catch (e) { /* empty */ }
    if (r.ok) held = true;
    postMessage({ type: "result", status: r.status, data, sent: body });
  } catch (e) {
    postMessage({ type: "result", status: 0, data: String(e), sent: body });
  }
}

async function release(why, token, client) {
  input = null;
  if (inflight) await inflight;
  if (!held) return;
  held = false;
  try {
    const r = await fetch("/api/teleop?client=" + encodeURIComponent(client), { method: "DELETE", headers: headers(token, false) });
    postMessage({ type: "released", status: r.status, why });
  } catch (e) {
    postMessage({ type: "released", status: 0, why });
  }
}

onmessage = (ev) => {
  const m = ev.data;
  if (m.type === "input") { input = m; lastBeat = performance.now(); }
  else if (m.type === "stop") { release(m.why, m.token, m.client); }
};

setInterval(() => {
  if (!input) return;
  if (performance.now() - lastBeat > 1000) {
    const i = input;
    release("page went quiet", i.token, i.client);
    postMessage({ type: "quiet" });
    return;
  }
  if (inflight) return; // never pile requests up behind a slow link
  inflight = send().finally(() => { inflight = null; });
}, 100);
