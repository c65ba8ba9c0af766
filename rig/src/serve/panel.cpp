// The operator panel of `serve` (GET /): one page, no external resources; it reads
// GET /api/stations once and then follows GET /api/events (docs/serve.md).
#include "compass/rig/line_service.hpp"

namespace compass::rig {

const char* operator_panel_html() {
  return R"PANEL(<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>compass-rig line</title>
<style>
body{font-family:system-ui,sans-serif;margin:0;background:#eef0f3;color:#1b1f24}
header{display:flex;gap:1em;align-items:center;padding:.6em 1em;background:#1b1f24;color:#fff}
header h1{font-size:1.1em;margin:0;flex:1}
header input{width:14em}
#link{font-size:.85em;padding:.15em .5em;border-radius:.3em;background:#7a2e2e}
#link.live{background:#2e6b3a}
#sync{font-size:.85em;padding:.15em .5em;border-radius:.3em;background:#2e6b3a}#sync.unreachable,#sync.error{background:#7a2e2e}
main{display:grid;grid-template-columns:repeat(auto-fill,minmax(22em,1fr));gap:1em;padding:1em}
.tile{background:#fff;border-radius:.5em;padding:1em;box-shadow:0 1px 3px #0003;display:flex;flex-direction:column;gap:.5em}
.tile h2{margin:0;font-size:1.1em;display:flex;justify-content:space-between}
.state{font-size:.8em;padding:.1em .5em;border-radius:.3em;background:#ccd}
.state.running,.state.stopping{background:#cfe0ff}.state.error{background:#ffd0d0}.state.aborted{background:#ffe7b8}
.verdict{font-size:3em;font-weight:800;text-align:center;padding:.1em;border-radius:.2em;min-height:1.2em}
.verdict.pass{background:#2e9b47;color:#fff}.verdict.fail{background:#c62828;color:#fff}
.bar{height:1em;background:#dde;border-radius:.5em;overflow:hidden}.bar div{height:100%;background:#3a7bd5;width:0}
.row{display:flex;justify-content:space-between;font-size:.9em}
.prompt{background:#fff3c4;border:2px solid #e0a800;border-radius:.3em;padding:.4em;font-weight:600}
.prompt:empty{display:none}
.events{font-family:ui-monospace,monospace;font-size:.75em;max-height:9em;overflow:auto;background:#f5f6f8;padding:.3em;margin:0;list-style:none}
.events li.warning{color:#8a5a00}.events li.error{color:#b00020}
form{display:flex;gap:.4em}form input{flex:1;font-size:1.1em}
button{font-size:1em}.message{font-size:.85em;color:#444;word-break:break-word}
</style></head>
<body>
<header><h1>compass-rig line</h1>
<label>token <input id="token" type="password" autocomplete="off" placeholder="(only if the line has one)"></label>
<span id="sync" hidden></span><span id="link">offline</span></header>
<main id="tiles"></main>
<template id="tile-template">
<section class="tile">
<h2><span class="id"></span><span class="state"></span></h2>
<div class="row"><span class="unit"></span><span class="run"></span></div>
<div class="verdict"></div>
<div class="bar"><div></div></div>
<div class="row"><span class="phase"></span><span class="eta"></span></div>
<div class="row"><span class="peak"></span><a class="report" target="_blank">report</a></div>
<div class="prompt"></div>
<div class="message"></div>
<form class="start"><input name="unit" placeholder="scan or type the serial" autocomplete="off"><button>Start</button></form>
<div class="row"><button class="stop">Stop</button><button class="resume">Resume</button></div>
<ul class="events"></ul>
</section></template>
<script>
"use strict";
const tiles = new Map();
const tokenField = document.getElementById("token");
tokenField.value = localStorage.getItem("compass-rig-token") || "";
tokenField.addEventListener("change", () => localStorage.setItem("compass-rig-token", tokenField.value));
function fmtSeconds(s) {
  if (s === null || s === undefined || !isFinite(s)) return "";
  s = Math.round(s);
  return "ETA " + Math.floor(s / 60) + ":" + String(s % 60).padStart(2, "0");
}
async function post(id, action, body) {
  const headers = {"Content-Type": "application/json"};
  if (tokenField.value) headers["Authorization"] = "Bearer " + tokenField.value;
  const t = tiles.get(id);
  try {
    const r = await fetch("/api/stations/" + encodeURIComponent(id) + "/" + action,
                          {method: "POST", headers, body: JSON.stringify(body || {})});
    if (!r.ok) {
      const j = await r.json().catch(() => ({error: r.statusText}));
      t.q(".message").textContent = r.status + ": " + (j.error || r.statusText);
    }
  } catch (e) { t.q(".message").textContent = String(e); }
}
function tile(id) {
  if (tiles.has(id)) return tiles.get(id);
  const node = document.getElementById("tile-template").content.firstElementChild.cloneNode(true);
  node.dataset.station = id;
  const t = {node, q: (s) => node.querySelector(s), unit: ""};
  t.q(".id").textContent = id;
  t.q(".start").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const unit = t.q(".start input").value.trim();
    if (unit) post(id, "start", {unit, resume: false});
  });
  t.q(".stop").addEventListener("click", () => post(id, "stop"));
  t.q(".resume").addEventListener("click", () => {
    const unit = t.q(".start input").value.trim() || t.unit;
    if (unit) post(id, "start", {unit, resume: true});
  });
  document.getElementById("tiles").appendChild(node);
  tiles.set(id, t);
  return t;
}
function show(s) {
  const t = tile(s.id);
  t.unit = s.unit || t.unit;
  const state = t.q(".state");
  state.textContent = s.state;
  state.className = "state " + s.state;
  t.node.dataset.state = s.state;
  t.q(".unit").textContent = s.unit ? "unit " + s.unit : "no unit";
  t.q(".run").textContent = s.run_id ? "run " + s.run_id : "";
  const v = t.q(".verdict");
  v.textContent = s.verdict ? s.verdict.toUpperCase() : "";
  v.className = "verdict " + (s.verdict || "");
  t.node.dataset.verdict = s.verdict || "";
  t.q(".bar div").style.width = (s.total ? Math.min(100, 100 * s.done / s.total) : 0) + "%";
  t.q(".phase").textContent = (s.phase || "") + (s.total ? " " + s.done + "/" + s.total : "") +
                              (s.activity ? " · " + s.activity : "");
  t.q(".eta").textContent = s.state === "running" ? fmtSeconds(s.eta_s) : "";
  t.q(".peak").textContent = s.peak_error_deg !== null && s.peak_error_deg !== undefined
      ? "peak " + s.peak_error_deg.toFixed(3) + "° / limit " + s.limit_deg.toFixed(3) + "°"
      : "limit " + s.limit_deg.toFixed(3) + "°";
  const report = t.q(".report");
  if (s.report && (s.state === "finished")) { report.href = s.report; report.style.visibility = "visible"; }
  else report.style.visibility = "hidden";
  t.q(".prompt").textContent = s.prompt ? "⚠ " + s.prompt : "";
  t.q(".message").textContent = s.message || "";
  const busy = s.state === "running" || s.state === "stopping";
  t.q(".start button").disabled = busy;
  t.q(".stop").disabled = !busy;
  t.q(".resume").disabled = busy || !s.resumable;
}
function logEvent(r) {
  const t = tile(r.station);
  const li = document.createElement("li");
  if (r.type === "event") {
    li.className = r.level;
    li.textContent = (r.time || "").slice(11, 19) + " " + r.kind + ": " + r.detail;
  } else if (r.type === "position") {
    li.textContent = (r.time || "").slice(11, 19) + " " + r.phase + " " + (r.index + 1) + "/" + r.count +
        (r.heading_error_deg !== undefined ? " error " + r.heading_error_deg.toFixed(3) + "°" : "");
  } else if (r.type === "summary") {
    li.textContent = "summary: " + String(r.verdict).toUpperCase() + (r.reason ? " (" + r.reason + ")" : "");
  } else return;
  const list = t.q(".events");
  list.prepend(li);
  while (list.children.length > 8) list.lastChild.remove();
}
function showSync(r) {
  const s = document.getElementById("sync");
  s.hidden = !r.enabled;
  s.className = r.state;
  s.textContent = "line store: " + r.state + " (" + r.runs_copied + " runs copied)";
  s.title = r.message || "";
}
function connect() {
  const link = document.getElementById("link");
  const es = new EventSource("/api/events");
  es.onopen = () => { link.textContent = "live"; link.className = "live"; };
  es.onerror = () => { link.textContent = "reconnecting"; link.className = ""; };
  es.onmessage = (m) => {
    let r;
    try { r = JSON.parse(m.data); } catch (e) { return; }
    if (r.type === "station") show(r);
    else if (r.type === "sync") showSync(r);
    else if (r.station) logEvent(r);
  };
}
fetch("/api/stations").then((r) => r.json()).then((j) => j.stations.forEach(show)).finally(connect);
</script></body></html>
)PANEL";
}

}  // namespace compass::rig
