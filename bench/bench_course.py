"""Benchmark of recording a session (issue 15): what the service computes per session.

For an 11 s synthetic session of the P001 patient at 200, 500 and 1000 Hz, the wall time of
each step of ``POST /patients/{id}/sessions`` (the table prebuilt, as the service caches
it): the twin's measures (joint ranges, cuff forces, bands, events), the planned simulation
for the measured-vs-planned error, and the identification; the FHIR export of a five-session
course. Medians of ``REPEATS`` runs, measured side by side in one process; the load average
is printed with them (the cores are shared).

Run: ``PYTHONPATH=$PWD .venv/bin/python bench/bench_course.py``.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_course as course_tests

from app.course import fhir_bundle
from app.session_records import SessionRecord, derive_measures, identification_summary
from twin import simulate
from twin.analysis.identify import identify

REPEATS = 3


def _median(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    course = course_tests.simulate_course(Path(tempfile.mkdtemp()))
    fitted, prior, run = course["fitted"], course["prior"], course["runs"][0]
    profile = course_tests._excitation()
    rows = []
    for rate in (200, 500, 1000):
        course_tests.RATE_HZ = rate
        data = course_tests.recording(run, 0)
        t_measures = _median(
            lambda d=data: derive_measures(
                prior, d, fitted.rom_deg, fitted.limits, fitted.cuff_labels, None
            )
        )
        t_plan = _median(
            lambda d=data: simulate(
                prior, profile, profile.duration, theta0=float(d.crank_angle[0])
            )
        )
        t_ident = _median(lambda d=data: identify(prior, d, passive=fitted.passive))
        rows.append((rate, len(data), t_measures, t_plan, t_ident))
    print(f"load average {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores\n")
    print(
        "| rate | samples | measures [ms] | planned run [ms] | identification [ms] | total [ms] |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for rate, n, a, b, c in rows:
        print(
            f"| {rate} Hz | {n} | {a * 1e3:.0f} | {b * 1e3:.0f} | {c * 1e3:.0f} | "
            f"{(a + b + c) * 1e3:.0f} |"
        )
    course_tests.RATE_HZ = 500
    records = []
    for k, r in enumerate(course["runs"]):
        data = course_tests.recording(r, k)
        result = identify(prior, data, passive=fitted.passive)
        measures = derive_measures(prior, data, fitted.rom_deg, fitted.limits, fitted.cuff_labels)
        start = course_tests.FIRST_DAY
        records.append(
            SessionRecord(
                id=k + 1,
                patient_id="p",
                patient_version=1,
                kind="replay",
                user_id=1,
                username="b",
                started_at=start,
                ended_at=start,
                recording_name="r",
                recording_sha256="0",
                recording_bytes=1,
                measures=measures,
                identification=identification_summary(result),
            )
        )
    patient = type(
        "P", (), {"id": "p", "code": "P001", "version": 1, "side": "right", "finger": "index"}
    )()
    t_fhir = _median(lambda: fhir_bundle(patient, records))
    n = len(fhir_bundle(patient, records)["entry"])
    print(f"\nFHIR R4 Bundle of 5 sessions ({n} Observations, validated): {t_fhir * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
