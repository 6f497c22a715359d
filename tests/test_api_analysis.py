"""The analysis API on a real SQLite database: identify → new measured version, inverse
plan → simulate, uncertainty bands; sign-in and 422s naming the field and range."""

from __future__ import annotations

import math

import _service_support as support
import pytest
from _service_support import PATIENT

from app.planning import fit_patient
from patients.model import PatientPublic
from twin import CrankFriction, ProfileSequence, RampHoldRelease, ReducedDynamics, simulate
from twin.analysis.identify import _scaled, synthetic_dataset
from twin.analysis.inverse import rest_crank_angle

client, auth, settings = support.client, support.auth, support.settings
live_server = support.live_server

API = "/api/v1"
EXCITATION = ProfileSequence(
    [
        RampHoldRelease(0.08, 1.0, 1.0, 1.0, rest=1.0),
        RampHoldRelease(-0.06, 1.0, 1.0, 1.0, rest=1.0),
        RampHoldRelease(0.04, 0.5, 1.0, 0.5, rest=1.0),
    ]
)
TRUTH = {"mcp": (2.0, 10.0), "pip": (1.5, 5.0), "dip": (1.5, 5.0)}  # scale, shift (deg)


def _patient(client, auth) -> dict:
    r = client.post(f"{API}/patients/", json=PATIENT, headers=auth)
    assert r.status_code == 201, r.text
    return r.json()


def _session_csv(patient: dict, seed: int = 0, degrees: bool = False) -> str:
    """A session of this patient's fitted device, simulated with known stiffness + noise."""
    fitted = fit_patient(PatientPublic.model_validate(patient))
    truth = [_scaled(m, TRUTH[m.joint][0], math.radians(TRUTH[m.joint][1])) for m in fitted.passive]
    dyn = ReducedDynamics(fitted.mechanism, friction=CrankFriction(2e-3, 4e-3, 0.05), passive=truth)
    low, high = fitted.mechanism.reachable_range()
    table = dyn.tabulate((low + 0.01, high - 0.01))
    run = simulate(table, EXCITATION, EXCITATION.duration, theta0=rest_crank_angle(table))
    assert run.termination is None
    dataset = synthetic_dataset(run, seed=seed)
    text = dataset.to_csv_text()
    if degrees:
        lines = text.splitlines()
        rows = [line.split(",") for line in lines[1:]]
        text = "\n".join(
            [lines[0]] + [f"{r[0]},{math.degrees(float(r[1])):.6f},{r[2]}" for r in rows]
        )
    return text


def test_every_analysis_endpoint_needs_sign_in(client):
    assert (
        client.post(f"{API}/patients/x/identify", files={"file": ("a.csv", "")}).status_code == 401
    )
    assert client.post(f"{API}/plans/inverse", json={}).status_code == 401
    assert client.post(f"{API}/simulations/uncertainty", json={}).status_code == 401


def test_identify_stores_a_new_measured_version_with_provenance(client, auth):
    patient = _patient(client, auth)
    csv_text = _session_csv(patient)
    files = {"file": ("session-2026-12-12.csv", csv_text, "text/csv")}
    r = client.post(f"{API}/patients/{patient['id']}/identify", files=files, headers=auth)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["stored"] is True and body["patient"]["version"] == 2
    ident = body["identification"]
    values = {p["name"]: p for p in ident["parameters"]}
    mcp = values["scale_mcp"]
    assert mcp["joint_low"] <= 2.0 <= mcp["joint_high"]
    assert abs(math.degrees(values["shift_mcp"]["value"]) - 10.0) < 2.0
    fits = body["passive_fits"]
    assert fits["mcp"]["form"] == "double_exponential"
    assert fits["mcp"]["a_nmm"] == pytest.approx(1.01 * mcp["value"], rel=1e-6)
    assert body["report_png_base64"].startswith("iVBORw0KGgo")  # PNG
    stored = client.get(f"{API}/patients/{patient['id']}", headers=auth).json()
    assert stored["version"] == 2 and stored["passive"]["mcp"] == fits["mcp"]
    note = stored["change_note"]
    assert note.startswith("identified (measured) from session-2026-12-12.csv sha256:")
    assert ident["dataset"]["sha256"][:16] in note and "friction b=" in note
    history = client.get(f"{API}/patients/{patient['id']}/history", headers=auth).json()
    assert [v["version"] for v in history] == [1, 2] and history[0]["passive"]["mcp"] is None
    audit = client.get(f"{API}/utils/audit?patient_id={patient['id']}", headers=auth).json()
    assert "patient.identify" in {entry["action"] for entry in audit}

    # a preview does not store; the uncertainty can then use the identified covariance
    files = {"file": ("again.csv", _session_csv(patient, seed=1), "text/csv")}
    r = client.post(
        f"{API}/patients/{patient['id']}/identify",
        files=files,
        data={"store": "false"},
        headers=auth,
    )
    assert r.status_code == 200 and r.json()["stored"] is False
    assert client.get(f"{API}/patients/{patient['id']}", headers=auth).json()["version"] == 2
    body = {
        "patient_id": patient["id"],
        "segments": [{"peak_torque_nm": 0.04, "ramp_up_s": 0.5, "hold_s": 1.0, "ramp_down_s": 0.5}],
        "samples": 100,
        "source": "identified",
    }
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 200, r.text
    assert r.json()["samples"] == 100 and r.json()["source"] == "identified"


def test_identify_accepts_a_zipped_rosbag2_session(client, auth, tmp_path):
    import io
    import zipfile

    from app.live.replay import session_from_trajectory, write_joint_states
    from twin.analysis.identify import MeasuredDataset

    patient = _patient(client, auth)
    dataset = MeasuredDataset.from_csv(_session_csv(patient, seed=2).encode())
    run = type("Run", (), {})()
    run.time, run.crank_angle, run.motor_torque = (
        dataset.time,
        dataset.crank_angle,
        dataset.motor_torque,
    )
    run.crank_velocity = dataset.crank_angle * 0.0
    bag = write_joint_states(tmp_path / "session_bag", session_from_trajectory(run, 1.0e9))
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for path in bag.rglob("*"):
            archive.write(path, path.relative_to(tmp_path))
    files = {"file": ("session_bag.zip", buffer.getvalue(), "application/zip")}
    r = client.post(f"{API}/patients/{patient['id']}/identify", files=files, headers=auth)
    assert r.status_code == 200, r.text
    ident = r.json()["identification"]
    assert ident["dataset"]["source"] == "session_bag.zip:/device/joint_states"
    assert ident["dataset"]["samples"] == len(dataset)
    values = {p["name"]: p for p in ident["parameters"]}
    assert values["scale_mcp"]["joint_low"] <= 2.0 <= values["scale_mcp"]["joint_high"]
    bad = {"file": ("x.zip", b"not a zip", "application/zip")}
    r = client.post(f"{API}/patients/{patient['id']}/identify", files=bad, headers=auth)
    assert r.status_code == 422 and "not a zip" in r.json()["detail"][0]["msg"]


def test_identify_refuses_bad_datasets_naming_why(client, auth):
    patient = _patient(client, auth)
    url = f"{API}/patients/{patient['id']}/identify"
    files = {"file": ("deg.csv", _session_csv(patient, degrees=True), "text/csv")}
    r = client.post(url, files=files, headers=auth)
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["loc"] == ["body", "file"] and detail["type"] == "dataset_units"
    assert "convert degrees to radians" in detail["msg"]
    files = {"file": ("ok.csv", _session_csv(patient), "text/csv")}
    r = client.post(url, files=files, data={"groups": "per_joint"}, headers=auth)
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["type"] == "dataset_not_identifiable" and "pip" in detail["msg"]
    r = client.post(url, files={"file": ("x.csv", "time_s,angle\n0,1\n")}, headers=auth)
    assert r.status_code == 422 and "lacks column" in r.json()["detail"][0]["msg"]
    stale = {"expected_version": "7"}
    r = client.post(url, files={"file": ("x.csv", "a")}, data=stale, headers=auth)
    assert r.status_code == 409 and r.json()["detail"]["current_version"] == 1
    r = client.post(url, files={"file": ("x.csv", "a")}, data={"confidence": "2"}, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "confidence"
    assert client.get(f"{API}/patients/{patient['id']}", headers=auth).json()["version"] == 1


def test_inverse_plan_reaches_the_target_in_the_service_simulation(client, auth):
    patient = _patient(client, auth)
    body = {
        "patient_id": patient["id"],
        "target": {"kind": "joint_angle", "joint": "mcp", "angle_deg": 55.0},
    }
    r = client.post(f"{API}/plans/inverse", json=body, headers=auth)
    assert r.status_code == 200, r.text
    plan = r.json()
    assert abs(plan["achieved"] - 55.0) <= 1.0 and plan["achieved_unit"] == "deg"
    assert plan["peaks"]["crank_speed_deg_s"] <= 90.0  # compute time: bench/bench_rates.py
    # save it and run the ordinary simulation: the MCP gets there
    r = client.post(f"{API}/plans/", json=plan["plan"], headers=auth)
    assert r.status_code == 201, r.text
    sim = client.post(
        f"{API}/simulations/",
        json={"patient_id": patient["id"], "plan_id": r.json()["id"]},
        headers=auth,
    ).json()
    assert abs(sim["result"]["joint_ranges_deg"]["mcp"]["max"] - 55.0) <= 1.0
    assert not [w for w in sim["warnings"] if w["code"] != "end_stop"]


def test_inverse_plan_infeasible_and_out_of_range(client, auth):
    patient = _patient(client, auth)
    body = {
        "patient_id": patient["id"],
        "target": {"kind": "joint_angle", "joint": "mcp", "angle_deg": 95.0},
    }
    r = client.post(f"{API}/plans/inverse", json=body, headers=auth)
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["type"] == "infeasible" and detail["ctx"]["binding"] == "rom:mcp"
    assert detail["ctx"]["limit"] == 90.0 and "outside the patient's passive ROM" in detail["msg"]
    body["target"]["angle_deg"] = 200.0
    r = client.post(f"{API}/plans/inverse", json=body, headers=auth)
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["loc"][-1] == "angle_deg" and "130" in detail["msg"]


def test_an_initial_crank_angle_outside_the_fitted_range_is_named(client, auth):
    """Inverse planning and the uncertainty check refuse a start outside the fitted device's
    crank range with 422 naming the field and the range in degrees (one check for both; the
    schema allows −30° to 110°, the fitted device reaches about −26° to 106°)."""
    patient = _patient(client, auth)
    requests = (
        (
            "plans/inverse",
            {"target": {"kind": "joint_angle", "joint": "mcp", "angle_deg": 50.0}},
        ),
        (
            "simulations/uncertainty",
            {"segments": [{"peak_torque_nm": 0.05, "ramp_up_s": 1, "hold_s": 1, "ramp_down_s": 1}]},
        ),
    )
    for path, body in requests:
        body = {**body, "patient_id": patient["id"], "initial_crank_angle_deg": -29.9}
        r = client.post(f"{API}/{path}", json=body, headers=auth)
        assert r.status_code == 422, (path, r.text)
        detail = r.json()["detail"][0]
        assert detail["loc"] == ["body", "initial_crank_angle_deg"]
        assert "-29.9° is outside the fitted device's crank range" in detail["msg"]
        low, high = detail["ctx"]["ge"], detail["ctx"]["le"]
        assert -29.9 < low < 0.0 < high


def test_uncertainty_bands_and_exceedance(client, auth):
    patient = _patient(client, auth)
    body = {
        "patient_id": patient["id"],
        "segments": [{"peak_torque_nm": 0.05, "ramp_up_s": 1.0, "hold_s": 1.5, "ramp_down_s": 1.0}],
        "samples": 500,
    }
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 200, r.text
    out = r.json()
    n = len(out["time_s"])
    assert out["samples"] == 500 and 100 <= n <= 200
    mcp = out["joint_angles_deg"]["mcp"]
    assert len(mcp["p5"]) == n and all(
        a <= b <= c for a, b, c in zip(mcp["p5"], mcp["p50"], mcp["p95"], strict=True)
    )
    assert max(mcp["p95"]) - max(mcp["p5"]) > 1.0  # the spread shows
    fam = out["force_angle_map"]
    assert len(fam["crank_angle_deg"]) == len(fam["cuff_force_n"]["p50"]) == 40
    names = ("max_fingertip_force", "max_cuff_force", "max_crank_speed", "rom:mcp")
    for name in (*names, "any"):
        item = out["exceedance"][name]
        # the share of the 500 samples, and its 95 % Wilson interval computed here
        count = item["count"]
        assert 0 <= count <= 500 and item["probability"] == pytest.approx(count / 500, abs=1e-12)
        p, z = count / 500, 1.959964
        centre = (p + z * z / 1000) / (1 + z * z / 500)
        half = z * math.sqrt(p * (1 - p) / 500 + z * z / (4 * 500**2)) / (1 + z * z / 500)
        low = 0.0 if count == 0 else centre - half
        high = 1.0 if count == 500 else centre + half
        assert item["interval"] == pytest.approx([low, high], abs=1e-9)
    # "any" is the union: at least the largest single share, at most their sum
    shares = [out["exceedance"][name]["count"] for name in names]
    assert (
        max(shares)
        <= out["exceedance"]["any"]["count"]
        <= sum(shares) + 500 * (out["exceedance"]["end_stop"]["probability"])
    )
    assert out["exceedance"]["max_crank_speed"]["unit"] == "deg/s"
    body["samples"] = 5
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "samples"
    body.update(samples=500, plan_id=1)
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 422 and "not both" in r.json()["detail"][0]["msg"]


def test_uncertainty_sample_step_limit_is_published_and_exact(client, auth):
    # the page caps its automatic check at the published limit: a 20 s plan (2 × 10 s) is
    # checked over 6e6 / 20 000 = 300 samples; 301 are refused naming samples and 300
    limit = client.get(f"{API}/utils/limits").json()["uncertainty_sample_steps_max"]
    assert limit == 6_000_000
    patient = _patient(client, auth)
    segment = {"peak_torque_nm": 0.08, "ramp_up_s": 2.0, "hold_s": 3.0, "ramp_down_s": 2.0}
    body = {"patient_id": patient["id"], "segments": [{**segment, "rest_s": 3.0}]}
    body.update(repetitions=2, samples=301)
    r = client.post(f"{API}/simulations/uncertainty", json=body, headers=auth)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"][0]
    assert detail["loc"][-1] == "samples" and detail["ctx"]["le"] == 300
    assert "allowed samples are 20–300" in detail["msg"]


def test_a_check_whose_client_leaves_is_stopped_and_frees_the_pool(live_server, monkeypatch):
    # the page aborts a superseded check; the server stops its batch between sample blocks
    # (Planner.run_background, cancellable) instead of computing it for nobody
    import httpx

    # the 2000-sample check must outlast the client's 0.5 s: on one thread (≈ 1.2 s), as
    # the batch's 2 threads finish it in about the time the client takes to leave
    monkeypatch.setenv("EXOTWIN_BATCH_WORKERS", "1")

    url, headers = f"{live_server.url}{API}", support.http_login(live_server.url)
    patient = httpx.post(f"{url}/patients/", json=PATIENT, headers=headers, timeout=60).json()
    planner = live_server.app.state.planner
    segment = {"peak_torque_nm": 0.05, "ramp_up_s": 1.0, "hold_s": 1.0, "ramp_down_s": 1.0}
    body = {"patient_id": patient["id"], "segments": [segment], "samples": 2000}
    with pytest.raises(httpx.ReadTimeout):  # the client leaves while the check runs
        httpx.post(f"{url}/simulations/uncertainty", json=body, headers=headers, timeout=0.5)
    small = {**body, "samples": 20}
    r = httpx.post(f"{url}/simulations/uncertainty", json=small, headers=headers, timeout=120)
    assert r.status_code == 200 and r.json()["samples"] == 20  # queued behind the stopped one
    assert planner.cancelled_jobs == 1


@pytest.mark.browser
def test_page_section_identify_inverse_uncertainty(tmp_path):
    """Section 5 of the page in Debian's chromium: fit, plan backwards, bands, odds."""
    import httpx
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=60_000)
    with support.LiveServer(support.make_settings(tmp_path)) as live:
        support.add_users(live.app)
        headers = support.http_login(live.url)
        patient = httpx.post(f"{live.url}{API}/patients/", json=PATIENT, headers=headers).json()
        (tmp_path / "session.csv").write_text(_session_csv(patient))
        page_errors: list[str] = []
        with sync_playwright() as pw:
            browser = support.launch_chromium(pw)
            pg = browser.new_page(viewport={"width": 1400, "height": 2400})
            pg.on("pageerror", lambda e: page_errors.append(str(e)))
            pg.goto(live.url)
            pg.fill("#username", "alice")
            pg.fill("#password", support.PASSWORD)
            pg.click("#login-btn")
            pg.select_option("#patient-select", patient["id"])
            expect(pg.locator("#patient-info")).to_contain_text("version 1")
            pg.set_input_files("#id-file", str(tmp_path / "session.csv"))
            pg.click("#id-btn")
            expect(pg.locator("#id-result")).to_contain_text("Stored as version 2")
            expect(pg.locator("#id-result")).to_contain_text("scale_mcp")
            expect(pg.locator("#patient-info")).to_contain_text("version 2")
            pg.fill("#inv-angle", "60")
            pg.click("#inv-btn")
            expect(pg.locator("#inv-result")).to_contain_text("reaches")
            pg.click("#inv-use")  # the found plan goes into the plan editor
            pg.fill("#inv-angle", "95")
            pg.click("#inv-btn")
            expect(pg.locator("#inv-error")).to_contain_text(
                "binding limit: the patient's passive MCP ROM"
            )
            pg.click("#unc-btn")
            expect(pg.locator("#unc-table")).to_contain_text("500 samples")
            expect(pg.locator("#unc-table")).to_contain_text("cuff force over the limit")
            traces = pg.evaluate("document.getElementById('plot-unc-joints').data.length")
            bands = pg.evaluate("document.getElementById('plot-unc-force').data[1].y.length")
            browser.close()
    assert traces == 9 and bands == 40
    assert page_errors == []
