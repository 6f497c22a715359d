// exotwin page, section 7: the patient's course — record a session, the course view,
// accept a measured stiffness and/or crank friction, FHIR / CSV exports (issue 15).
// Uses app.js's globals (state, api, $, API, ApiError, loadPatients, selectPatient) and
// analysis.js's esc(). Units shown: degrees, N, s; the API speaks the same.
"use strict";

const course = { view: null, timer: null };

function coursePatient() {
  if (!state.patient) { $("course-error").textContent = "Choose or create a patient first."; return null; }
  return state.patient;
}

function fillCoursePlans() {
  const sel = $("course-plan");
  const keep = sel.value;
  sel.innerHTML = '<option value="">— none —</option>';
  for (const p of state.plans || []) {
    const opt = document.createElement("option");
    opt.value = String(p.id);
    opt.textContent = `${p.name} (#${p.id})`;
    sel.appendChild(opt);
  }
  sel.value = keep;
}

async function recordSession(ev) {
  ev.preventDefault();
  $("course-error").textContent = "";
  const p = coursePatient();
  if (!p) return;
  const file = $("course-file").files[0];
  if (!file) { $("course-error").textContent = "Choose the session's recording (CSV or a zipped rosbag2 directory)."; return; }
  const form = new FormData();
  form.append("file", file);
  form.append("kind", $("course-kind").value);
  if ($("course-plan").value) form.append("plan_id", $("course-plan").value);
  if ($("course-start").value) form.append("started_at", new Date($("course-start").value).toISOString());
  form.append("patient_version", String(p.version));
  $("course-status").textContent = "recording and measuring…";
  try {
    const headers = { Accept: "application/json" };
    if (state.csrf) headers["X-CSRF-Token"] = state.csrf;
    const resp = await fetch(`${API}/patients/${encodeURIComponent(p.id)}/sessions`, {
      method: "POST", headers, body: form, credentials: "same-origin",
    });
    const data = await resp.json();
    if (!resp.ok) throw new ApiError(resp.status, data.detail);
    await showCourse();
  } catch (e) {
    $("course-error").textContent = "Session not recorded: " + e.message;
  } finally {
    $("course-status").textContent = "";
  }
}

function courseFmt(x, digits) { return x === null || x === undefined ? "—" : Number(x).toFixed(digits); }

async function showCourse() {
  $("course-error").textContent = "";
  const p = coursePatient();
  if (!p) return;
  try {
    course.view = await api("GET", `/patients/${encodeURIComponent(p.id)}/course`);
  } catch (e) {
    $("course-error").textContent = "Course not loaded: " + e.message;
    return;
  }
  const v = course.view;
  $("course-fhir").href = `${API}/patients/${encodeURIComponent(p.id)}/course/fhir`;
  $("course-csv").href = `${API}/patients/${encodeURIComponent(p.id)}/course.csv`;
  $("course-exports").hidden = v.sessions.length === 0;
  if (!v.sessions.length) { $("course-table").innerHTML = "<p class=\"muted\">No recorded sessions yet.</p>"; return; }
  const rows = v.sessions.map((s) => {
    const stiff = s.stiffness.pip_dip || Object.values(s.stiffness)[0];
    const stiffText = stiff ? `×${courseFmt(stiff.value, 2)} [${courseFmt(stiff.low, 2)}, ${courseFmt(stiff.high, 2)}]` : "not identified";
    const pip = s.rom.pip ? `${courseFmt(s.rom.pip.min_deg, 0)}→${courseFmt(s.rom.pip.max_deg, 0)}°` : "—";
    const done = s.accepted_parts || [];
    const canStiff = stiff && !done.includes("stiffness") && s.patient_version === p.version;
    const canFric = s.crank_friction && !done.includes("crank_friction");
    const button = (parts, text) => `<button type="button" class="course-accept" data-session="${s.id}" data-parts="${parts}">${text}</button>`;
    let accept = done.length ? `accepted → v${s.accepted_version} (${esc(done.join(" + ").replace("_", " "))}) ` : "";
    if (canStiff && canFric) accept += button("stiffness,crank_friction", "Accept stiffness + friction");
    if (canStiff) accept += button("stiffness", "Accept stiffness");
    if (canFric) accept += button("crank_friction", "Accept friction");
    if (s.measures_state === "pending") accept = "measures pending…";
    return `<tr><td>${s.id}</td><td>${esc(s.started_at.slice(0, 10))}</td><td>${esc(s.plan.name || "—")}</td>` +
      `<td>v${s.patient_version}</td><td>${pip}</td><td>${stiffText}</td>` +
      `<td>${courseFmt(s.peaks.fingertip_force_n, 1)}</td><td>${courseFmt(s.peaks.cuff_force_max_n, 1)}</td>` +
      `<td>${s.limit_events}</td><td>${accept}</td></tr>` +
      `<tr class="course-line"><td></td><td colspan="9">${esc(s.narrative)}</td></tr>`;
  });
  const trends = Object.entries(v.trends).filter(([, t]) => t).map(([g, t]) =>
    `${esc(g.toUpperCase().replace("_", "+"))}: ${t.slope_per_week >= 0 ? "+" : ""}${courseFmt(t.slope_per_week, 3)} ± ${courseFmt(t.slope_per_week_se, 3)} per week (${t.sessions} sessions)`);
  $("course-table").innerHTML =
    "<table><thead><tr><th>#</th><th>date</th><th>plan</th><th>profile</th><th>PIP range</th>" +
    "<th>stiffness PIP+DIP (95 %)</th><th>peak fingertip (N)</th><th>peak cuff (N)</th><th>limit events</th><th></th></tr></thead>" +
    `<tbody>${rows.join("")}</tbody></table>` +
    (trends.length ? `<p>Stiffness trend — ${trends.join("; ")}</p>` : "") +
    `<p class="muted">${esc(v.note)}</p>`;
  for (const b of document.querySelectorAll(".course-accept")) b.addEventListener("click", acceptStiffness);
  drawCourse(v);
  // a replayed or live session's measures follow in seconds: look again until none is pending
  clearTimeout(course.timer);
  if (v.sessions.some((s) => s.measures_state === "pending")) course.timer = setTimeout(showCourse, 2000);
}

function drawCourse(v) {
  if (!window.Plotly) return;
  const x = v.sessions.map((s) => s.started_at.slice(0, 10));
  const groups = [...new Set(v.sessions.flatMap((s) => Object.keys(s.stiffness)))];
  const stiffTraces = groups.map((g) => {
    const pts = v.sessions.map((s) => s.stiffness[g]);
    return {
      x, y: pts.map((q) => (q ? q.value : null)), name: g.replace("_", "+"), mode: "lines+markers",
      error_y: { type: "data", symmetric: false, array: pts.map((q) => (q ? q.high - q.value : 0)), arrayminus: pts.map((q) => (q ? q.value - q.low : 0)) },
    };
  });
  Plotly.react("plot-course-stiffness", stiffTraces, {
    title: "Identified stiffness scale (95 % interval)", xaxis: { title: "session" }, yaxis: { title: "× profile prior" }, margin: { t: 40 },
  }, { displaylogo: false, responsive: true });
  const joints = ["mcp", "pip", "dip"];
  Plotly.react("plot-course-rom", joints.map((j) => ({
    x, y: v.sessions.map((s) => (s.rom[j] ? s.rom[j].active_range_deg : null)), name: j.toUpperCase(), mode: "lines+markers",
  })), { title: "Active range per joint", xaxis: { title: "session" }, yaxis: { title: "deg" }, margin: { t: 40 } },
  { displaylogo: false, responsive: true });
}

async function acceptStiffness(ev) {
  const p = coursePatient();
  if (!p) return;
  const id = ev.target.dataset.session;
  $("course-error").textContent = "";
  try {
    const parts = (ev.target.dataset.parts || "stiffness").split(",");
    const res = await api("POST", `/sessions/${id}/accept`, { expected_version: p.version, parts });
    $("course-status").textContent = "stored: " + res.change_note;
    await loadPatients(p.id).then(() => selectPatient());
    await showCourse();
  } catch (e) {
    $("course-error").textContent = "Not accepted: " + e.message;
  }
}

document.addEventListener("DOMContentLoaded", () => {
  $("course-form").addEventListener("submit", recordSession);
  $("course-show").addEventListener("click", showCourse);
  $("course-plan").addEventListener("focus", fillCoursePlans);
});
