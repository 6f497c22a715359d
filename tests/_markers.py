"""Which test modules are slow (tests/conftest.py marks them; tests/test_markers.py checks)."""

__all__ = ["SLOW_MODULES"]

#: Test modules that take long (a served app, databases, a browser, ROS 2, batch fits, or
#: many fitted devices). Their tests are marked ``slow`` at collection, so
#: ``pytest -m "not slow"`` is the quick loop while ``./scripts/test.sh`` still runs
#: everything. Browser and ROS tests count as slow wherever they are.
SLOW_MODULES = frozenset(
    {
        "test_api_analysis",
        "test_api_goals",
        "test_api_plan_history",
        "test_api_report_pdf",
        "test_api_cli",
        "test_api_errors",
        "test_api_first_run",
        "test_api_flow",
        "test_api_load",
        "test_api_migrations",
        "test_api_mirror",
        "test_api_postgres",
        "test_api_schemathesis",
        "test_api_security",
        "test_batch",
        "test_course",
        "test_course_migration",
        "test_browser_course",
        "test_browser_archive",
        "test_browser_goal",
        "test_browser_live",
        "test_browser_page",
        "test_browser_planning",
        "test_identify",
        "test_inverse",
        "test_live_recording",
        "test_markers",
        "test_mirror",
        "test_native",
        "test_patients_cli",
        "test_patient_delete",
        "test_patients_scaling",
        "test_patients_store",
        "test_replay",
        "test_ros_bridge",
        "test_bad_input",  # tests/security/
        "test_body_limits",  # tests/security/
        "test_concurrency",  # tests/security/
        "test_decompression_bomb",  # tests/security/
        "test_lifecycle",  # tests/security/
        "test_migration_0003",  # tests/security/
        "test_proxy_and_startup",  # tests/security/
        "test_roles_audit",  # tests/security/
        "test_viewer_gate",  # tests/security/
        "test_patient_archive",  # tests/security/
        "test_backup_restore",  # tests/security/
        "test_workers",  # tests/security/
    }
)
