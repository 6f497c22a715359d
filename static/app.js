// exotwin planning page. Plain JS, no build step, no network beyond this server.
// Units shown to the user: degrees, mm, N, s (N·m only in the advanced torque editor);
// the API speaks the same units. Plans are stated as goals by default (POST /plans/goal).
"use strict";

const API = "/api/v1";
const state = { csrf: null, user: null, patients: [], patient: null, plans: [], sims: [], sim: null, limits: {}, goalRun: null, viewer: false, jointMap: null };
const $ = (id) => document.getElementById(id);
const JOINT_COLORS = { mcp: "#1f77b4", pip: "#2ca02c", dip: "#d62728" };
const JOINT_LABEL = { mcp: "MCP", pip: "PIP", dip: "DIP" };
const PLOT_CFG = { displaylogo: false, responsive: true, displayModeBar: false };

class ApiError extends Error {
  constructor(status, detail) { super(formatDetail(detail)); this.status = status; this.detail = detail; }
}

// ---------------------------------------------------------------- numbers and words
/** Text made safe for innerHTML. */
function escText(value) {
  return String(value).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

/** A number for people: at most `digits` decimals, no float noise ("3.5326000000000004" → "3.53"). */
function fmt(x, digits = 1) {
  if (x === null || x === undefined || !Number.isFinite(Number(x))) return "–";
  return String(Number(Number(x).toFixed(digits)));
}

const UNIT_WORDS = { deg: "°", "deg/s": "°/s" };
const unitText = (u) => UNIT_WORDS[u] ?? u ?? "";
const withUnit = (v, u, d = 1) => { const t = unitText(u); return t === "°" ? `${fmt(v, d)}°` : `${fmt(v, d)} ${t}`.trim(); };

/** A pydantic message in plain words, with the field's unit. */
function plainMessage(msg, unit) {
  const u = unit ? (unit === "°" ? "°" : " " + unit) : "";
  let m = /less than or equal to (-?[\d.e+-]+)/.exec(msg);
  if (m) return `at most ${fmt(Number(m[1]), 3)}${u}`;
  m = /greater than or equal to (-?[\d.e+-]+)/.exec(msg);
  if (m) return `at least ${fmt(Number(m[1]), 3)}${u}`;
  m = /less than (-?[\d.e+-]+)/.exec(msg);
  if (m) return `below ${fmt(Number(m[1]), 3)}${u}`;
  m = /greater than (-?[\d.e+-]+)/.exec(msg);
  if (m) return `above ${fmt(Number(m[1]), 3)}${u}`;
  if (/valid number|valid integer|Input should be a finite/.test(msg)) return "enter a number";
  if (/Field required/.test(msg)) return "required";
  return msg.replace(/^Value error, /, "");
}

/** Fallback text of an API error (used where no field matches). */
function formatDetail(detail) {
  if (Array.isArray(detail)) {
    return detail.map((e) => {
      const loc = (e.loc || []).filter((p) => p !== "body" && p !== "changes");
      const where = loc.map((p) => (typeof p === "number" ? `segment ${p + 1}` : String(p).replace(/_/g, " "))).join(" · ");
      return `${where || "input"}: ${plainMessage(e.msg || "", "")}`;
    }).join("\n");
  }
  if (detail && typeof detail === "object") return detail.message || JSON.stringify(detail);
  return String(detail);
}

async function api(method, path, body, signal) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (state.csrf && method !== "GET") headers["X-CSRF-Token"] = state.csrf;
  const resp = await fetch(API + path, {
    method, headers, credentials: "same-origin", body: body === undefined ? undefined : JSON.stringify(body), signal,
  });
  const text = await resp.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (_) { data = { detail: text }; }
  if (!resp.ok) throw new ApiError(resp.status, data && data.detail !== undefined ? data.detail : resp.statusText);
  return data;
}

// ---------------------------------------------------------------- field errors
/** The label a person reads for a field (data-label, aria-label, or its <label>'s text). */
function fieldLabel(el) {
  if (el.dataset.label) return el.dataset.label;
  if (el.getAttribute("aria-label")) return el.getAttribute("aria-label");
  const lab = el.closest("label");
  return lab ? lab.firstChild.textContent.trim() : el.id;
}

let fieldSeq = 0;
/** The row of messages under a segment-table row (created on demand). */
function rowMessages(tr) {
  let next = tr.nextElementSibling;
  if (!next || !next.classList.contains("row-msg")) {
    next = document.createElement("tr");
    next.className = "row-msg";
    next.innerHTML = `<td colspan="${tr.cells.length}"></td>`;
    tr.insertAdjacentElement("afterend", next);
  }
  return next.cells[0];
}

function errorSlot(el) {
  const id = (el.id || (el.id = "f" + ++fieldSeq)) + "-err";
  let slot = document.getElementById(id);
  if (!slot) {
    slot = document.createElement("span");
    slot.id = id; slot.className = "field-error";
    const tr = el.closest("table.seg-table tbody tr");
    if (tr) rowMessages(tr).appendChild(slot);
    else (el.closest("label") || el).insertAdjacentElement("afterend", slot);
  }
  return slot;
}

/** Segment rows of a table body (without the message rows). */
const segRows = (tbody) => [...tbody.rows].filter((r) => !r.classList.contains("row-msg"));

function setFieldError(el, text) {
  const slot = errorSlot(el);
  slot.textContent = text;
  el.setAttribute("aria-invalid", "true");
  const described = new Set((el.getAttribute("aria-describedby") || "").split(" ").filter(Boolean));
  described.add(slot.id);
  el.setAttribute("aria-describedby", [...described].join(" "));
}

function clearFieldErrors(scope) {
  scope.querySelectorAll("[aria-invalid=true]").forEach((el) => el.removeAttribute("aria-invalid"));
  scope.querySelectorAll(".field-error").forEach((s) => { s.textContent = ""; });
}

/** The number in a field, or `null` when blank and optional; records an error (never a silent 0). */
function readNumber(el, errors, { required = false, integer = false } = {}) {
  const raw = el.value.trim();
  const unit = el.dataset.unit || "";
  const u = unit === "°" ? "°" : unit ? " " + unit : "";
  const fail = (why) => { errors.push([el, `${fieldLabel(el)}: ${why}`]); return undefined; };
  if (el.validity && el.validity.badInput) return fail("enter a number");
  if (raw === "") return required ? fail("enter a number (required)") : null;
  const v = Number(raw);
  if (!Number.isFinite(v)) return fail("enter a number");
  if (integer && !Number.isInteger(v)) return fail("enter a whole number");
  if (el.min !== "" && v < Number(el.min)) return fail(`at least ${el.min}${u}`);
  if (el.max !== "" && v > Number(el.max)) return fail(`at most ${el.max}${u}`);
  return v;
}

function showErrors(errors, summaryId) {
  for (const [el, text] of errors) setFieldError(el, text);
  if (summaryId) {
    $(summaryId).textContent = errors.length === 1 ? errors[0][1] : `${errors.length} fields need attention:\n` + errors.map((e) => e[1]).join("\n");
  }
  if (errors.length) errors[0][0].focus();
}

function num(id) {  // optional numeric field (blank → null); used by analysis.js
  const v = $(id).value.trim();
  return v === "" ? null : Number(v);
}

// API `loc` → the field it names on this page
const PATIENT_FIELDS = {
  code: "p-code", side: "p-side", finger: "p-finger", hand_length_mm: "p-hand", ashworth: "p-ashworth", notes: "p-notes",
  "phalanx_lengths.proximal_mm": "p-l1", "phalanx_lengths.middle_mm": "p-l2", "phalanx_lengths.distal_mm": "p-l3",
  "limits.max_fingertip_force_n": "p-fmax", "limits.max_cuff_force_n": "p-cmax", "limits.max_crank_speed_deg_s": "p-vmax",
  "device.cuff_offset_mm": "p-cuff", "device.crank_reference_offset_deg": "p-crank",
};
const CONTACT_FIELDS = {
  size_mm: "c-size", contact_crank_angle_deg: "c-angle", crank_angle_deg: "c-iso-angle", kind: "contact-kind",
};
const GOAL_VALUE_FIELDS = new Set(["angle_deg", "percent_rom", "force_n", "joint", "kind"]);

function fieldFor(loc) {
  const path = (loc || []).filter((p) => p !== "body" && p !== "changes");
  const key = path.join(".");
  if (PATIENT_FIELDS[key]) return $(PATIENT_FIELDS[key]);
  if (path[0] === "rom" && path[1]) return $(`p-${path[1]}-${path[2] === "max_deg" ? "max" : "min"}`);
  if (path[0] === "name") return $("plan-name");
  if (path[0] === "repetitions") return $("plan-reps");
  if (path[0] === "speed_cap_deg_s") return $("goal-speed");
  if (path[0] === "plan_id") return $("plan-select");
  if (path[0] === "contact") {
    const f = path[path.length - 1];
    if (f === "stiffness_n_per_mm") return $("c-stiff");
    return CONTACT_FIELDS[f] ? $(CONTACT_FIELDS[f]) : $("contact-kind");
  }
  if ((path[0] === "segments" || path[0] === "goals") && typeof path[1] === "number") {
    const body = path[0] === "segments" ? "segments" : "goals";
    const row = segRows($(body).tBodies[0])[path[1]];
    if (!row) return null;
    let f = path[path.length - 1];
    if (body === "goals" && GOAL_VALUE_FIELDS.has(f)) f = "value";
    return row.querySelector(`[data-k="${f}"]`) || row.querySelector("input");
  }
  return null;
}

/** Shows a 422's items beside their fields ("Segment 1 · peak torque: at most 1 N·m"). */
function showApiErrors(e, summaryId) {
  if (!Array.isArray(e.detail)) { $(summaryId).textContent = (e.status === 409 ? "Conflict: " : "") + e.message; return; }
  const errors = [];
  const loose = [];
  for (const item of e.detail) {
    const el = fieldFor(item.loc);
    const text = item.type === "infeasible" ? infeasibleText(item) : plainMessage(item.msg || "", el ? el.dataset.unit : "");
    if (el) errors.push([el, `${fieldLabel(el)}: ${text}`]);
    else loose.push(formatDetail([item]));
  }
  showErrors(errors, null);
  $(summaryId).textContent = [...errors.map((x) => x[1]), ...loose].join("\n");
}

const BINDING_WORDS = {
  max_fingertip_force: "the patient's fingertip-force limit", max_cuff_force: "the patient's cuff-force limit",
  max_crank_speed: "the movement-speed limit", max_motor_torque: "the motor's torque limit",
  device_range: "the reach of the fitted device", contact: "the contact (a force needs an object or an isometric hold)",
  snap_through: "an unstable point of the linkage",
};

function bindingWords(b) {
  if (b && b.startsWith("rom:")) return `the patient's passive ${JOINT_LABEL[b.slice(4)] || b.slice(4)} ROM`;
  return BINDING_WORDS[b] || String(b).replace(/_/g, " ");
}

function infeasibleText(item) {
  const c = item.ctx || {};
  const nums = c.limit !== null && c.limit !== undefined
    ? ` (${c.value !== null && c.value !== undefined ? `needs ${withUnit(c.value, c.unit)}, ` : ""}limit ${withUnit(c.limit, c.unit)})` : "";
  const why = item.msg ? item.msg.charAt(0).toUpperCase() + item.msg.slice(1) : "";
  return `not reachable — binding limit: ${bindingWords(c.binding)}${nums}. ${why}`;
}

// ---------------------------------------------------------------- sign in / out
async function showApp(session) {
  state.csrf = session.csrf_token;
  state.user = session.user;
  $("user-name").textContent = session.user.full_name || session.user.username;
  $("whoami").hidden = false;
  $("login-section").hidden = true;
  $("app-section").hidden = false;
  $("app-heading").focus();
  state.limits = await api("GET", "/utils/limits");
  $("limit-duration").textContent = fmt(state.limits.plan_duration_s_max, 0);
  await Promise.all([loadPatients(), loadPlans()]);
  if (!segRows($("goals").tBodies[0]).length) addGoal({ target: "pip", value: 60, ramp_s: 2, hold_s: 3, release_s: 2, rest_s: 2 });
  if (!segRows($("segments").tBodies[0]).length) addSegment({ peak_torque_nm: 0.05, ramp_up_s: 2, hold_s: 3, ramp_down_s: 2, rest_s: 3 });
  modeChanged();
  await connectViewer();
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

/** A server without users shows the first-run form (or, off this machine, the command). */
async function firstRun() {
  const setup = await api("GET", "/setup/status");
  if (!setup.needs_admin) return;
  $("login-section").hidden = true;
  $("setup-section").hidden = false;
  $("setup-form").hidden = !setup.here;
  $("setup-command").textContent = (setup.here ? "Or, in a terminal on the server: " :
    "Accounts can be created from this page only on the server's own machine. In a terminal on the server: ") + setup.command;
  if (setup.here) $("setup-username").focus();
}

async function createFirstAdmin(ev) {
  ev.preventDefault();
  $("setup-error").textContent = "";
  if ($("setup-password").value !== $("setup-password2").value) { $("setup-error").textContent = "The two passwords differ."; return; }
  const username = $("setup-username").value.trim();
  try {
    const body = { username, password: $("setup-password").value };
    if ($("setup-fullname").value.trim()) body.full_name = $("setup-fullname").value.trim();
    await api("POST", "/setup/admin", body);
    const tok = await api("POST", "/login", { username, password: $("setup-password").value });
    $("setup-password").value = ""; $("setup-password2").value = "";
    state.csrf = tok.csrf_token;
    $("setup-section").hidden = true;
    await showApp(await api("GET", "/login/session"));
  } catch (e) {
    $("setup-error").textContent = e.message;
    if (e.status === 409) { $("setup-section").hidden = true; $("login-section").hidden = false; }
  }
}

async function logout() {
  try { await api("POST", "/logout"); } catch (_) { /* already signed out */ }
  location.reload();
}

// ---------------------------------------------------------------- patients
const showArchivedPatients = () => $("patient-show-archived").checked;

async function loadPatients(selectId) {
  const res = await api("GET", showArchivedPatients() ? "/patients/?archived=true" : "/patients/");
  state.patients = res.data;
  const sel = $("patient-select");
  sel.innerHTML = '<option value="">— choose —</option>';
  for (const p of res.data) {
    const o = document.createElement("option");
    o.value = p.id;
    o.textContent = `${p.code} · ${p.side} ${p.finger} · HL ${fmt(p.hand_length_mm)} mm · v${p.version}`;
    sel.appendChild(o);
  }
  if (selectId) { sel.value = selectId; await selectPatient(); }
  updateArchiveButton();
}

function updateArchiveButton() {
  const btn = $("patient-archive-btn");
  btn.hidden = !$("patient-select").value;
  btn.textContent = showArchivedPatients() ? "Restore patient" : "Archive patient";
}

// Archive (hide from the list; owner or admin) or restore the chosen patient.
async function archivePatient() {
  const id = $("patient-select").value;
  $("patient-archive-error").textContent = "";
  if (!id) return;
  const restore = showArchivedPatients();
  try {
    await api("POST", `/patients/${encodeURIComponent(id)}/${restore ? "restore" : "archive"}`);
  } catch (e) {
    $("patient-archive-error").textContent = e.message;
    return;
  }
  state.patient = null; fillPatientForm(null);
  await loadPatients();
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
  clearFieldErrors($("patient-form"));
}

function patientFromForm(errors) {
  const rd = (id, opt) => readNumber($(id), errors, opt);
  const rom = {};
  for (const j of ["mcp", "pip", "dip"]) {
    const lo = rd(`p-${j}-min`), hi = rd(`p-${j}-max`);
    if ((lo === null) !== (hi === null)) {
      errors.push([$(lo === null ? `p-${j}-min` : `p-${j}-max`), `${JOINT_LABEL[j]} ROM: give both min and max, or leave both blank`]);
    }
    rom[j] = lo === null && hi === null ? null : { min_deg: lo, max_deg: hi };
  }
  if (!$("p-code").value.trim()) errors.push([$("p-code"), "Clinic code: required"]);
  return {
    code: $("p-code").value.trim(),
    side: $("p-side").value,
    finger: $("p-finger").value,
    hand_length_mm: rd("p-hand", { required: true }),
    phalanx_lengths: { proximal_mm: rd("p-l1"), middle_mm: rd("p-l2"), distal_mm: rd("p-l3") },
    ashworth: $("p-ashworth").value,
    rom,
    limits: { max_fingertip_force_n: rd("p-fmax", { required: true }), max_cuff_force_n: rd("p-cmax", { required: true }),
      max_crank_speed_deg_s: rd("p-vmax", { required: true }) },
    notes: $("p-notes").value.trim() || null,
    device: { cuff_offset_mm: rd("p-cuff") ?? 0, crank_reference_offset_deg: rd("p-crank") ?? 0 },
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
  $("patient-error").textContent = ""; $("patient-ok").textContent = "";
  clearFieldErrors($("patient-form"));
  const errors = [];
  const data = patientFromForm(errors);
  if (errors.length) { showErrors(errors, "patient-error"); return; }
  setPatientFormBusy(true);
  let p;
  try {
    if ($("p-id").value) {
      p = await api("PATCH", `/patients/${$("p-id").value}`, { version: Number($("p-version").value), changes: data });
    } else {
      p = await api("POST", "/patients/", data);
    }
  } catch (e) {
    setPatientFormBusy(false);
    showApiErrors(e, "patient-error");
    if (e.status === 409 && e.detail && e.detail.current_version) {
      // keep the user's edit in the form; saving again applies it over the stored version
      $("p-version").value = e.detail.current_version;
      $("patient-error").textContent += ` Press “Save patient” again to apply your edit over version ${e.detail.current_version}.`;
    }
    return;
  }
  setPatientFormBusy(false);
  await loadPatients(p.id);
  $("patient-ok").textContent = `Saved patient ${p.code} (version ${p.version}).`;
}

async function selectPatient() {
  const id = $("patient-select").value;
  state.patient = null;
  $("patient-info").textContent = "";
  for (const e of ["run-error", "id-error", "inv-error", "unc-error"]) if ($(e)) $(e).textContent = "";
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
    `Phalanges used ${fmt(l1)} / ${fmt(l2)} / ${fmt(l3)} mm · Ashworth ${p.ashworth} · version ${p.version}` +
    ` · limits: fingertip ${fmt(p.limits.max_fingertip_force_n)} N, cuff ${fmt(p.limits.max_cuff_force_n)} N, ` +
    `speed ${fmt(p.limits.max_crank_speed_deg_s, 0)}°/s` +
    (p.warnings.length ? " · " + p.warnings.join("; ") : "");
  await Promise.all([loadSims(), loadJointMap(id)]);
  if (state.viewer) api("POST", `/patients/${id}/view`).catch((e) => console.warn("3D view:", e.message));
}

// ---------------------------------------------------------------- plan editors
const mode = () => ($("mode-torque").checked ? "torque" : "goal");

function modeChanged() {
  const torque = mode() === "torque";
  $("goal-editor").hidden = torque;
  $("torque-editor").hidden = !torque;
  $("plan-save").hidden = !torque;
  $("run-btn").textContent = torque ? "Run plan for patient" : "Plan and simulate";
  document.querySelectorAll(".advanced-only, .torque-only").forEach((o) => { o.hidden = !torque; });
  document.querySelectorAll(".goal-only").forEach((o) => { o.hidden = torque; });
  if (!torque) syncPipFromCrank();
  if (!torque && $("fam-joint").value === "crank") $("fam-joint").value = "pip";
  $("plan-error").textContent = "";
  drawTorquePreview();
}

const GOAL_TARGETS = {
  pip: { text: "PIP flexion (°)", unit: "°", min: -60, max: 130, step: 1 },
  mcp: { text: "MCP flexion (°)", unit: "°", min: -60, max: 130, step: 1 },
  dip: { text: "DIP flexion (°)", unit: "°", min: -60, max: 130, step: 1 },
  flex: { text: "Whole finger (% of ROM)", unit: "%", min: 0, max: 100, step: 1 },
  force: { text: "Fingertip force (N)", unit: "N", min: 0.1, max: 40, step: 0.1 },
};
const GOAL_TIMES = [["ramp_s", "reach in", 0.3, 8], ["hold_s", "hold", 0.2, 30], ["release_s", "release", 0.3, 30], ["rest_s", "rest", 0, 30]];

function renumber(tbody, kind) {
  const heads = [...tbody.parentElement.tHead.rows[0].cells].map((th) => th.textContent.trim());
  segRows(tbody).forEach((tr, i) => {
    [...tr.cells].forEach((td, k) => { if (k > 0 && heads[k] && heads[k] !== "Remove") td.dataset.th = heads[k]; });
    tr.cells[0].textContent = String(i + 1);
    tr.querySelectorAll("[data-k]").forEach((el) => {
      const base = el.dataset.base;
      el.dataset.label = `Segment ${i + 1} · ${base}`;
      el.setAttribute("aria-label", `Segment ${i + 1} · ${base}${el.dataset.unit ? ` (${el.dataset.unit})` : ""}`);
    });
    const del = tr.querySelector(".del-seg");
    if (del) del.setAttribute("aria-label", `Remove ${kind} segment ${i + 1}`);
  });
}

function removeRow(tr) {
  const next = tr.nextElementSibling;
  if (next && next.classList.contains("row-msg")) next.remove();
  tr.remove();
}

function cell(tr, html) { const td = document.createElement("td"); td.innerHTML = html; tr.appendChild(td); return td; }

function numInput(k, base, v, step, min, max, unit) {
  return `<input data-k="${k}" data-base="${base}" data-unit="${unit}" type="number" step="${step}" min="${min}" max="${max}" value="${v ?? ""}" required>`;
}

function addGoal(g) {
  const tbody = $("goals").tBodies[0];
  const tr = document.createElement("tr");
  cell(tr, "");
  const opts = Object.entries(GOAL_TARGETS).map(([k, t]) => `<option value="${k}"${k === g.target ? " selected" : ""}>${t.text}</option>`).join("");
  cell(tr, `<select data-k="target" data-base="target">${opts}</select>`);
  const t = GOAL_TARGETS[g.target] || GOAL_TARGETS.pip;
  const vcell = cell(tr, numInput("value", "target value", g.value, t.step, t.min, t.max, t.unit) + '<span class="goal-result" aria-live="polite"></span>');
  for (const [k, base, min, max] of GOAL_TIMES) cell(tr, numInput(k, base, g[k], 0.1, min, max, "s"));
  cell(tr, '<button type="button" class="del-seg">×</button>');
  const sel = tr.querySelector("select"), val = vcell.querySelector("input");
  sel.addEventListener("change", () => {
    const tt = GOAL_TARGETS[sel.value];
    Object.assign(val, { min: tt.min, max: tt.max, step: tt.step });
    val.dataset.unit = tt.unit;
    renumber(tbody, "goal");
    planEdited();
  });
  tr.querySelector(".del-seg").addEventListener("click", () => {
    if (segRows(tbody).length > 1) { removeRow(tr); renumber(tbody, "goal"); planEdited(); }
  });
  tr.querySelectorAll("input").forEach((i) => i.addEventListener("input", planEdited));
  tbody.appendChild(tr);
  renumber(tbody, "goal");
}

function addSegment(s) {
  const tbody = $("segments").tBodies[0];
  const tr = document.createElement("tr");
  cell(tr, "");
  cell(tr, numInput("peak_torque_nm", "peak torque", s.peak_torque_nm, 0.01, -1, 1, "N·m"));
  cell(tr, numInput("ramp_up_s", "ramp up", s.ramp_up_s, 0.1, 0, 30, "s"));
  cell(tr, numInput("hold_s", "hold", s.hold_s, 0.1, 0, 30, "s"));
  cell(tr, numInput("ramp_down_s", "ramp down", s.ramp_down_s, 0.1, 0, 30, "s"));
  cell(tr, numInput("rest_s", "rest", s.rest_s ?? 0, 0.1, 0, 30, "s"));
  cell(tr, '<button type="button" class="del-seg">×</button>');
  tr.querySelector(".del-seg").addEventListener("click", () => {
    if (segRows(tbody).length > 1) { removeRow(tr); renumber(tbody, "torque"); planEdited(); }
  });
  tr.querySelectorAll("input").forEach((i) => i.addEventListener("input", planEdited));
  tbody.appendChild(tr);
  renumber(tbody, "torque");
}

function planEdited() {
  $("plan-error").textContent = ""; $("plan-ok").textContent = ""; $("run-error").textContent = "";
  $("goal-derived").textContent = "";
  document.querySelectorAll("#goals .goal-result").forEach((x) => { x.textContent = ""; x.className = "goal-result"; });
  drawTorquePreview();
}

// ---- device positions in finger terms: PIP flexion ↔ crank angle along the fitted device
/** Crank angle (°) where the PIP first reaches `pip` (°) moving up from rest, or null. */
function crankForPip(pip) {
  const m = state.jointMap;
  if (!m) return null;
  const c = m.crank_angle_deg, p = m.joint_angles_deg.pip;
  let k0 = c.findIndex((x) => x >= m.rest_crank_angle_deg);
  if (k0 < 0) k0 = 0;
  for (const dir of [1, -1]) {  // flexion side first, then the extension side
    for (let k = k0; k + dir >= 0 && k + dir < c.length; k += dir) {
      const a = p[k], b = p[k + dir];
      if ((a - pip) * (b - pip) <= 0 && a !== b) return c[k] + (c[k + dir] - c[k]) * (pip - a) / (b - a);
    }
  }
  return null;
}

function pipForCrank(crank) {
  const m = state.jointMap;
  if (!m) return null;
  const c = m.crank_angle_deg, p = m.joint_angles_deg.pip;
  for (let k = 0; k + 1 < c.length; k++) {
    if (c[k] <= crank && crank <= c[k + 1]) return p[k] + (p[k + 1] - p[k]) * (crank - c[k]) / (c[k + 1] - c[k]);
  }
  return null;
}

function syncPipFromCrank() {
  for (const [pipId, crankId] of [["c-touch-pip", "c-angle"], ["c-hold-pip", "c-iso-angle"]]) {
    const v = pipForCrank(Number($(crankId).value));
    if (v !== null) $(pipId).value = fmt(v, 0);
  }
}

/** In goal mode the object / hold position is given as a PIP angle: convert it to the crank angle. */
function pipToCrankField(pipId, crankId, errors) {
  const pip = readNumber($(pipId), errors, { required: true });
  if (pip === undefined || pip === null) return;
  const crank = crankForPip(pip);
  const p = state.jointMap ? state.jointMap.joint_angles_deg.pip : [];
  if (crank === null) {
    errors.push([$(pipId), `${fieldLabel($(pipId))}: ${state.jointMap ? `the fitted device moves the PIP only between ` +
      `${fmt(Math.min(...p), 0)}° and ${fmt(Math.max(...p), 0)}°` : "choose the patient first"}`]);
    return;
  }
  $(crankId).value = fmt(Math.min(110, Math.max(-30, crank)), 2);
}

async function loadJointMap(patientId) {
  state.jointMap = null;
  try {
    state.jointMap = await api("GET", `/plans/goal/joint-map?patient_id=${encodeURIComponent(patientId)}`);
    if (mode() === "goal") syncPipFromCrank();
  } catch (e) { console.warn("joint map:", e.message); }
}

function contactFromForm(errors) {
  const kind = $("contact-kind").value;
  const rd = (id) => readNumber($(id), errors, { required: true });
  if (mode() === "goal" && kind === "elastic") pipToCrankField("c-touch-pip", "c-angle", errors);
  if (mode() === "goal" && kind === "isometric") pipToCrankField("c-hold-pip", "c-iso-angle", errors);
  if (kind === "elastic") return { kind, size_mm: rd("c-size"), stiffness_n_per_mm: rd("c-stiff"), contact_crank_angle_deg: rd("c-angle") };
  if (kind === "isometric") return { kind, crank_angle_deg: rd("c-iso-angle") };
  return { kind: "free" };
}

/** The torque editor's plan; `errors` collects every empty / non-numeric / out-of-range field. */
function planFromForm(errors = []) {
  const segments = segRows($("segments").tBodies[0]).map((tr) => {
    const s = {};
    tr.querySelectorAll("input[data-k]").forEach((i) => { s[i.dataset.k] = readNumber(i, errors, { required: true }); });
    return s;
  });
  const name = $("plan-name").value.trim();
  if (!name) errors.push([$("plan-name"), "Plan name: required"]);
  return { name, segments, repetitions: readNumber($("plan-reps"), errors, { required: true, integer: true }), contact: contactFromForm(errors) };
}

/** The goal editor's goals (API shape). */
function goalsFromForm(errors = []) {
  return segRows($("goals").tBodies[0]).map((tr) => {
    const target = tr.querySelector("[data-k=target]").value;
    const value = readNumber(tr.querySelector("[data-k=value]"), errors, { required: true });
    const g = {};
    for (const [k] of GOAL_TIMES) g[k] = readNumber(tr.querySelector(`[data-k=${k}]`), errors, { required: true });
    if (target === "flex") return { kind: "finger_flexion", percent_rom: value, ...g };
    if (target === "force") return { kind: "fingertip_force", force_n: value, ...g };
    return { kind: "joint_angle", joint: target, angle_deg: value, ...g };
  });
}

const GOAL_NOTE = /(\d+)\. (?:(MCP|PIP|DIP) to (-?[\d.]+)°|finger flexion to ([\d.]+) % of ROM|fingertip force ([\d.]+) N) in ([\d.]+) s, hold ([\d.]+) s, release ([\d.]+) s, rest ([\d.]+) s/g;

/** Goals back from a goal plan's notes ("Planned by goal: 1. PIP to 60° in 2 s, …"), or null. */
function goalsFromNotes(notes) {
  if (!notes || !notes.startsWith("Planned by goal:")) return null;
  const out = [];
  for (const m of notes.matchAll(GOAL_NOTE)) {
    const target = m[2] ? m[2].toLowerCase() : m[4] !== undefined ? "flex" : "force";
    const value = Number(m[3] ?? m[4] ?? m[5]);
    out.push({ target, value, ramp_s: Number(m[6]), hold_s: Number(m[7]), release_s: Number(m[8]), rest_s: Number(m[9]) });
  }
  return out.length ? out : null;
}

function fillPlanForm(p) {
  $("plan-name").value = p.name;
  $("segments").tBodies[0].innerHTML = "";
  p.segments.forEach(addSegment);
  const goals = goalsFromNotes(p.notes);
  if (goals) {
    $("goals").tBodies[0].innerHTML = "";
    goals.forEach(addGoal);
  }
  $(goals ? "mode-goal" : "mode-torque").checked = true;
  $("plan-reps").value = p.repetitions;
  $("contact-kind").value = p.contact.kind;
  if (p.contact.kind === "elastic") { $("c-size").value = p.contact.size_mm; $("c-stiff").value = p.contact.stiffness_n_per_mm; $("c-angle").value = p.contact.contact_crank_angle_deg; }
  if (p.contact.kind === "isometric") { $("c-iso-angle").value = p.contact.crank_angle_deg; }
  clearFieldErrors($("plan-form"));
  contactChanged();
  modeChanged();
}

function contactChanged() {
  const k = $("contact-kind").value;
  $("contact-elastic").hidden = k !== "elastic";
  $("contact-isometric").hidden = k !== "isometric";
}

async function loadPlans(selectId) {
  const [res, archived] = await Promise.all([api("GET", "/plans/"), api("GET", "/plans/?archived=true")]);
  state.plans = res.data;
  showArchived(archived.data);
  const sel = $("plan-select");
  sel.innerHTML = '<option value="">— new plan —</option>';
  const kinds = { free: "free motion", elastic: "elastic object", isometric: "isometric hold" };
  for (const p of res.data) {
    const o = document.createElement("option");
    const by = goalsFromNotes(p.notes) ? "by goal" : "torque";
    o.value = p.id; o.textContent = `${p.name} · ${fmt(p.duration_s)} s · ${kinds[p.contact.kind] || p.contact.kind} · ${by} · v${p.version}`;
    sel.appendChild(o);
  }
  if (selectId) sel.value = String(selectId);
  planSelected();
}

/** The archive button follows the selected plan (owner or admin may archive). */
function planSelected() {
  const p = state.plans.find((x) => String(x.id) === $("plan-select").value);
  const mine = p && state.user && (p.owner_id === state.user.id || state.user.role === "admin");
  $("plan-archive").hidden = !mine;
}

function showArchived(plans) {
  const ul = $("archived-list");
  ul.innerHTML = "";
  $("plan-archived-count").textContent = String(plans.length);
  for (const p of plans) {
    const li = document.createElement("li");
    const b = document.createElement("button");
    b.type = "button"; b.textContent = "Restore"; b.setAttribute("aria-label", `Restore plan “${p.name}”`);
    b.addEventListener("click", () => archivePlan(p, false));
    li.append(`${p.name} · v${p.version} · ${fmt(p.duration_s, 2)} s `, b);
    ul.appendChild(li);
  }
}

async function archivePlan(p, archive = true) {
  $("plan-error").textContent = ""; $("plan-ok").textContent = "";
  if (!p) return;
  try {
    await api("POST", `/plans/${p.id}/${archive ? "archive" : "restore"}`);
  } catch (e) { showApiErrors(e, "plan-error"); return; }
  await loadPlans(archive ? null : p.id);
  if (!archive) fillPlanForm(state.plans.find((x) => x.id === p.id));
  $("plan-ok").textContent = archive
    ? `Archived plan “${p.name}”: its runs are kept; restore it from “Archived plans”.`
    : `Restored plan “${p.name}”.`;
}

/** After a 409, keep the user's edit and rebase on the stored version (saving again reapplies it). */
async function keepEditAfterConflict(e, errorId) {
  if (e.status !== 409) return;
  const id = $("plan-select").value;
  await loadPlans(id || null);
  const cur = state.plans.find((p) => String(p.id) === id);
  if (cur) $(errorId).textContent += ` Your edit is still in the editor: press the button again to apply it over version ${cur.version}.`;
}

async function savePlan() {
  $("plan-error").textContent = ""; $("plan-ok").textContent = "";
  clearFieldErrors($("plan-form"));
  const errors = [];
  const body = planFromForm(errors);
  if (errors.length) { showErrors(errors, "plan-error"); return null; }
  const id = $("plan-select").value;
  let plan;
  try {
    if (id) {
      const cur = state.plans.find((p) => String(p.id) === id);
      plan = await api("PATCH", `/plans/${id}`, { ...body, version: cur.version });
    } else {
      plan = await api("POST", "/plans/", body);
    }
  } catch (e) {
    showApiErrors(e, "plan-error");
    await keepEditAfterConflict(e, "plan-error");
    return null;
  }
  const before = id ? state.plans.find((p) => String(p.id) === id) : null;
  await loadPlans(plan.id);
  $("plan-ok").textContent = before && before.version === plan.version
    ? `Plan “${plan.name}” unchanged (version ${plan.version}).`
    : `Saved plan “${plan.name}” (version ${plan.version}).`;
  return plan;
}

function torqueProfile(plan) {
  const t = [0], tau = [0];
  let t0 = 0;
  for (let r = 0; r < (plan.repetitions || 1); r++) {
    for (const s of plan.segments) {
      t0 += s.ramp_up_s || 0; t.push(t0); tau.push(s.peak_torque_nm || 0);
      t0 += s.hold_s || 0; t.push(t0); tau.push(s.peak_torque_nm || 0);
      t0 += s.ramp_down_s || 0; t.push(t0); tau.push(0);
      t0 += s.rest_s || 0; t.push(t0); tau.push(0);
    }
  }
  return { t, tau, duration: t0 };
}

function goalDuration() {
  const g = goalsFromForm([]);
  const reps = Number($("plan-reps").value) || 1;
  return reps * g.reduce((a, x) => a + (x.ramp_s || 0) + (x.hold_s || 0) + (x.release_s || 0) + (x.rest_s || 0), 0);
}

function drawTorquePreview() {
  if (mode() === "goal") {
    $("plan-duration").textContent = fmt(goalDuration());
    const derived = state.goalRun ? state.goalRun.plan : null;
    if (!window.Plotly) return;
    if (!derived) {
      Plotly.purge("plot-torque");
      $("plot-torque-summary").textContent = "The motor assistance is derived from the goals when you plan and simulate.";
      return;
    }
    drawProfile(derived, `Motor assistance derived for run #${state.goalRun.simulation.id}`);
    return;
  }
  const plan = planFromForm([]);
  $("plan-duration").textContent = fmt(torqueProfile(plan).duration);
  if (window.Plotly) drawProfile(plan, "Torque profile (plan)");
}

function drawProfile(plan, title) {
  const { t, tau, duration } = torqueProfile(plan);
  Plotly.react("plot-torque", [{ x: t, y: tau, mode: "lines", name: "motor torque", line: { shape: "linear" } }], {
    title: { text: title }, margin: { t: 36, l: 60, r: 10, b: 40 },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "motor torque (N·m, + = flexion)" } },
  }, PLOT_CFG);
  const peak = tau.reduce((a, b) => (Math.abs(b) > Math.abs(a) ? b : a), 0);
  $("plot-torque-summary").textContent = `${title}: ${plan.segments.length} segment(s) over ${fmt(duration)} s, peak ${fmt(peak, 4)} N·m ` +
    `(${peak >= 0 ? "flexion" : "extension"}).`;
}

// ---------------------------------------------------------------- run
async function run() {
  state.uncToken = (state.uncToken || 0) + 1;  // a new run makes the running check stale
  if (state.uncAbort) state.uncAbort.abort();  // and frees its connection (the server skips it)
  $("run-error").textContent = ""; $("plan-error").textContent = ""; $("plan-ok").textContent = "";
  clearFieldErrors($("plan-form"));
  if (!state.patient) { $("run-error").textContent = "Choose or create a patient first (1 · Patient)."; return; }
  return mode() === "goal" ? runGoals() : runTorque();
}

async function runTorque() {
  const errors = [];
  planFromForm(errors);
  if (errors.length) { showErrors(errors, "run-error"); return; }
  $("run-btn").disabled = true;
  $("run-status").textContent = "Saving plan…";
  try {
    const plan = await savePlan();
    if (!plan) { $("run-status").textContent = ""; $("run-error").textContent = $("plan-error").textContent; return; }
    $("run-status").textContent = "Simulating…";
    const t0 = performance.now();
    const sim = await api("POST", "/simulations/", { patient_id: state.patient.id, plan_id: plan.id });
    state.goalRun = null;
    runStatus(sim, performance.now() - t0);
    showSim(sim);
    reconcile(sim);
    await loadSims();
    if (state.viewer) api("POST", `/simulations/${sim.id}/view`).catch((e) => console.warn("3D view:", e.message));
  } catch (e) {
    $("run-status").textContent = "";
    showApiErrors(e, "run-error");
  } finally {
    $("run-btn").disabled = false;
  }
}

function runStatus(sim, roundTripMs) {
  const planned = sim.summary.planned_duration_s ?? sim.duration_s;
  $("run-status").textContent = `Simulation #${sim.id}: ${fmt(sim.duration_s)} s of ${fmt(planned)} s simulated in ` +
    `${fmt(sim.compute_ms, 0)} ms (round trip ${fmt(roundTripMs, 0)} ms)`;
}

async function runGoals() {
  const errors = [];
  const goals = goalsFromForm(errors);
  const repetitions = readNumber($("plan-reps"), errors, { required: true, integer: true });
  const speed = readNumber($("goal-speed"), errors);
  const contact = contactFromForm(errors);
  const name = $("plan-name").value.trim();
  if (!name) errors.push([$("plan-name"), "Plan name: required"]);
  if (errors.length) { showErrors(errors, "run-error"); return; }
  document.querySelectorAll("#goals .goal-result").forEach((s) => { s.textContent = ""; s.className = "goal-result"; });
  const body = { patient_id: state.patient.id, name, goals, repetitions, contact };
  if (speed !== null) body.speed_cap_deg_s = speed;
  const id = $("plan-select").value;
  const cur = id && state.plans.find((p) => String(p.id) === id);
  if (cur && goalsFromNotes(cur.notes)) { body.plan_id = cur.id; body.plan_version = cur.version; }
  state.goalBody = { ...body, plan_id: undefined, plan_version: undefined };
  $("run-btn").disabled = true;
  $("run-status").textContent = "Finding the motor assistance for the goals and simulating…";
  try {
    const t0 = performance.now();
    const res = await api("POST", "/plans/goal", body);
    state.goalRun = res;
    showDerived(res);
    showSim(res.simulation);
    reconcile(res.simulation);
    drawTorquePreview();
    runStatus(res.simulation, performance.now() - t0);
    $("plan-ok").textContent = cur && cur.version === res.plan.version
      ? `Plan “${res.plan.name}” unchanged (version ${res.plan.version}); this is a new run of it.`
      : `Saved plan “${res.plan.name}” (version ${res.plan.version}).`;
    await Promise.all([loadPlans(res.plan.id), loadSims()]);  // lists after the plots
    if (state.viewer) api("POST", `/simulations/${res.simulation.id}/view`).catch((e) => console.warn("3D view:", e.message));
  } catch (e) {
    $("run-status").textContent = "";
    showApiErrors(e, "run-error");
    await keepEditAfterConflict(e, "run-error");
  } finally {
    $("run-btn").disabled = false;
  }
}

function goalUnit(g) { return g.unit === "deg" ? "°" : ` ${g.unit}`; }

function showDerived(res) {
  const rows = segRows($("goals").tBodies[0]);
  const lines = res.goals.map((g, i) => {
    const s = g.segment;
    const what = g.percent_rom !== null && g.percent_rom !== undefined
      ? `finger ${fmt(g.percent_rom, 0)} % of ROM (≈ ${JOINT_LABEL[g.joint]} ${fmt(g.target)}°)`
      : g.joint ? `${JOINT_LABEL[g.joint]} ${fmt(g.target)}°` : `fingertip ${fmt(g.target, 2)} N`;
    const got = g.achieved === null ? "not reached: the run stopped first" : `reached ${fmt(g.achieved, g.unit === "N" ? 2 : 1)}${goalUnit(g)}`;
    const slot = rows[i] && rows[i].querySelector(".goal-result");
    if (slot) {
      slot.textContent = g.achieved === null ? "not reached" : `→ ${fmt(g.achieved, g.unit === "N" ? 2 : 1)}${goalUnit(g)}`;
      slot.className = "goal-result" + (g.achieved !== null ? " ok" : "");
    }
    return `Segment ${i + 1}: ${what} — motor assistance ${fmt(s.peak_torque_nm, 4)} N·m (${s.peak_torque_nm >= 0 ? "flexion" : "extension"}), ` +
      `reach ${fmt(s.ramp_up_s)} s, hold ${fmt(s.hold_s)} s, release ${fmt(s.ramp_down_s)} s → ${got}` +
      (g.adjustments.length ? ` (${g.adjustments.join("; ")})` : "");
  });
  $("goal-derived").textContent = lines.join("\n");
}

// ---------------------------------------------------------------- reconciled verdict
const RISK_WORDS = {
  max_fingertip_force: "exceed the fingertip-force limit", max_cuff_force: "exceed the cuff-force limit",
  max_crank_speed: "exceed the movement-speed limit", end_stop: "drive the device into its end stop",
};
const riskWords = (code) => (code.startsWith("rom:") ? `exceed the ${JOINT_LABEL[code.slice(4)] || code.slice(4)} ROM` : RISK_WORDS[code] || code.replace(/_/g, " "));
const pctText = (p) => (p > 0 && p < 0.01 ? "< 1 %" : `${fmt(100 * p, p < 0.1 ? 1 : 0)} %`);
const bandMax = (band) => Math.max(...band.p95.filter((x) => x !== null));

/** The goals of the shown run stated on `joint` in degrees (indexes into the request's goals). */
function jointGoals(sim, joint) {
  const body = state.goalRun && state.goalRun.simulation.id === sim.id ? state.goalBody : null;
  if (!body) return null;
  const idx = body.goals.map((g, i) => (g.kind === "joint_angle" && g.joint === joint ? i : -1)).filter((i) => i >= 0);
  return idx.length ? { body, idx, target: Math.max(...idx.map((i) => body.goals[i].angle_deg)) } : null;
}

/** Degrees to lower a joint target so its 95th-percentile peak stays inside the ROM: the
 * spread of the peak over the rest angle scales with the excursion (a softer finger moves
 * further for the same assistance). An estimate, checked by running it (findLowering). */
function loweringEstimate(unc, joint, target, rest, romMax) {
  const p95 = bandMax(unc.joint_angles_deg[joint]);
  const ratio = Math.max(1, (p95 - rest) / Math.max(1, target - rest));
  const safe = rest + (romMax - rest) / ratio - 1;  // 1° more: the band's p95 is pointwise
  return Math.max(1, Math.ceil(target - safe));
}

/** Finds, by running them over the same uncertainty, how many degrees lower the goal must be
 * for the risk `code` (rom:<joint>) to drop under 5 %: {n, to, p} or null (not found / not a joint goal). */
async function findLowering(sim, unc, code, body0, token, signal) {
  const joint = code.slice(4), goals = jointGoals(sim, joint);
  if (!goals) return null;
  const rom = sim.result.patient_rom_deg[joint], rest = sim.result.series.joint_angles_deg[joint][0];
  let n = loweringEstimate(unc, joint, goals.target, rest, rom.max);
  for (let k = 0; k < 4 && token === state.uncToken; k++) {
    if (goals.target - n <= rest + 1) return null;
    const body = JSON.parse(JSON.stringify(goals.body));
    for (const i of goals.idx) body.goals[i].angle_deg = Math.round(body.goals[i].angle_deg - n);
    const derived = await api("POST", "/plans/goal/derive", body, signal);
    const u = await api("POST", "/simulations/uncertainty", { ...body0, plan_id: undefined, segments: derived.segments,
      repetitions: body.repetitions, contact: body.contact }, signal);
    const p = u.exceedance[code] ? u.exceedance[code].probability : 0;
    if (p < 0.05) return { n, to: goals.target - n, p, samples: u.samples };
    n += loweringEstimate(u, joint, goals.target - n, rest, rom.max);
  }
  return null;
}

/** One verdict from the nominal run and the uncertainty run: {level: ok|caution|stop, text}. */
function verdictText(sim, unc) {
  const stops = sim.warnings.filter((w) => severity(w) === "stop").length + (sim.summary.termination && !sim.warnings.some((w) => w.code === "end_stop") ? 1 : 0);
  const nominal = sim.warnings.length || sim.summary.termination
    ? `outside the limits for the nominal patient (${sim.warnings.length || 1} warning(s) below)` : "within limits for the nominal patient";
  const risks = Object.entries(unc.exceedance).filter(([k, e]) => k !== "any" && e.probability >= 0.05).sort((a, b) => b[1].probability - a[1].probability);
  const spread = $("unc-source").value === "identified" ? "the identified parameter uncertainty"
    : `the stiffness and rest-angle uncertainty (σ ${fmt(num("unc-stiff"), 0)} %, ${fmt(num("unc-shift"), 0)}°)`;
  let rest;
  if (!risks.length) rest = `under 5 % chance to exceed any limit given ${spread} (${pctText(unc.exceedance.any.probability)} for any limit, ${unc.samples} samples)`;
  else rest = risks.map(([k, e], i) => `${pctText(e.probability)} chance to ${riskWords(k)}${i === 0 ? ` given ${spread}` : ""}`).join("; ") + ` (${unc.samples} samples)`;
  const level = stops ? "stop" : sim.warnings.length || risks.length ? "caution" : "ok";
  const top = risks.length && risks[0][0].startsWith("rom:") ? risks[0][0] : null;
  return { level, top, text: `${nominal.charAt(0).toUpperCase() + nominal.slice(1)}; ${rest}.` };
}

/** Delay before the uncertainty check of a run starts (ms). None: the check starts with the
 * plots, and a run (or check) that supersedes it aborts its request, which stops the server's
 * batch within one chunk of samples (app/planning.py Planner.run_background), so a therapist
 * clicking through plans costs at most a fraction of a check per click. */
const CHECK_GRACE_MS = 0;

/** The simulated duration of the plan a run ran (s). */
function plannedDuration(sim) { return sim.summary.planned_duration_s ?? sim.duration_s; }

/** Longest plan (s) the server checks at its smallest sample count (20). */
function maxCheckSeconds() {
  const steps = (state.limits && state.limits.uncertainty_sample_steps_max) || 6e6;
  return steps / 20 / 1000;
}

/** Samples of the automatic check: the field's (20–2000, default 500), capped at what the
 * server accepts for this plan's length (samples × 1 ms steps ≤ its published limit; a 20 s
 * plan gets 300), so the check is never refused for its size; null when even 20 do not fit. */
function checkSamples(sim) {
  const asked = Math.min(2000, Math.max(20, num("unc-samples") || 500));
  const limit = state.limits && state.limits.uncertainty_sample_steps_max;
  if (!limit) return asked;
  const steps = plannedDuration(sim) / 1e-3;  // the server's own count (1 ms steps)
  let samples = Math.min(asked, Math.floor(limit / steps));
  while (samples >= 20 && samples * steps > limit) samples -= 1;
  return samples >= 20 ? samples : null;
}

/** Runs the shown plan over the patient's uncertainty, with progress, then states one verdict. */
async function reconcile(sim) {
  const token = state.uncToken = (state.uncToken || 0) + 1;
  if (state.uncAbort) state.uncAbort.abort();
  const abort = state.uncAbort = new AbortController();
  const box = $("verdict-text"), bar = $("unc-progress");
  box.className = "verdict"; box.textContent = ""; bar.hidden = false;
  const samples = checkSamples(sim);
  if (samples === null) {
    box.className = "verdict caution"; bar.hidden = true;
    box.textContent = `The nominal run is shown; this ${fmt(plannedDuration(sim), 0)} s plan is too long to check over the patient's uncertainty here (at most ${fmt(maxCheckSeconds(), 0)} s at 20 samples): check a shorter part of it.`;
    return;
  }
  const t0 = performance.now();
  const tick = () => { if (token === state.uncToken) $("unc-progress-text").textContent = `Checking the plan over ${samples} samples of the patient's uncertainty… ${fmt((performance.now() - t0) / 1000, 1)} s`; };
  tick();
  const timer = setInterval(tick, 100);
  try {
    // no grace by default (CHECK_GRACE_MS): a superseded check is aborted here and stopped
    // on the server, so starting at once costs a click-through little
    if (CHECK_GRACE_MS > 0) await new Promise((resolve) => setTimeout(resolve, CHECK_GRACE_MS));
    if (token !== state.uncToken) return;
    const body = { patient_id: sim.patient_id, plan_id: sim.plan_id, samples, source: $("unc-source").value,
      stiffness_sd_pct: num("unc-stiff"), rest_shift_sd_deg: num("unc-shift") };
    const unc = await api("POST", "/simulations/uncertainty", body, abort.signal);
    if (token !== state.uncToken) return;
    const v = verdictText(sim, unc);
    box.className = `verdict ${v.level}`;
    box.textContent = v.text;
    box.dataset.ms = String(Math.round(performance.now() - t0));
    state.unc = { simId: sim.id, unc, verdict: v };
    const capped = unc.samples < Math.min(2000, Math.max(20, num("unc-samples") || 500)) ? ` (the most the server checks for a ${fmt(plannedDuration(sim), 0)} s plan)` : "";
    const checked = `Checked over ${unc.samples} samples${capped} in ${fmt((performance.now() - t0) / 1000, 1)} s.`;
    if (!v.top || !jointGoals(sim, v.top.slice(4))) { $("unc-progress-text").textContent = checked; return; }
    clearInterval(timer);
    const t1 = performance.now();
    const joint = JOINT_LABEL[v.top.slice(4)];
    const search = setInterval(() => { if (token === state.uncToken) $("unc-progress-text").textContent =
      `${checked} Finding how much lower the ${joint} target must be… ${fmt((performance.now() - t1) / 1000, 1)} s`; }, 100);
    try {
      const low = await findLowering(sim, unc, v.top, body, token, abort.signal);
      if (token !== state.uncToken) return;
      const tail = low ? ` Lowering the ${joint} target by ${low.n}° (to ${fmt(low.to, 0)}°) brings it under 5 % (checked: ${pctText(low.p)} over ${low.samples} samples).`
        : ` No lower ${joint} target that brings it under 5 % was found: reduce the goal or measure the patient's stiffness.`;
      box.textContent = v.text.replace(/\.$/, "") + " —" + tail.replace(/^ Lowering/, " lowering").replace(/^ No/, " no");
      state.unc.lowering = low;
    } finally {
      clearInterval(search);
    }
    $("unc-progress-text").textContent = `${checked} Lower target checked in ${fmt((performance.now() - t1) / 1000, 1)} s.`;
  } catch (e) {
    if (token !== state.uncToken) return;
    box.className = "verdict caution";
    box.textContent = `The nominal run is shown; the check over the uncertainty failed: ${e.message}`;
    $("unc-progress-text").textContent = "";
  } finally {
    clearInterval(timer);
    if (token === state.uncToken) bar.hidden = true;
  }
}

// ---------------------------------------------------------------- results
/** Severity of a warning: the result's own, else stop for end stops / limits, caution for a small ROM overshoot. */
function severity(w) {
  if (w.severity) return w.severity;
  if (w.code === "rom_exceeded") return Math.abs(w.value - w.limit) < 5 ? "caution" : "stop";
  return "stop";
}

/** When a limit is first passed and for how long, from the run's series: {onset, duration} (s) or null. */
function exceedance(w, sim) {
  const s = sim.result.series, t = s.time_s;
  let ys = null, over = null;
  if (w.code === "rom_exceeded" && s.joint_angles_deg[w.joint]) {
    ys = s.joint_angles_deg[w.joint];
    const rom = sim.result.patient_rom_deg[w.joint];
    over = w.value > rom.max ? (y) => y > rom.max + 0.5 : (y) => y < rom.min - 0.5;
  } else if (w.code === "fingertip_force_exceeded") { ys = s.fingertip_force_n; over = (y) => y > w.limit; }
  else if (w.code === "cuff_force_exceeded" && s.cuff_force_n[w.cuff]) { ys = s.cuff_force_n[w.cuff]; over = (y) => y > w.limit; }
  else if (w.code === "crank_speed_exceeded") { ys = s.crank_velocity_deg_s; over = (y) => Math.abs(y) > w.limit; }
  if (!ys) return null;
  let onset = null, duration = 0;
  for (let k = 0; k < ys.length; k++) {
    if (ys[k] === null || !over(ys[k])) continue;
    if (onset === null) onset = t[k];
    duration += k + 1 < t.length ? t[k + 1] - t[k] : 0;
  }
  return onset === null ? null : { onset, duration };
}

function warningText(w, sim) {
  const ex = exceedance(w, sim);
  const peak = w.time_s !== undefined ? ` (peak at ${fmt(w.time_s, 2)} s)` : "";
  const at = ex ? ` from ${fmt(ex.onset, 2)} s for ${fmt(ex.duration, 2)} s${peak}` : w.time_s !== undefined ? ` at ${fmt(w.time_s, 2)} s` : "";
  switch (w.code) {
    case "end_stop": {
      const planned = sim.summary.planned_duration_s ?? w.limit;
      return `Stopped at ${fmt(w.value)} s of ${fmt(planned)} s: the plan drives the device into its mechanical end stop ` +
        `(the run ends there; lower the target or the torque).`;
    }
    case "rom_exceeded": {
      const j = JOINT_LABEL[w.joint] || w.joint;
      const rom = sim.result.patient_rom_deg[w.joint];
      const over = Math.abs(w.value - w.limit);
      return `${j} reaches ${fmt(w.value)}°${at}, ${fmt(over)}° beyond the patient's passive ROM (${fmt(rom.min, 0)}–${fmt(rom.max, 0)}°).`;
    }
    case "fingertip_force_exceeded": return `Fingertip force reaches ${fmt(w.value, 2)} N${at}, above the patient's limit ${fmt(w.limit, 1)} N.`;
    case "cuff_force_exceeded": return `Cuff force on the ${w.cuff || "cuff"} reaches ${fmt(w.value, 2)} N${at}, above the patient's limit ${fmt(w.limit, 1)} N.`;
    case "crank_speed_exceeded": return `Movement speed reaches ${fmt(w.value, 0)}°/s${at}, above the patient's limit ${fmt(w.limit, 0)}°/s.`;
    default: return w.message.replace(/\[(-?[\d.]+), (-?[\d.]+)\] rad/g, (_, a, b) => `${fmt(a * 180 / Math.PI, 0)}° to ${fmt(b * 180 / Math.PI, 0)}°`);
  }
}

function showWarnings(sim) {
  const ul = $("warnings");
  ul.innerHTML = "";
  const items = sim.warnings.map((w) => ({ w, sev: severity(w) }));
  if (sim.summary.termination && !sim.warnings.some((w) => w.code === "end_stop")) {
    items.push({ w: { code: "end_stop", value: sim.duration_s, limit: sim.summary.planned_duration_s, message: "" }, sev: "stop" });
  }
  const rank = ({ w, sev }) => (w.code === "end_stop" ? 0 : sev === "stop" ? 1 : 2);  // end stop, stops, cautions
  items.sort((a, b) => rank(a) - rank(b));
  if (!items.length) {
    const li = document.createElement("li"); li.className = "ok";
    li.innerHTML = '<span class="sev">OK</span>';
    li.append("Within the patient's ROM and force/speed limits (nominal patient).");
    ul.appendChild(li);
  }
  for (const { w, sev } of items) {
    const li = document.createElement("li");
    li.className = sev;
    li.dataset.code = w.code;
    const badge = document.createElement("span");
    badge.className = "sev"; badge.textContent = sev === "stop" ? "STOP" : "CAUTION";
    li.append(badge, warningText(w, sim));
    ul.appendChild(li);
  }
}

function limitTrace(x0, x1, y, name, color, yaxis) {
  return { x: [x0, x1], y: [y, y], mode: "lines", name, line: { color, dash: "dash", width: 2 }, hoverinfo: "name+y", ...(yaxis ? { yaxis } : {}) };
}

const span = (xs) => { const v = xs.filter((x) => x !== null); return [Math.min(...v), Math.max(...v)]; };
const peakOf = (ys) => Math.max(...ys.filter((y) => y !== null));

function showSim(sim) {
  state.sim = sim;
  const r = sim.result, s = r.series, lim = r.limits || {};
  $("downloads").hidden = false;
  $("csv-link").href = `${API}/simulations/${sim.id}/csv`;
  $("report-link").href = `${API}/simulations/${sim.id}/report.png`;
  $("report-pdf-link").href = `${API}/simulations/${sim.id}/report.pdf`;
  showWarnings(sim);
  $("ranges").textContent = "Predicted ranges: " + Object.entries(r.joint_ranges_deg).map(([j, v]) =>
    `${JOINT_LABEL[j] || j} ${fmt(v.min, 0)}–${fmt(v.max, 0)}° (ROM ${fmt(r.patient_rom_deg[j].min, 0)}–${fmt(r.patient_rom_deg[j].max, 0)}°)`).join(" · ");
  drawForceAngle();
  drawForces(sim);
  drawJoints(sim);
}

function drawForceAngle() {
  const sim = state.sim;
  if (!sim || !window.Plotly) return;
  const r = sim.result, s = r.series, fam = r.force_angle_map, lim = r.limits || {};
  const choice = $("fam-joint").value;
  const crank = choice === "crank";
  const x = crank ? fam.crank_angle_deg : s.joint_angles_deg[choice];
  const xlabel = crank ? "motor crank angle (°)" : `${JOINT_LABEL[choice]} flexion (°)`;
  const [x0, x1] = span(x);
  const traces = [
    { x, y: fam.fingertip_force_n, mode: "markers", name: "fingertip force", type: "scatter",
      marker: { size: 5, color: fam.crank_velocity_deg_s, colorscale: "Viridis", showscale: true,
        colorbar: { title: { text: "speed (°/s)" } } } },
    { x, y: fam.cuff_force_n, mode: "markers", name: "largest cuff force", type: "scatter",
      marker: { size: 5, symbol: "triangle-up", color: fam.crank_velocity_deg_s, colorscale: "Viridis", showscale: false } },
  ];
  if (lim.max_fingertip_force_n !== undefined) traces.push(limitTrace(x0, x1, lim.max_fingertip_force_n, `fingertip force limit ${fmt(lim.max_fingertip_force_n)} N`, "#d62728"));
  if (lim.max_cuff_force_n !== undefined) traces.push(limitTrace(x0, x1, lim.max_cuff_force_n, `cuff force limit ${fmt(lim.max_cuff_force_n)} N`, "#9467bd"));
  Plotly.react("plot-force-angle", traces, { title: { text: `Force against ${crank ? "crank angle" : JOINT_LABEL[choice] + " flexion"}` },
    margin: { t: 36, l: 60, r: 10, b: 44 }, legend: { orientation: "h", y: -0.25 },
    xaxis: { title: { text: xlabel } }, yaxis: { title: { text: "force (N)" }, rangemode: "tozero" } }, PLOT_CFG);
  $("plot-force-angle-summary").textContent = `Force–angle map: fingertip force up to ${fmt(peakOf(fam.fingertip_force_n), 2)} N ` +
    `(limit ${fmt(lim.max_fingertip_force_n)} N) and largest cuff force up to ${fmt(peakOf(fam.cuff_force_n), 2)} N ` +
    `(limit ${fmt(lim.max_cuff_force_n)} N) over ${xlabel.replace(" (°)", "")} ${fmt(x0, 0)}–${fmt(x1, 0)}°.`;
}

function drawForces(sim) {
  if (!window.Plotly) return;
  const r = sim.result, s = r.series, lim = r.limits || {};
  const t0 = s.time_s[0], t1 = s.time_s[s.time_s.length - 1];
  const forces = [{ x: s.time_s, y: s.fingertip_force_n, name: "fingertip", mode: "lines", line: { color: "#ff7f0e" } }];
  const cuffColors = ["#8c564b", "#17becf", "#e377c2", "#7f7f7f"];
  Object.entries(s.cuff_force_n).forEach(([name, ys], i) => forces.push({ x: s.time_s, y: ys, name: `cuff ${name}`, mode: "lines", line: { color: cuffColors[i % 4] } }));
  if (lim.max_fingertip_force_n !== undefined) forces.push(limitTrace(t0, t1, lim.max_fingertip_force_n, `fingertip force limit ${fmt(lim.max_fingertip_force_n)} N`, "#d62728"));
  if (lim.max_cuff_force_n !== undefined) forces.push(limitTrace(t0, t1, lim.max_cuff_force_n, `cuff force limit ${fmt(lim.max_cuff_force_n)} N`, "#9467bd"));
  const layout = { title: { text: "Forces over time" }, margin: { t: 36, l: 60, r: 10, b: 44 },
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "force (N)" }, rangemode: "tozero" }, legend: { orientation: "h", y: -0.25 } };
  if (mode() === "torque") {
    forces.push({ x: s.time_s, y: s.motor_torque_nm, name: "motor torque (N·m)", mode: "lines", yaxis: "y2", line: { dash: "dot", color: "#888" } });
    layout.yaxis2 = { title: { text: "torque (N·m)" }, overlaying: "y", side: "right" };
    layout.margin.r = 60;
  }
  Plotly.react("plot-forces", forces, layout, PLOT_CFG);
  const cuffPeaks = Object.entries(s.cuff_force_n).map(([n, ys]) => `${n} ${fmt(peakOf(ys), 2)} N`).join(", ");
  const atRest = Math.max(0, ...Object.values(s.cuff_force_n).map((ys) => ys[0] ?? 0));
  const rest = atRest >= 0.05 && Math.abs(s.motor_torque_nm[0] ?? 0) < 1e-9
    ? ` At the start, with the motor off, the cuffs already carry up to ${fmt(atRest, 1)} N: the exoskeleton's weight and the ` +
      "finger's own passive stiffness press on them (this is real, not a motor force)." : "";
  $("plot-forces-summary").textContent = `Forces over ${fmt(t1)} s: fingertip peak ${fmt(peakOf(s.fingertip_force_n), 2)} N ` +
    `(limit ${fmt(lim.max_fingertip_force_n)} N); cuff peaks ${cuffPeaks} (limit ${fmt(lim.max_cuff_force_n)} N).` + rest;
}

/** Goal targets of the shown run, with their time windows: [{joint|null, value, unit, t0, t1}]. */
function goalTargets(sim) {
  const g = state.goalRun;
  if (!g || g.simulation.id !== sim.id) return [];
  const out = [];
  let t = 0;
  for (const x of g.goals) {
    const s = x.segment;
    out.push({ joint: x.joint, value: x.target, unit: x.unit, t0: t, t1: t + s.ramp_up_s + s.hold_s });
    t += s.ramp_up_s + s.hold_s + s.ramp_down_s + s.rest_s;
  }
  return out;
}

function drawJoints(sim) {
  const r = sim.result, s = r.series;
  const joints = Object.keys(s.joint_angles_deg);
  const t0 = s.time_s[0], t1 = s.time_s[s.time_s.length - 1];
  const targets = goalTargets(sim);
  const traces = [];
  const layout = { title: { text: "Joint angles over time (band: the patient's passive ROM)" }, margin: { t: 36, l: 60, r: 10, b: 44 },
    showlegend: true, legend: { orientation: "h", y: -0.12 }, xaxis: { title: { text: "time (s)" }, anchor: `y${joints.length > 1 ? joints.length : ""}` },
    annotations: [] };
  const n = joints.length, gap = 0.06, h = (1 - gap * (n - 1)) / n;
  joints.forEach((j, i) => {
    const ax = i === 0 ? "y" : `y${i + 1}`, key = i === 0 ? "yaxis" : `yaxis${i + 1}`;
    const top = 1 - i * (h + gap);
    layout[key] = { domain: [top - h, top], title: { text: `${JOINT_LABEL[j] || j} (°)` } };
    if (i > 0) layout[key].anchor = "x";
    const rom = r.patient_rom_deg[j];
    const c = JOINT_COLORS[j] || "#555555";
    traces.push({ x: [t0, t1, t1, t0, t0], y: [rom.min, rom.min, rom.max, rom.max, rom.min], fill: "toself", mode: "lines",
      line: { width: 1, color: c, dash: "dot" }, fillcolor: c + "26", name: `${JOINT_LABEL[j] || j} ROM`, yaxis: ax, hoverinfo: "skip",
      text: `${JOINT_LABEL[j]} ROM ${fmt(rom.min, 0)}–${fmt(rom.max, 0)}°` });
    traces.push({ x: s.time_s, y: s.joint_angles_deg[j], name: JOINT_LABEL[j] || j, mode: "lines", line: { color: c, width: 2 }, yaxis: ax });
    for (const g of targets.filter((x) => x.joint === j)) {
      traces.push({ x: [g.t0, g.t1], y: [g.value, g.value], mode: "lines+markers", name: `${JOINT_LABEL[j]} target ${fmt(g.value)}°`,
        line: { color: "#111111", dash: "dash", width: 2 }, marker: { symbol: "diamond", size: 7 }, yaxis: ax });
    }
    layout.annotations.push({ text: `${JOINT_LABEL[j]} ROM ${fmt(rom.min, 0)}–${fmt(rom.max, 0)}°`, xref: "paper", yref: "paper",
      x: 1, y: top, xanchor: "right", yanchor: "top", showarrow: false, font: { color: c, size: 11 } });
  });
  if (window.Plotly) {
    const width = $("plot-joints").clientWidth;
    if (width < 500) layout.annotations = [];
    Plotly.react("plot-joints", traces, layout, PLOT_CFG);
  }
  const parts = joints.map((j) => {
    const v = r.joint_ranges_deg[j], rom = r.patient_rom_deg[j];
    return `${JOINT_LABEL[j]} ${fmt(v.min, 0)}–${fmt(v.max, 0)}° (ROM ${fmt(rom.min, 0)}–${fmt(rom.max, 0)}°)`;
  });
  const tgt = targets.filter((g) => g.joint).map((g) => `${JOINT_LABEL[g.joint]} target ${fmt(g.value)}°`);
  $("plot-joints-summary").textContent = `Joint angles over ${fmt(t1)} s: ${parts.join("; ")}` + (tgt.length ? `; ${tgt.join(", ")}.` : ".");
  const rows = joints.map((j) => {
    const v = r.joint_ranges_deg[j], rom = r.patient_rom_deg[j];
    const tg = targets.filter((g) => g.joint === j).map((g) => `${fmt(g.value)}°`).join(", ") || "–";
    return `<tr><th scope="row">${JOINT_LABEL[j]}</th><td>${fmt(v.min)}</td><td>${fmt(v.max)}</td><td>${fmt(rom.min, 0)}–${fmt(rom.max, 0)}</td><td>${tg}</td></tr>`;
  }).join("");
  $("joints-table").innerHTML = `<table class="data"><caption class="visually-hidden">Predicted joint angles</caption><thead><tr><th scope="col">joint</th><th scope="col">min (°)</th><th scope="col">max (°)</th>` +
    `<th scope="col">passive ROM (°)</th><th scope="col">target</th></tr></thead><tbody>${rows}</tbody></table>`;
}

/** The label of the plan version a run ran (kept by the run: renaming the plan relabels nothing). */
function runLabel(s) {
  const p = s.summary && s.summary.plan;
  if (p) return `${p.name} · v${p.version} · ${fmt(p.duration_s, 2)} s`;
  return `plan ${s.plan_id} v${s.plan_version}`;
}

async function loadSims() {
  if (!state.patient) return;
  const res = await api("GET", `/simulations/?patient_id=${encodeURIComponent(state.patient.id)}`);
  state.sims = res.data;
  for (const id of ["cmp-a", "cmp-b"]) {
    const sel = $(id), prev = sel.value;
    sel.innerHTML = "";
    for (const s of res.data) {
      const o = document.createElement("option");
      o.value = s.id; o.textContent = `#${s.id} · ${runLabel(s)} · ${new Date(s.created_at).toLocaleTimeString()}`;
      sel.appendChild(o);
    }
    if (prev) sel.value = prev;
  }
  if (res.data.length > 1 && !$("cmp-b").dataset.touched) $("cmp-b").selectedIndex = 1;
}

const CONTACT_WORDS = { free: "nothing (free motion)", elastic: "an elastic object", isometric: "an isometric hold" };

/** A plan version's parameters in clinical words, one line per segment (goals when planned by goal). */
function planWords(p) {
  if (!p) return ["–"];
  const goals = p.notes && p.notes.startsWith("Planned by goal:")
    ? p.notes.slice("Planned by goal:".length).split(/;\s*(?=\d+\. )/).map((x) => x.trim()).filter(Boolean) : null;
  const lines = goals || p.segments.map((g, i) => `${i + 1}. motor ${fmt(g.peak_torque_nm, 3)} N·m (${g.peak_torque_nm >= 0 ? "flexion" : "extension"}), ` +
    `ramp ${fmt(g.ramp_up_s, 2)} s, hold ${fmt(g.hold_s, 2)} s, release ${fmt(g.ramp_down_s, 2)} s, rest ${fmt(g.rest_s, 2)} s`);
  const c = p.contact || { kind: "free" };
  const contact = c.kind === "elastic" ? `an elastic object ${fmt(c.size_mm, 0)} mm, ${fmt(c.stiffness_n_per_mm, 2)} N/mm`
    : CONTACT_WORDS[c.kind] || c.kind;
  return [...lines, `× ${p.repetitions} repetition(s), ${fmt(p.duration_s, 2)} s; the fingertip meets ${contact}`];
}

/** The comparison rows: [label, A cell, B cell] (cells are text; "\n" separates lines). */
function compareRows(a, b) {
  const cell = (f) => [f(a), f(b)];
  const range = (j) => (s) => { const v = s.result.joint_ranges_deg[j], rom = s.result.patient_rom_deg[j];
    return v ? `${fmt(v.min, 0)}–${fmt(v.max, 0)}° (ROM ${fmt(rom.min, 0)}–${fmt(rom.max, 0)}°)` : "–"; };
  const joints = [...new Set([...Object.keys(a.result.joint_ranges_deg), ...Object.keys(b.result.joint_ranges_deg)])];
  const cuffs = [...new Set([...Object.keys(a.result.series.cuff_force_n), ...Object.keys(b.result.series.cuff_force_n)])];
  const warn = (s) => s.warnings.length ? s.warnings.map((w) => `${severity(w) === "stop" ? "STOP" : "CAUTION"}: ${warningText(w, s)}`).join("\n") : "none (within limits)";
  return [
    ["plan (version run)", ...cell(runLabel)],
    ["parameters", ...cell((s) => planWords(s.summary.plan).join("\n"))],
    ["patient version", ...cell((s) => `v${s.patient_version}`)],
    ...joints.map((j) => [`${JOINT_LABEL[j] || j} range`, ...cell(range(j))]),
    ["peak fingertip force", ...cell((s) => `${fmt(s.summary.peak_fingertip_force_n, 2)} N (limit ${fmt((s.result.limits || {}).max_fingertip_force_n)} N)`)],
    ...cuffs.map((c) => [`peak cuff force, ${c}`, ...cell((s) => { const ys = s.result.series.cuff_force_n[c];
      return ys ? `${fmt(peakOf(ys), 2)} N (limit ${fmt((s.result.limits || {}).max_cuff_force_n)} N)` : "–"; })]),
    ["peak movement speed", ...cell((s) => `${fmt(s.summary.peak_crank_speed_deg_s, 0)}°/s`)],
    ["simulated", ...cell((s) => `${fmt(s.duration_s, 2)} s of ${fmt(s.summary.planned_duration_s ?? s.duration_s, 2)} s`)],
    ["warnings", ...cell(warn)],
  ];
}

async function compare() {
  const [a, b] = await Promise.all([api("GET", `/simulations/${$("cmp-a").value}`), api("GET", `/simulations/${$("cmp-b").value}`)]);
  const rows = compareRows(a, b);
  const td = (x) => `<td>${escText(x).replace(/\n/g, "<br>")}</td>`;
  $("cmp-table").innerHTML = '<table class="data" id="cmp-data"><caption class="visually-hidden">Comparison of two simulations</caption>' +
    `<thead><tr><th scope="col"></th><th scope="col">A · run #${a.id}</th><th scope="col">B · run #${b.id}</th></tr></thead><tbody>` +
    rows.map(([k, x, y]) => `<tr class="${x !== y ? "differs" : ""}" data-row="${escText(k)}"><th scope="row">${escText(k)}</th>${td(x)}${td(y)}</tr>`).join("") +
    "</tbody></table>";
  if (!window.Plotly) return;
  const dash = (i) => (i ? "dash" : "solid");
  const lim = a.result.limits || {};
  const fx = [a, b].flatMap((s) => s.result.series.joint_angles_deg.pip.filter((x) => x !== null));
  const force = [a, b].map((s, i) => ({ x: s.result.series.joint_angles_deg.pip, y: s.result.force_angle_map.fingertip_force_n,
    mode: "lines", name: `${i ? "B" : "A"} #${s.id} fingertip`, line: { dash: dash(i), color: "#ff7f0e" } }));
  if (lim.max_fingertip_force_n !== undefined && fx.length) force.push(limitTrace(Math.min(...fx), Math.max(...fx), lim.max_fingertip_force_n, `fingertip force limit ${fmt(lim.max_fingertip_force_n)} N`, "#d62728"));
  Plotly.react("plot-cmp-force", force, { title: { text: "Fingertip force against PIP flexion" }, margin: { t: 36, l: 60, r: 10, b: 44 },
    legend: { orientation: "h", y: -0.25 }, xaxis: { title: { text: "PIP flexion (°)" } }, yaxis: { title: { text: "force (N)" }, rangemode: "tozero" } }, PLOT_CFG);
  const traces = [];
  [a, b].forEach((s, i) => {
    for (const [j, ys] of Object.entries(s.result.series.joint_angles_deg)) {
      traces.push({ x: s.result.series.time_s, y: ys, mode: "lines", name: `${i ? "B" : "A"} ${JOINT_LABEL[j] || j}`,
        line: { color: JOINT_COLORS[j], dash: dash(i) } });
    }
  });
  Plotly.react("plot-cmp-joints", traces, { title: { text: "Joint angles over time (A solid, B dashed)" }, margin: { t: 36, l: 60, r: 10, b: 44 },
    legend: { orientation: "h", y: -0.25 }, xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "flexion (°)" } } }, PLOT_CFG);
}

// ---------------------------------------------------------------- 3D view
async function connectViewer() {
  try {
    const v = await api("GET", "/utils/viewer");
    state.viewer = Boolean(v.enabled);
    if (!v.enabled) { $("viewer-status").textContent = "(disabled)"; return; }
    const src = v.access_url || v.url; // with the 3D view's secret (it refuses requests without)
    if ($("viewer-frame").getAttribute("src") !== src) $("viewer-frame").src = src;
    $("viewer-open").href = src;
    $("viewer-status").textContent = "(connected)";
  } catch (e) {
    $("viewer-status").textContent = "(unavailable)";
  }
}

// ---------------------------------------------------------------- wiring
document.addEventListener("DOMContentLoaded", async () => {
  $("login-form").addEventListener("submit", login);
  $("logout-btn").addEventListener("click", logout);
  $("patient-select").addEventListener("change", () => { updateArchiveButton(); selectPatient(); });
  $("patient-archive-btn").addEventListener("click", archivePatient);
  $("patient-show-archived").addEventListener("change", () => loadPatients());
  $("patient-form").addEventListener("submit", savePatient);
  $("patient-form").addEventListener("input", () => { $("patient-error").textContent = ""; $("patient-ok").textContent = ""; });
  $("patient-new-btn").addEventListener("click", () => { $("patient-select").value = ""; state.patient = null; fillPatientForm(null); });
  $("plan-select").addEventListener("change", () => {
    const p = state.plans.find((x) => String(x.id) === $("plan-select").value);
    state.goalRun = null;
    if (p) fillPlanForm(p);
    planSelected();
  });
  $("plan-archive").addEventListener("click", () => archivePlan(state.plans.find((x) => String(x.id) === $("plan-select").value)));
  $("plan-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (mode() === "torque") await savePlan(); else await run();
  });
  $("mode-goal").addEventListener("change", modeChanged);
  $("mode-torque").addEventListener("change", modeChanged);
  $("add-goal").addEventListener("click", () => { addGoal({ target: "pip", value: 45, ramp_s: 2, hold_s: 2, release_s: 2, rest_s: 2 }); planEdited(); });
  $("add-segment").addEventListener("click", () => { addSegment({ peak_torque_nm: 0.1, ramp_up_s: 1, hold_s: 1, ramp_down_s: 1, rest_s: 0 }); planEdited(); });
  $("contact-kind").addEventListener("change", () => { contactChanged(); planEdited(); });
  $("plan-reps").addEventListener("input", planEdited);
  $("goal-speed").addEventListener("input", planEdited);
  $("fam-joint").addEventListener("change", drawForceAngle);
  $("run-btn").addEventListener("click", run);
  $("cmp-b").addEventListener("change", () => { $("cmp-b").dataset.touched = "1"; });
  $("cmp-btn").addEventListener("click", () => compare().catch((e) => { $("cmp-table").textContent = e.message; }));
  $("setup-form").addEventListener("submit", createFirstAdmin);
  const status = await api("GET", "/login/status");
  if (status.signed_in) await showApp(status.session);
  else await firstRun();
});
