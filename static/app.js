// exotwin planning page. Plain JS, no build step, no network beyond this server.
// Units shown to the user: degrees, mm, N, N·m, s (the API speaks the same units).
"use strict";

const API = "/api/v1";
const state = { csrf: null, user: null, patients: [], patient: null, plans: [], sims: [], sim: null, limits: {} };
const $ = (id) => document.getElementById(id);
const JOINT_COLORS = { mcp: "#1f77b4", pip: "#2ca02c", dip: "#d62728" };

class ApiError extends Error {
  constructor(status, detail) { super(formatDetail(detail)); this.status = status; this.detail = detail; }
}

function formatDetail(detail) {
  if (Array.isArray(detail)) {
    return detail.map((e) => `${(e.loc || []).filter((p) => p !== "body").join(".") || "input"}: ${e.msg}`).join("\n");
  }
  if (detail && typeof detail === "object") return detail.message || JSON.stringify(detail);
  return String(detail);
}

async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (state.csrf && method !== "GET") headers["X-CSRF-Token"] = state.csrf;
  const resp = await fetch(API + path, {
    method, headers, credentials: "same-origin", body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await resp.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (_) { data = { detail: text }; }
  if (!resp.ok) throw new ApiError(resp.status, data && data.detail !== undefined ? data.detail : resp.statusText);
  return data;
}

function num(id) {
  const v = $(id).value.trim();
  return v === "" ? null : Number(v);
}

// ---------------------------------------------------------------- sign in / out
async function showApp(session) {
  state.csrf = session.csrf_token;
  state.user = session.user;
  $("user-name").textContent = session.user.full_name || session.user.username;
  $("whoami").hidden = false;
  $("login-section").hidden = true;
  $("app-section").hidden = false;
  state.limits = await api("GET", "/utils/limits");
  $("limit-duration").textContent = state.limits.plan_duration_s_max;
  await Promise.all([loadPatients(), loadPlans()]);
  if (!$("segments").tBodies[0].rows.length) addSegment({ peak_torque_nm: 0.05, ramp_up_s: 2, hold_s: 3, ramp_down_s: 2, rest_s: 3 });
  drawTorquePreview();
  connectViewer();
}

async function login(ev) {
  ev.preventDefault();
  $("login-error").textContent = "";
  try {
    const tok = await api("POST", "/login", { username: $("username").value, password: $("password").value });
    $("password").value = "";
    state.csrf = tok.csrf_token;
    await showApp(await api("GET", "/login/session"));
  } catch (e) {
    $("login-error").textContent = e.status === 429 ? e.message : "Sign-in failed: " + e.message;
  }
}

async function logout() {
  try { await api("POST", "/logout"); } catch (_) { /* already signed out */ }
  location.reload();
}

// ---------------------------------------------------------------- patients
async function loadPatients(selectId) {
  const res = await api("GET", "/patients/");
  state.patients = res.data;
  const sel = $("patient-select");
  sel.innerHTML = '<option value="">— choose —</option>';
  for (const p of res.data) {
    const o = document.createElement("option");
    o.value = p.id;
    o.textContent = `${p.code} · ${p.side} ${p.finger} · HL ${p.hand_length_mm} mm · v${p.version}`;
    sel.appendChild(o);
  }
  if (selectId) { sel.value = selectId; await selectPatient(); }
}

function fillPatientForm(p) {
  $("p-id").value = p ? p.id : "";
  $("p-version").value = p ? p.version : "";
  $("p-code").value = p ? p.code : "";
  $("p-side").value = p ? p.side : "right";
  $("p-finger").value = p ? p.finger : "index";
  $("p-hand").value = p ? p.hand_length_mm : 185;
  const pl = p ? p.phalanx_lengths : {};
  $("p-l1").value = pl.proximal_mm ?? ""; $("p-l2").value = pl.middle_mm ?? ""; $("p-l3").value = pl.distal_mm ?? "";
  $("p-ashworth").value = p ? p.ashworth : "0";
  for (const j of ["mcp", "pip", "dip"]) {
    const r = p && p.rom[j];
    $(`p-${j}-min`).value = r ? r.min_deg : ""; $(`p-${j}-max`).value = r ? r.max_deg : "";
  }
  const lim = p ? p.limits : { max_fingertip_force_n: 10, max_cuff_force_n: 15, max_crank_speed_deg_s: 90 };
  $("p-fmax").value = lim.max_fingertip_force_n; $("p-cmax").value = lim.max_cuff_force_n; $("p-vmax").value = lim.max_crank_speed_deg_s;
  $("p-notes").value = p && p.notes ? p.notes : "";
  $("p-cuff").value = p ? p.device.cuff_offset_mm : 0;
  $("p-crank").value = p ? p.device.crank_reference_offset_deg : 0;
}

function patientFromForm() {
  const rom = {};
  for (const j of ["mcp", "pip", "dip"]) {
    const lo = num(`p-${j}-min`), hi = num(`p-${j}-max`);
    rom[j] = lo === null && hi === null ? null : { min_deg: lo, max_deg: hi };
  }
  return {
    code: $("p-code").value.trim(),
    side: $("p-side").value,
    finger: $("p-finger").value,
    hand_length_mm: num("p-hand"),
    phalanx_lengths: { proximal_mm: num("p-l1"), middle_mm: num("p-l2"), distal_mm: num("p-l3") },
    ashworth: $("p-ashworth").value,
    rom,
    limits: { max_fingertip_force_n: num("p-fmax"), max_cuff_force_n: num("p-cmax"), max_crank_speed_deg_s: num("p-vmax") },
    notes: $("p-notes").value.trim() || null,
    device: { cuff_offset_mm: num("p-cuff") ?? 0, crank_reference_offset_deg: num("p-crank") ?? 0 },
  };
}

// While a patient is saved or (re)loaded the form is read-only, so nothing typed meanwhile
// is silently overwritten when the stored profile arrives.
function setPatientFormBusy(busy) {
  const form = $("patient-form");
  form.setAttribute("aria-busy", busy ? "true" : "false");
  form.querySelectorAll("input, select, textarea, button").forEach((el) => { el.disabled = busy; });
}

async function savePatient(ev) {
  ev.preventDefault();
  $("patient-error").textContent = "";
  const data = patientFromForm();
  setPatientFormBusy(true);
  try {
    let p;
    if ($("p-id").value) {
      p = await api("PATCH", `/patients/${$("p-id").value}`, { version: Number($("p-version").value), changes: data });
    } else {
      p = await api("POST", "/patients/", data);
    }
    await loadPatients(p.id);
  } catch (e) {
    $("patient-error").textContent = (e.status === 409 ? "Conflict: " : "") + e.message;
  } finally {
    setPatientFormBusy(false);
  }
}

async function selectPatient() {
  const id = $("patient-select").value;
  state.patient = null;
  $("patient-info").textContent = "";
  if (!id) { fillPatientForm(null); return; }
  setPatientFormBusy(true);
  let p;
  try {
    p = await api("GET", `/patients/${id}`);
    state.patient = p;
    fillPatientForm(p);
  } finally {
    setPatientFormBusy(false);
  }
  const [l1, l2, l3] = p.phalanx_lengths_used_mm;
  $("patient-info").textContent =
    `Phalanges used ${l1.toFixed(1)} / ${l2.toFixed(1)} / ${l3.toFixed(1)} mm · Ashworth ${p.ashworth} · version ${p.version}` +
    (p.warnings.length ? " · " + p.warnings.join("; ") : "");
  await loadSims();
  api("POST", `/patients/${id}/view`).catch((e) => console.warn("3D view:", e.message));
}

// ---------------------------------------------------------------- plans
function addSegment(s) {
  const tr = document.createElement("tr");
  const f = (name, v, step, min, max) =>
    `<td><input data-k="${name}" type="number" step="${step}" min="${min}" max="${max}" value="${v}" required></td>`;
  tr.innerHTML = f("peak_torque_nm", s.peak_torque_nm, 0.01, -1, 1) + f("ramp_up_s", s.ramp_up_s, 0.1, 0, 30) +
    f("hold_s", s.hold_s, 0.1, 0, 30) + f("ramp_down_s", s.ramp_down_s, 0.1, 0, 30) + f("rest_s", s.rest_s ?? 0, 0.1, 0, 30) +
    '<td><button type="button" class="del-seg" title="remove">×</button></td>';
  tr.querySelector(".del-seg").addEventListener("click", () => { tr.remove(); drawTorquePreview(); });
  tr.querySelectorAll("input").forEach((i) => i.addEventListener("input", drawTorquePreview));
  $("segments").tBodies[0].appendChild(tr);
}

function planFromForm() {
  const segments = [...$("segments").tBodies[0].rows].map((tr) => {
    const s = {};
    tr.querySelectorAll("input").forEach((i) => { s[i.dataset.k] = Number(i.value); });
    return s;
  });
  const kind = $("contact-kind").value;
  let contact = { kind: "free" };
  if (kind === "elastic") contact = { kind, size_mm: num("c-size"), stiffness_n_per_mm: num("c-stiff"), contact_crank_angle_deg: num("c-angle") };
  if (kind === "isometric") contact = { kind, crank_angle_deg: num("c-iso-angle"), stiffness_n_per_mm: num("c-iso-stiff") };
  return { name: $("plan-name").value.trim(), segments, repetitions: num("plan-reps"), contact };
}

function fillPlanForm(p) {
  $("plan-name").value = p.name;
  $("segments").tBodies[0].innerHTML = "";
  p.segments.forEach(addSegment);
  $("plan-reps").value = p.repetitions;
  $("contact-kind").value = p.contact.kind;
  if (p.contact.kind === "elastic") { $("c-size").value = p.contact.size_mm; $("c-stiff").value = p.contact.stiffness_n_per_mm; $("c-angle").value = p.contact.contact_crank_angle_deg; }
  if (p.contact.kind === "isometric") { $("c-iso-angle").value = p.contact.crank_angle_deg; $("c-iso-stiff").value = p.contact.stiffness_n_per_mm; }
  contactChanged();
  drawTorquePreview();
}

function contactChanged() {
  const k = $("contact-kind").value;
  $("contact-elastic").hidden = k !== "elastic";
  $("contact-isometric").hidden = k !== "isometric";
}

async function loadPlans(selectId) {
  const res = await api("GET", "/plans/");
  state.plans = res.data;
  const sel = $("plan-select");
  sel.innerHTML = '<option value="">— new plan —</option>';
  for (const p of res.data) {
    const o = document.createElement("option");
    o.value = p.id; o.textContent = `${p.name} · ${p.duration_s} s · ${p.contact.kind} · v${p.version}`;
    sel.appendChild(o);
  }
  if (selectId) sel.value = String(selectId);
}

async function savePlan() {
  $("plan-error").textContent = "";
  const body = planFromForm();
  const id = $("plan-select").value;
  let plan;
  if (id) {
    const cur = state.plans.find((p) => String(p.id) === id);
    plan = await api("PATCH", `/plans/${id}`, { ...body, version: cur.version });
  } else {
    plan = await api("POST", "/plans/", body);
  }
  await loadPlans(plan.id);
  return plan;
}

function torqueProfile(plan) {
  const t = [0], tau = [0];
  let t0 = 0;
  for (let r = 0; r < (plan.repetitions || 1); r++) {
    for (const s of plan.segments) {
      t0 += s.ramp_up_s; t.push(t0); tau.push(s.peak_torque_nm);
      t0 += s.hold_s; t.push(t0); tau.push(s.peak_torque_nm);
      t0 += s.ramp_down_s; t.push(t0); tau.push(0);
      t0 += s.rest_s || 0; t.push(t0); tau.push(0);
    }
  }
  return { t, tau, duration: t0 };
}

function drawTorquePreview() {
  const plan = planFromForm();
  const { t, tau, duration } = torqueProfile(plan);
  $("plan-duration").textContent = duration.toFixed(1);
  if (!window.Plotly) return;
  Plotly.react("plot-torque", [{ x: t, y: tau, mode: "lines", name: "motor torque", line: { shape: "linear" } }], {
    title: { text: "Torque profile (plan)" }, margin: { t: 36, l: 60, r: 10, b: 40 },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "crank torque (N·m)" } },
  }, { displaylogo: false, responsive: true });
}

// ---------------------------------------------------------------- simulations
async function run() {
  $("run-error").textContent = "";
  if (!state.patient) { $("run-error").textContent = "Choose or create a patient first."; return; }
  $("run-btn").disabled = true;
  $("run-status").textContent = "Saving plan…";
  try {
    const plan = await savePlan();
    $("run-status").textContent = "Simulating…";
    const t0 = performance.now();
    const sim = await api("POST", "/simulations/", { patient_id: state.patient.id, plan_id: plan.id });
    $("run-status").textContent = `Simulation #${sim.id}: ${sim.duration_s} s simulated in ${sim.compute_ms.toFixed(0)} ms (round trip ${(performance.now() - t0).toFixed(0)} ms)`;
    showSim(sim);
    await loadSims();
    api("POST", `/simulations/${sim.id}/view`).catch((e) => console.warn("3D view:", e.message));
  } catch (e) {
    $("run-error").textContent = e.message;
  } finally {
    $("run-btn").disabled = false;
  }
}

function showSim(sim) {
  state.sim = sim;
  const r = sim.result, s = r.series;
  $("downloads").hidden = false;
  $("csv-link").href = `${API}/simulations/${sim.id}/csv`;
  $("report-link").href = `${API}/simulations/${sim.id}/report.png`;
  const ul = $("warnings");
  ul.innerHTML = "";
  if (!sim.warnings.length) { const li = document.createElement("li"); li.className = "ok"; li.textContent = "Within the patient's ROM and force/speed limits."; ul.appendChild(li); }
  for (const w of sim.warnings) { const li = document.createElement("li"); li.textContent = w.message; ul.appendChild(li); }
  $("ranges").textContent = "Predicted ranges: " + Object.entries(r.joint_ranges_deg).map(([j, v]) =>
    `${j.toUpperCase()} ${v.min.toFixed(0)}–${v.max.toFixed(0)}° (ROM ${r.patient_rom_deg[j].min}–${r.patient_rom_deg[j].max}°)`).join(" · ");
  const cfg = { displaylogo: false, responsive: true };
  const m = { t: 36, l: 60, r: 10, b: 44 };
  const fam = r.force_angle_map;
  Plotly.react("plot-force-angle", [
    { x: fam.crank_angle_deg, y: fam.fingertip_force_n, mode: "markers", name: "fingertip force", type: "scatter",
      marker: { size: 5, color: fam.crank_velocity_deg_s, colorscale: "Viridis", showscale: true,
        colorbar: { title: { text: "crank velocity (deg/s)" } } } },
    { x: fam.crank_angle_deg, y: fam.cuff_force_n, mode: "markers", name: "largest cuff force", type: "scatter",
      marker: { size: 5, symbol: "triangle-up", color: fam.crank_velocity_deg_s, colorscale: "Viridis", showscale: false } },
  ], { title: { text: "Force–angle map" }, margin: m, legend: { orientation: "h", y: -0.2 },
    xaxis: { title: { text: "crank angle (deg)" } }, yaxis: { title: { text: "force (N)" } } }, cfg);
  const forces = [{ x: s.time_s, y: s.fingertip_force_n, name: "fingertip", mode: "lines" }];
  for (const [name, ys] of Object.entries(s.cuff_force_n)) forces.push({ x: s.time_s, y: ys, name: `cuff ${name}`, mode: "lines" });
  forces.push({ x: s.time_s, y: s.motor_torque_nm, name: "motor torque (N·m)", mode: "lines", yaxis: "y2", line: { dash: "dot", color: "#888" } });
  Plotly.react("plot-forces", forces, { title: { text: "Forces vs time" }, margin: { ...m, r: 60 },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "force (N)" } },
    yaxis2: { title: { text: "torque (N·m)" }, overlaying: "y", side: "right" }, legend: { orientation: "h", y: -0.2 } }, cfg);
  const joints = [];
  const t0 = s.time_s[0], t1 = s.time_s[s.time_s.length - 1];
  for (const [j, ys] of Object.entries(s.joint_angles_deg)) {
    const rom = r.patient_rom_deg[j];
    joints.push({ x: [t0, t1, t1, t0, t0], y: [rom.min, rom.min, rom.max, rom.max, rom.min], fill: "toself", mode: "lines",
      line: { width: 0 }, fillcolor: JOINT_COLORS[j] + "22", name: `${j.toUpperCase()} ROM`, hoverinfo: "skip" });
    joints.push({ x: s.time_s, y: ys, name: j.toUpperCase(), mode: "lines", line: { color: JOINT_COLORS[j] } });
  }
  Plotly.react("plot-joints", joints, { title: { text: "Joint angles vs time (band: patient ROM)" }, margin: m,
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "flexion (deg)" } }, legend: { orientation: "h", y: -0.2 } }, cfg);
}

async function loadSims() {
  if (!state.patient) return;
  const res = await api("GET", `/simulations/?patient_id=${encodeURIComponent(state.patient.id)}`);
  state.sims = res.data;
  for (const id of ["cmp-a", "cmp-b"]) {
    const sel = $(id), prev = sel.value;
    sel.innerHTML = "";
    for (const s of res.data) {
      const plan = state.plans.find((p) => p.id === s.plan_id);
      const o = document.createElement("option");
      o.value = s.id; o.textContent = `#${s.id} · ${plan ? plan.name : "plan " + s.plan_id} v${s.plan_version} · ${new Date(s.created_at).toLocaleTimeString()}`;
      sel.appendChild(o);
    }
    if (prev) sel.value = prev;
  }
  if (res.data.length > 1 && !$("cmp-b").dataset.touched) $("cmp-b").selectedIndex = 1;
}

async function compare() {
  const [a, b] = await Promise.all([api("GET", `/simulations/${$("cmp-a").value}`), api("GET", `/simulations/${$("cmp-b").value}`)]);
  const rows = [["", `A #${a.id}`, `B #${b.id}`],
    ["peak fingertip force (N)", a.summary.peak_fingertip_force_n.toFixed(2), b.summary.peak_fingertip_force_n.toFixed(2)],
    ["peak cuff force (N)", a.summary.peak_cuff_force_n.toFixed(2), b.summary.peak_cuff_force_n.toFixed(2)],
    ["peak crank speed (deg/s)", a.summary.peak_crank_speed_deg_s.toFixed(1), b.summary.peak_crank_speed_deg_s.toFixed(1)],
    ["warnings", a.warnings.length, b.warnings.length]];
  $("cmp-table").innerHTML = "<table>" + rows.map((r) => "<tr>" + r.map((c) => `<td>${c}</td>`).join("") + "</tr>").join("") + "</table>";
  const cfg = { displaylogo: false, responsive: true };
  Plotly.react("plot-cmp-force", [a, b].map((s, i) => ({ x: s.result.force_angle_map.crank_angle_deg, y: s.result.force_angle_map.fingertip_force_n,
    mode: "lines", name: `${i ? "B" : "A"} #${s.id}` })), { title: { text: "Fingertip force vs crank angle" },
    xaxis: { title: { text: "crank angle (deg)" } }, yaxis: { title: { text: "force (N)" } } }, cfg);
  const traces = [];
  [a, b].forEach((s, i) => {
    for (const [j, ys] of Object.entries(s.result.series.joint_angles_deg)) {
      traces.push({ x: s.result.series.time_s, y: ys, mode: "lines", name: `${i ? "B" : "A"} ${j.toUpperCase()}`,
        line: { color: JOINT_COLORS[j], dash: i ? "dash" : "solid" } });
    }
  });
  Plotly.react("plot-cmp-joints", traces, { title: { text: "Joint angles vs time" },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "flexion (deg)" } } }, cfg);
}

// ---------------------------------------------------------------- 3D view
async function connectViewer() {
  try {
    const v = await api("GET", "/utils/viewer");
    if (!v.enabled) { $("viewer-status").textContent = "(disabled)"; return; }
    const src = v.access_url || v.url; // with the 3D view's secret (it refuses requests without)
    if ($("viewer-frame").getAttribute("src") !== src) $("viewer-frame").src = src;
    $("viewer-status").textContent = `(${v.url})`;
  } catch (e) {
    $("viewer-status").textContent = "(unavailable)";
  }
}

// ---------------------------------------------------------------- wiring
document.addEventListener("DOMContentLoaded", async () => {
  $("login-form").addEventListener("submit", login);
  $("logout-btn").addEventListener("click", logout);
  $("patient-select").addEventListener("change", selectPatient);
  $("patient-form").addEventListener("submit", savePatient);
  $("patient-new-btn").addEventListener("click", () => { $("patient-select").value = ""; state.patient = null; fillPatientForm(null); });
  $("plan-select").addEventListener("change", () => {
    const p = state.plans.find((x) => String(x.id) === $("plan-select").value);
    if (p) fillPlanForm(p);
  });
  $("plan-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    try { await savePlan(); } catch (e) { $("plan-error").textContent = e.message; }
  });
  $("add-segment").addEventListener("click", () => { addSegment({ peak_torque_nm: 0.1, ramp_up_s: 1, hold_s: 1, ramp_down_s: 1, rest_s: 0 }); drawTorquePreview(); });
  $("contact-kind").addEventListener("change", contactChanged);
  $("plan-reps").addEventListener("input", drawTorquePreview);
  $("run-btn").addEventListener("click", run);
  $("cmp-b").addEventListener("change", () => { $("cmp-b").dataset.touched = "1"; });
  $("cmp-btn").addEventListener("click", () => compare().catch((e) => { $("cmp-table").textContent = e.message; }));
  const status = await api("GET", "/login/status");
  if (status.signed_in) await showApp(status.session);
});
