// exotwin page, section 6: live session (ROS 2 device or a recording replayed as live) and
// recorded-session comparison. Uses app.js's globals (state, api, $, API, ApiError, JOINT_COLORS).
// The feed is server-sent events at display rate; plots are redrawn at ≤ 10 Hz from a bounded
// window. Units shown: degrees, N, N·m, s (the API speaks the same).
"use strict";

const live = {
  es: null, session: null, overlay: null, pending: [], patientId: null,
  windowPoints: 3000,            // measured points kept per trace (60 s at 50 Hz)
  received: 0, lastSeq: 0,
  info: null,                    // the session's latest status (running, kind, source)
  lastStateAt: null,             // performance.now() when the newest state was accepted
  waiting: false,                // "waiting for device" shown instead of values
};
const LIVE_WAIT_MS = 1000;       // no state for this long while running: "waiting for device"
const LIVE_CFG = { displaylogo: false, responsive: true, displayModeBar: false };
const LIVE_MARGIN = { t: 36, l: 60, r: 10, b: 44 };
const CUFF_COLORS = ["#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];

async function liveUpload(path, form) {
  const headers = { Accept: "application/json" };
  if (state.csrf) headers["X-CSRF-Token"] = state.csrf;
  const resp = await fetch(API + path, { method: "POST", headers, body: form, credentials: "same-origin" });
  const text = await resp.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (_) { data = { detail: text }; }
  if (!resp.ok) throw new ApiError(resp.status, data && data.detail !== undefined ? data.detail : resp.statusText);
  return data;
}

// ---------------------------------------------------------------- plots
function liveJoints() {
  return (live.session && live.session.human_joints) || ["mcp", "pip", "dip"];
}

function liveCuffs() {
  return (live.session && live.session.cuff_labels) || [];
}

function resetLivePlots() {
  if (!window.Plotly) return;
  const ov = live.overlay;
  const axes = (title, ytitle) => ({ title: { text: title }, margin: LIVE_MARGIN, legend: { orientation: "h", y: -0.2 },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: ytitle } } });
  Plotly.react("plot-live-crank", [
    { x: ov ? ov.time_s : [], y: ov ? ov.crank_angle_deg : [], name: "planned", mode: "lines", line: { dash: "dash", color: "#999" } },
    { x: [], y: [], name: "measured", mode: "lines", line: { color: "#2858c8" } },
  ], axes("Crank angle: measured vs planned", "crank angle (deg)"), LIVE_CFG);
  const joints = [];
  for (const j of liveJoints()) {
    const ys = ov && ov.joint_angles_deg ? ov.joint_angles_deg[j] : null;
    joints.push({ x: ys ? ov.time_s : [], y: ys || [], name: `${j.toUpperCase()} planned`, mode: "lines",
      line: { dash: "dash", color: JOINT_COLORS[j] || "#666", width: 1 } });
  }
  for (const j of liveJoints()) joints.push({ x: [], y: [], name: j.toUpperCase(), mode: "lines", line: { color: JOINT_COLORS[j] || "#333" } });
  Plotly.react("plot-live-joints", joints, axes("MCP / PIP / DIP: measured vs planned", "flexion (deg)"), LIVE_CFG);
  const forces = [{ x: [], y: [], name: "fingertip", mode: "lines", line: { color: "#d62728" } }];
  liveCuffs().forEach((c, i) => forces.push({ x: [], y: [], name: `cuff ${c}`, mode: "lines", line: { color: CUFF_COLORS[i % 4] } }));
  Plotly.react("plot-live-forces", forces, axes("Live fingertip and cuff forces (twin)", "force (N)"), LIVE_CFG);
}

function flushLive() {
  if (!live.pending.length || !window.Plotly) return;
  if (!$("plot-live-crank").data) resetLivePlots();  // first state before the plots existed
  const batch = live.pending;
  live.pending = [];
  const t = batch.map((s) => s.t_s);
  const n = live.windowPoints;
  Plotly.extendTraces("plot-live-crank", { x: [t], y: [batch.map((s) => s.crank_angle_deg)] }, [1], n);
  const joints = liveJoints();
  const base = joints.length;
  Plotly.extendTraces("plot-live-joints", { x: joints.map(() => t), y: joints.map((j) => batch.map((s) => s.joints_deg[j])) },
    joints.map((_, i) => base + i), n);
  const cuffs = liveCuffs();
  Plotly.extendTraces("plot-live-forces", {
    x: [t, ...cuffs.map(() => t)],
    y: [batch.map((s) => s.fingertip_force_norm_n), ...cuffs.map((c) => batch.map((s) => s.cuff_force_n[c]))],
  }, [0, ...cuffs.map((_, i) => i + 1)], n);
  const s = batch[batch.length - 1];
  live.waiting = false;
  $("live-now").classList.remove("live-waiting");
  const js = joints.map((j) => `${j.toUpperCase()} ${s.joints_deg[j].toFixed(1)}°`).join(" · ");
  $("live-now").textContent = `t = ${s.t_s.toFixed(2)} s · crank ${s.crank_angle_deg.toFixed(1)}° · ${js} · ` +
    `fingertip ${s.fingertip_force_norm_n.toFixed(2)} N · motor ${s.motor_torque_nm.toFixed(3)} N·m · ` +
    `age ${s.age_ms.toFixed(0)} ms`;
}

// While a live session runs but no state arrives (nothing yet, or nothing for more than
// LIVE_WAIT_MS), the values line says so instead of showing the previous values.
function checkLiveWaiting() {
  const info = live.info;
  const el = $("live-now");
  if (!info || !info.running) {
    if (live.waiting) { el.textContent = ""; el.classList.remove("live-waiting"); live.waiting = false; }
    return;
  }
  const silent = live.lastStateAt == null ? null : performance.now() - live.lastStateAt;
  if (silent != null && silent <= LIVE_WAIT_MS) return;
  const src = info.source || {};
  const from = info.kind === "ros" ? ` on ${src.device_topic}` : "";
  const since = silent == null ? "nothing received yet" : `nothing received for ${(silent / 1000).toFixed(0)} s`;
  el.textContent = `waiting for device${from} (${since})`;
  el.classList.add("live-waiting");
  live.waiting = true;
}

// ---------------------------------------------------------------- feed
function showLiveStatus(info) {
  live.info = info || null;
  if (!info) { $("live-badge").textContent = "(idle)"; $("live-counters").textContent = ""; return; }
  const src = info.source || {};
  const what = info.kind === "replay" ? `replay ${src.fed}/${src.messages}${src.finished ? " (finished)" : ""}` : `device ${src.device_topic}`;
  $("live-badge").textContent = `(session ${info.id} · ${info.label} · ${info.running ? "running" : "stopped"} · ${what})`;
  const c = info.counters;
  const rej = Object.entries(c.rejected).map(([k, v]) => `${k} ${v}`).join(", ") || "none";
  const behind = src.behind_ms_p95 != null ? ` · fed behind real time p50/p95 ${src.behind_ms_p50.toFixed(1)}/${src.behind_ms_p95.toFixed(1)} ms` : "";
  const clock = c.resyncs ? ` · clock resyncs ${c.resyncs}` : "";
  const dropped = c.dropped ? ` · dropped (mirror behind) ${c.dropped}` : "";
  const bridge = src.bridge || {};
  const qos = (bridge.qos && bridge.qos.incompatible)
    ? ` · ⚠ incompatible QoS: ${bridge.qos.events[bridge.qos.events.length - 1].text}` : "";
  $("live-counters").textContent = `Mirror: received ${c.received} · accepted ${c.accepted} · rejected ${c.rejected_total} (${rej}) · gaps ${c.gaps}${clock}${dropped}${behind}${qos}`;
}

function connectLive() {
  if (live.es) return;
  const es = new EventSource(`${API}/mirror/live/stream`);
  live.es = es;
  es.addEventListener("session", (ev) => {
    const d = JSON.parse(ev.data);
    live.session = d.session;
    live.overlay = d.overlay;
    live.pending = [];
    live.lastStateAt = null;       // a new session: nothing of the previous one is shown
    $("live-now").textContent = "";
    live.waiting = false;
    resetLivePlots();
    showLiveStatus(d.session);
    checkLiveWaiting();
  });
  es.addEventListener("state", (ev) => {
    const s = JSON.parse(ev.data);
    live.received += 1;
    live.lastSeq = s.seq;
    live.lastStateAt = performance.now() - (s.age_ms || 0);  // accepted that long ago
    live.pending.push(s);
    if (live.pending.length > live.windowPoints) live.pending.splice(0, live.pending.length - live.windowPoints);
  });
  es.addEventListener("status", (ev) => showLiveStatus(JSON.parse(ev.data).session));
  es.addEventListener("end", (ev) => {
    const reason = JSON.parse(ev.data).reason;
    if (reason.startsWith("signed out")) { es.close(); live.es = null; $("live-status").textContent = "Feed closed: " + reason; }
  });
  es.onopen = () => { $("live-status").textContent = "feed connected"; };
  es.onerror = () => { $("live-status").textContent = "feed reconnecting…"; };
}

async function refreshLiveSims() {
  const id = state.patient ? state.patient.id : null;
  const key = `${id}:${(state.sims || []).length}`;  // new patient, or a new simulation run
  if (key === live.patientId) return;
  live.patientId = key;
  const token = (live.simsToken = (live.simsToken || 0) + 1);
  const sel = $("live-sim");
  const prev = sel.value;
  if (!id) { sel.innerHTML = '<option value="">— none —</option>'; return; }
  const res = await api("GET", `/simulations/?patient_id=${encodeURIComponent(id)}`);
  if (token !== live.simsToken) return;  // a newer refresh started meanwhile: it fills the list
  sel.innerHTML = '<option value="">— none —</option>';
  for (const s of res.data) {
    const plan = state.plans.find((p) => p.id === s.plan_id);
    const o = document.createElement("option");
    o.value = s.id;
    o.textContent = `#${s.id} · ${plan ? plan.name : "plan " + s.plan_id} · ${s.duration_s} s`;
    sel.appendChild(o);
  }
  if (prev && res.data.some((s) => String(s.id) === prev)) sel.value = prev;
  else if (res.data.length) sel.value = String(res.data[0].id);
}

async function liveStatus() {
  const st = await api("GET", "/mirror/live");
  $("live-ros-btn").disabled = !st.ros.available;
  $("live-ros-note").textContent = st.ros.available ? "" : `unavailable: ${st.ros.reason}`;
  return st;
}

// ---------------------------------------------------------------- actions
async function startReplay(ev) {
  ev.preventDefault();
  $("live-error").textContent = "";
  if (!state.patient) { $("live-error").textContent = "Choose or create a patient first."; return; }
  const file = $("live-file").files[0];
  if (!file) { $("live-error").textContent = "Choose a recorded session (.mcap)."; return; }
  const form = new FormData();
  form.append("patient_id", state.patient.id);
  form.append("file", file);
  form.append("speed", $("live-speed").value || "1");
  if ($("live-sim").value) form.append("simulation_id", $("live-sim").value);
  if (liveMayRecord() && $("live-record").checked) form.append("record", "true");
  $("live-status").textContent = "fitting the device, starting the replay…";
  try {
    const info = await liveUpload("/mirror/live/replay", form);
    $("live-status").textContent = `replaying session ${info.id} as live`;
  } catch (e) {
    $("live-error").textContent = (e.status === 409 ? "Busy: " : "") + e.message;
    $("live-status").textContent = "";
  }
}

async function startRos() {
  $("live-error").textContent = "";
  if (!state.patient) { $("live-error").textContent = "Choose or create a patient first."; return; }
  const body = { patient_id: state.patient.id, device_topic: $("live-topic").value.trim() };
  if ($("live-sim").value) body.simulation_id = Number($("live-sim").value);
  try {
    const info = await api("POST", "/mirror/live/ros", body);
    $("live-status").textContent = `mirroring ${info.source.device_topic} (session ${info.id})`;
  } catch (e) {
    $("live-error").textContent = e.message;
  }
}

/** Whether the signed-in user may keep session records (therapists, admins). */
function liveMayRecord() {
  return !!state.user && (state.user.role === "admin" || state.user.role === "therapist" || state.user.is_superuser);
}

/** "record #N: measures pending" → ready / refused (in words), polled until it settles. */
async function followRecord(id, el, prefix) {
  for (let k = 0; k < 90; k++) {
    let row;
    try { row = await api("GET", `/sessions/${id}`); } catch (e) { el.textContent = `${prefix} · record #${id}: ${e.message}`; return; }
    el.textContent = `${prefix} · ${row.status}`;
    if (row.measures_state !== "pending") {
      if (typeof course !== "undefined" && course.view) showCourse();
      return;
    }
    await new Promise((ok) => setTimeout(ok, 1500));
  }
}

function recordNote(rec) {
  if (!rec) return "";
  if (rec.recorded) return ` · ${rec.message}`;
  return rec.reason ? ` · no new session record: ${rec.reason}` : "";
}

async function stopLive() {
  $("live-error").textContent = "";
  try {
    const r = await api("POST", "/mirror/live/stop");
    const rec = r.stopped ? r.session.record : null; // the live session's own recording
    const head = r.stopped ? `session ${r.session.id} stopped` : "no live session";
    $("live-status").textContent = head + recordNote(rec);
    if (rec && rec.recorded && rec.measures_state === "pending") followRecord(rec.session_record_id, $("live-status"), head);
  } catch (e) {
    $("live-error").textContent = e.message;
  }
}

async function compareRecorded(ev) {
  ev.preventDefault();
  $("rec-error").textContent = "";
  if (!state.patient) { $("rec-error").textContent = "Choose or create a patient first."; return; }
  const file = $("rec-file").files[0];
  if (!file) { $("rec-error").textContent = "Choose a recorded session (.mcap)."; return; }
  const form = new FormData();
  form.append("patient_id", state.patient.id);
  form.append("file", file);
  if (liveMayRecord() && $("rec-record").checked) form.append("record", "true");
  $("rec-status").textContent = "replaying through the mirror, simulating the twin…";
  try {
    const d = await liveUpload("/mirror/replay", form);
    const r = d.report;
    const f = (v, k = 3) => (v == null ? "n/a" : Number(v).toFixed(k));
    const loops = Object.keys(r.peak_cuff_forces);
    const rows = [
      ["messages / accepted", `${r.messages} / ${r.accepted}`],
      ["rejected", Object.entries(r.rejected).map(([k, v]) => `${k} ${v}`).join(", ") || "none"],
      ["duration (s)", f(r.duration, 2)], ["sample rate (Hz)", f(r.rate, 1)],
      ["crank angle RMSE, measured vs twin (deg)", f(r.crank_rmse_deg)],
      ["crank angle max error (deg)", f(r.crank_max_error_deg)],
      ["best time shift (ms)", f(r.time_shift * 1e3, 1)],
      ["RMSE at that shift (deg)", f(r.crank_rmse_shifted_deg)],
      ["peak fingertip force (N)", f(r.peak_fingertip_force, 2)],
      ...loops.map((k, i) => [`peak cuff force ${d.cuff_labels[i] || k} (N)`, f(r.peak_cuff_forces[k], 2)]),
    ];
    if (r.prediction_note) rows.push(["note", r.prediction_note]);
    const table = document.createElement("table");
    for (const [k, v] of rows) {
      const tr = table.insertRow();
      tr.insertCell().textContent = k;
      tr.insertCell().textContent = v;
    }
    $("rec-table").replaceChildren(table);
    Plotly.react("plot-rec", [
      { x: d.predicted.time, y: d.predicted.crank_angle_deg, name: "twin (predicted)", mode: "lines", line: { dash: "dash", color: "#999" } },
      { x: d.measured.time, y: d.measured.crank_angle_deg, name: "measured", mode: "lines", line: { color: "#2858c8" } },
    ], { title: { text: "Recorded session: crank angle" }, margin: LIVE_MARGIN, legend: { orientation: "h", y: -0.25 },
      xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "crank angle (deg)" } } }, LIVE_CFG);
    const head = `compared ${r.compared} samples`;
    $("rec-status").textContent = head + recordNote(d.record);
    if (d.record && d.record.recorded && d.record.measures_state === "pending") followRecord(d.record.session_record_id, $("rec-status"), head);
  } catch (e) {
    $("rec-error").textContent = e.message;
    $("rec-status").textContent = "";
  }
}

// ---------------------------------------------------------------- wiring
document.addEventListener("DOMContentLoaded", () => {
  $("live-form").addEventListener("submit", startReplay);
  $("live-ros-btn").addEventListener("click", startRos);
  $("live-stop-btn").addEventListener("click", stopLive);
  $("rec-form").addEventListener("submit", compareRecorded);
  let statusChecked = false;
  setInterval(() => {
    if (!state.user) return;                       // app.js signs in; start the feed after it
    for (const id of ["live-record", "rec-record"]) {  // read-only accounts replay, never record
      const box = $(id);
      if (box && box.disabled === liveMayRecord()) { box.disabled = !liveMayRecord(); if (box.disabled) box.checked = false; }
    }
    connectLive();
    if (!statusChecked) { statusChecked = true; liveStatus().catch((e) => console.warn("live status:", e.message)); }
    refreshLiveSims().catch((e) => console.warn("live overlay list:", e.message));
  }, 500);
  setInterval(flushLive, 100);
  setInterval(checkLiveWaiting, 250);
});
