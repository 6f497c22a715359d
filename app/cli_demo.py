"""``exotwin demo``: a demo patient, plans, runs and a recorded session for rehearsal.

``exotwin demo`` fills this server's database (its data folder, ``EXOTWIN_DATA_DIR``, or
``--database-url``) with the demo patient ``DEMO-01``, two goal plans and a torque plan, a
run of each, and copies the shipped recorded session into ``<data dir>/demo/`` to upload in
the page's live section. ``exotwin demo --write-recording FILE`` regenerates that recording
from the twin (what ``app/data/demo-session.mcap`` was made with).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["register"]


def _demo(args: argparse.Namespace) -> int:
    from app.cli_serve import check_startup
    from app.core.config import Settings
    from app.demo import DEMO_CODE, create_demo, write_demo_recording

    if args.write_recording:
        path = write_demo_recording(Path(args.write_recording))
        print(f"exotwin demo: wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
        return 0
    overrides: dict[str, Any] = {"viewer_enabled": False}
    if args.database_url:
        overrides["database_url"] = args.database_url
    settings = Settings(**overrides)
    check_startup(settings)  # the data folder and migrations, as `exotwin serve` does
    result = create_demo(settings, args.owner)
    what = "reused" if result.existed else "created"
    print(f"exotwin demo: patient {DEMO_CODE} {what} (id {result.patient_id})")
    print(
        f"exotwin demo: {len(result.plan_ids)} plans, {len(result.simulation_ids)} new run(s); "
        "open the page, choose DEMO-01 and compare its runs (4 · Compare)"
    )
    print(
        f"exotwin demo: recorded session {result.recording} — upload it in 6 · Live session "
        "(Replay as live, or Compare) with DEMO-01 chosen"
    )
    return 0


def register(subparsers: Any) -> None:
    """Add ``exotwin demo``."""
    demo = subparsers.add_parser(
        "demo",
        help="demo patient, plans, runs and a recorded session (rehearsal)",
        description=sys.modules[__name__].__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    demo.add_argument("--owner", default=None, help="username owning the plans (first admin)")
    demo.add_argument(
        "--write-recording",
        metavar="FILE",
        default=None,
        help="only regenerate the recorded session from the twin into FILE (.mcap)",
    )
    demo.set_defaults(func=_demo)
