// exotwin page, section 5: identify from a measured session, plan backwards, uncertainty.
// Uses app.js's globals (state, api, $, formatDetail, planFromForm, fillPlanForm, JOINT_COLORS).
// Units shown: degrees, N, N·m, s; the API speaks the same.
"use strict";

const analysis = { last: null };

function analysisPatient(errorId) {
  if (!state.patient) { $(errorId).textContent = "Choose or create a patient first."; return null; }
  return state.patient;
}

function pct(p) { return (100 * p).toFixed(1) + " %"; }

// ---------------------------------------------------------------- identification
async function identifyUpload(ev) {
  ev.preventDefault();
  $("id-error").textContent = "";
  $("id-result").textContent = "";
  const p = analysisPatient("id-error");
  const file = $("id-file").files[0];
  if (!p) return;
  if (!file) { $("id-error").textContent = "Choose a CSV file (time_s, crank_angle_rad, motor_torque_Nm[, fingertip_force_N])."; return; }
  const form = new FormData();
  form.append("file", file);
  form.append("store", $("id-store").checked ? "true" : "false");
  form.append("groups", $("id-groups").value);
  form.append("expected_version", String(p.version));
  $("id-status").textContent = "fitting…";
  try {
    const headers = { Accept: "application/json" };
    if (state.csrf) headers["X-CSRF-Token"] = state.csrf;
    const resp = await fetch(`${API}/patients/${encodeURIComponent(p.id)}/identify`, {
      method: "POST", headers, body: form, credentials: "same-origin",
    });
    const data = await resp.json();
    if (!resp.ok) throw new ApiError(resp.status, data.detail);
    showIdentification(data);
    if (data.stored) await loadPatients(p.id).then(() => selectPatient());
  } catch (e) {
    $("id-error").textContent = "Identification refused: " + e.message;
  } finally {
    $("id-status").textContent = "";
  }
}

// Text from the server (an upload's filename, warnings, names) never becomes markup.
function esc(value) {
  const span = document.createElement("span");
  span.textContent = String(value);
  return span.innerHTML;
}

function showIdentification(data) {
  const ident = data.identification;
  const rows = ident.parameters.map((q) => {
    const shift = q.name.startsWith("shift_");
    const f = (x) => (shift ? (x * 180 / Math.PI).toFixed(2) : x.toPrecision(4));
    const unit = shift ? "deg" : q.unit;
    return `<tr><td>${esc(q.name)}</td><td>${f(q.value)}</td><td>[${f(q.low)}, ${f(q.high)}]</td><td>${esc(unit)}</td>${q.at_bound ? "<td>at bound</td>" : ""}</tr>`;
  }).join("");
  $("id-result").innerHTML =
    `<p>${data.stored ? `Stored as version ${data.patient.version} (measured, with the dataset's provenance).` : "Preview only: not stored."}
     Residual RMS ${(ident.residual_rms_nm * 1000).toFixed(2)} mN·m, R² ${ident.r_squared.toFixed(4)},
     ${ident.dataset.samples} samples from <span id="id-source"></span>.</p>
     <table class="id-table"><thead><tr><th>parameter</th><th>value</th><th>${Math.round(ident.confidence * 100)} % interval</th><th>unit</th></tr></thead><tbody>${rows}</tbody></table>
     ${ident.warnings.length ? `<p class="error">${ident.warnings.map(esc).join("<br>")}</p>` : ""}
     <img id="id-report" style="max-width:100%" alt="fit report: measured vs predicted torque, residuals" src="data:image/png;base64,${esc(data.report_png_base64)}">`;
  $("id-source").textContent = ident.dataset.source; // the upload's filename: text only
}

// ---------------------------------------------------------------- inverse planning
async function inversePlan(ev) {
  ev.preventDefault();
  $("inv-error").textContent = "";
  $("inv-result").textContent = "";
  const p = analysisPatient("inv-error");
  if (!p) return;
  const kind = $("inv-kind").value;
  const target = kind === "joint_angle"
    ? { kind, joint: $("inv-joint").value, angle_deg: num("inv-angle") }
    : { kind, force_n: num("inv-force") };
  const plan = planFromForm();
  const body = { patient_id: p.id, target, contact: plan.contact, hold_s: num("inv-hold") };
  $("inv-status").textContent = "searching…";
  try {
    const res = await api("POST", "/plans/inverse", body);
    analysis.last = res;
    const s = res.segment;
    $("inv-result").innerHTML =
      `<p class="ok">Plan: peak ${s.peak_torque_nm.toFixed(4)} N·m, ramp ${s.ramp_up_s.toFixed(2)} s, hold ${s.hold_s} s,
       release ${s.ramp_down_s.toFixed(2)} s → reaches ${res.achieved.toFixed(2)} ${esc(res.achieved_unit)}
       (peaks: fingertip ${res.peaks.fingertip_force_n.toFixed(2)} N, cuff ${res.peaks.cuff_force_n.toFixed(2)} N,
       crank ${res.peaks.crank_speed_deg_s.toFixed(0)} deg/s; ${res.evaluations} simulations, ${res.compute_ms.toFixed(0)} ms).</p>
       <button id="inv-use" type="button">Put this plan in the plan editor</button>`;
    $("inv-use").addEventListener("click", () => fillPlanForm(res.plan));
  } catch (e) {
    const d = Array.isArray(e.detail) ? e.detail[0] : null;
    const binding = d && d.type === "infeasible" ? ` [binding limit: ${bindingWords(d.ctx.binding)}]` : "";
    $("inv-error").textContent = (d && d.type === "infeasible" ? "Infeasible: " : "") + e.message + binding;
  } finally {
    $("inv-status").textContent = "";
  }
}

// ---------------------------------------------------------------- uncertainty
async function runUncertainty() {
  $("unc-error").textContent = "";
  const p = analysisPatient("unc-error");
  if (!p) return;
  const plan = planFromForm();
  const body = {
    patient_id: p.id, segments: plan.segments, repetitions: plan.repetitions, contact: plan.contact,
    samples: num("unc-samples"), source: $("unc-source").value,
    stiffness_sd_pct: num("unc-stiff"), rest_shift_sd_deg: num("unc-shift"),
  };
  $("unc-status").textContent = "running…";
  try {
    showUncertainty(await api("POST", "/simulations/uncertainty", body));
  } catch (e) {
    $("unc-error").textContent = e.message;
  } finally {
    $("unc-status").textContent = "";
  }
}

function bandTraces(x, band, name, color) {
  return [
    { x, y: band.p95, mode: "lines", line: { width: 0 }, showlegend: false, hoverinfo: "skip" },
    { x, y: band.p5, mode: "lines", line: { width: 0 }, fill: "tonexty", fillcolor: color + "33", name: `${name} 5–95 %` },
    { x, y: band.p50, mode: "lines", line: { color }, name: `${name} median` },
  ];
}

const LIMIT_WORDS = {
  max_fingertip_force: "fingertip force over the limit", max_cuff_force: "cuff force over the limit",
  max_crank_speed: "movement speed over the limit", end_stop: "device end stop", any: "any limit",
};
function limitWords(name) {
  if (name.startsWith("rom:")) return `${name.slice(4).toUpperCase()} outside the passive ROM`;
  return LIMIT_WORDS[name] || name.replace(/_/g, " ");
}

function showUncertainty(res) {
  const rows = Object.entries(res.exceedance).map(([code, e]) => {
    const name = limitWords(code);
    const lim = Array.isArray(e.limit) ? `${e.limit[0].toFixed(0)}–${e.limit[1].toFixed(0)}` : (e.limit === null ? "" : Number(e.limit).toFixed(2));
    return `<tr class="${e.probability > 0 ? "warn" : ""}" data-code="${esc(code)}"><td>${esc(name)}</td><td>${pct(e.probability)}</td>
      <td>[${pct(e.interval[0])}, ${pct(e.interval[1])}]</td><td>${lim} ${esc(e.unit)}</td><td>${e.count}/${res.samples}</td></tr>`;
  }).join("");
  $("unc-table").innerHTML =
    `<p>${res.samples} samples (${esc(res.source)}) in ${res.compute_ms.toFixed(0)} ms. ${esc(res.note)}.</p>
     <table><thead><tr><th>limit</th><th>P(exceed)</th><th>95 % interval</th><th>limit</th><th>count</th></tr></thead><tbody>${rows}</tbody></table>`;
  if (!window.Plotly) return;
  const m = { t: 36, l: 60, r: 10, b: 40 };
  const fam = res.force_angle_map;
  Plotly.react("plot-unc-force", [
    ...bandTraces(fam.crank_angle_deg, fam.cuff_force_n, "largest cuff force", "#9467bd"),
    ...bandTraces(fam.crank_angle_deg, fam.fingertip_force_n, "fingertip force", "#ff7f0e"),
  ], { title: { text: "Force–angle map over the uncertainty" }, margin: m,
       xaxis: { title: { text: "motor crank angle (°)" } }, yaxis: { title: { text: "force (N)" } } },
  PLOT_CFG);
  const joints = [];
  for (const [j, band] of Object.entries(res.joint_angles_deg)) joints.push(...bandTraces(res.time_s, band, j.toUpperCase(), JOINT_COLORS[j] || "#444444"));
  Plotly.react("plot-unc-joints", joints, { title: { text: "Joint angles over time (5/50/95 %)" }, margin: m,
    xaxis: { title: { text: "time (s)" } }, yaxis: { title: { text: "flexion (°)" } } },
  PLOT_CFG);
}

function inverseKindChanged() {
  const joint = $("inv-kind").value === "joint_angle";
  $("inv-joint-fields").hidden = !joint;
  $("inv-force-fields").hidden = joint;
}

document.addEventListener("DOMContentLoaded", () => {
  $("id-form").addEventListener("submit", identifyUpload);
  $("inv-form").addEventListener("submit", inversePlan);
  $("inv-kind").addEventListener("change", inverseKindChanged);
  $("unc-btn").addEventListener("click", runUncertainty);
  inverseKindChanged();
});
