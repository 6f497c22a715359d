"""``exotwin patients add/list/show/export/import``: patient profiles from the shell.

Every command first upgrades the configured database (``EXOTWIN_DATABASE_URL``, default
SQLite at ``var/exotwin.db``; ``--database-url`` overrides) to the newest migration. Bad
input prints what is wrong (field, value, allowed range) and exits with status 2; no
tracebacks.
"""

from __future__ import annotations

import argparse
import getpass
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError

from app.core.config import Settings
from app.core.db import make_engine, run_migrations
from patients import store
from patients.errors import DeviceFitError, PatientError
from patients.literature import ASHWORTH_GRADES, FINGERS, SIDES
from patients.model import PatientCreate, PatientPublic, describe_validation_error

__all__ = ["register"]

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2


class _CliError(Exception):
    def __init__(self, message: str, status: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.status = status


def _engine(args: argparse.Namespace) -> Engine:
    url = args.database_url or Settings().resolved_database_url()
    run_migrations(url)
    return make_engine(url)


def _read_text(path: str) -> str:
    if path == "-":
        return sys.stdin.read()
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise _CliError(f"cannot read {path}: {error}") from None


def _command(func: Callable[[argparse.Namespace, Engine], int]) -> Callable[..., int]:
    """Wrap a sub-command: open the database, turn every expected error into a message."""

    def run(args: argparse.Namespace) -> int:
        prog = f"exotwin patients {args.patients_command}"
        try:
            return func(args, _engine(args))
        except _CliError as error:
            print(f"{prog}: {error}", file=sys.stderr)
            return error.status
        except ValidationError as error:
            print(f"{prog}: invalid profile:\n{describe_validation_error(error)}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except (PatientError, ValueError) as error:
            print(f"{prog}: {error}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except SQLAlchemyError as error:
            print(f"{prog}: database error: {error.__class__.__name__}: {error}", file=sys.stderr)
            return EXIT_ERROR

    return run


def _profile_from_args(args: argparse.Namespace) -> PatientCreate:
    if args.json_file:
        return PatientCreate.model_validate_json(_read_text(args.json_file))
    missing = [f"--{n.replace('_', '-')}" for n in ("code", "side") if getattr(args, n) is None]
    if args.hand_length_mm is None:
        missing.append("--hand-length-mm")
    if missing:
        raise _CliError(
            f"missing {', '.join(missing)} (or give the whole profile with --json FILE)"
        )
    raw: dict[str, Any] = {
        "code": args.code,
        "side": args.side,
        "finger": args.finger,
        "hand_length_mm": args.hand_length_mm,
        "ashworth": args.ashworth,
    }
    if args.notes is not None:
        raw["notes"] = args.notes
    lengths = {
        key: value
        for key, value in (
            ("proximal_mm", args.proximal_mm),
            ("middle_mm", args.middle_mm),
            ("distal_mm", args.distal_mm),
        )
        if value is not None
    }
    if lengths:
        raw["phalanx_lengths"] = lengths
    return PatientCreate.model_validate(raw)


def _lookup(engine: Engine, key: str) -> str:
    return store.resolve_patient_id(engine, key)


def _fmt_range(rom: tuple[float, float]) -> str:
    return f"{rom[0]:g}–{rom[1]:g}°"


def _print_profile(p: PatientPublic) -> None:
    measured = p.phalanx_lengths
    marks = [
        "measured" if v is not None else "predicted"
        for v in (measured.proximal_mm, measured.middle_mm, measured.distal_mm)
    ]
    l1, l2, l3 = p.phalanx_lengths_used_mm
    rom = p.rom.resolved_deg()
    lines = [
        f"patient {p.code}  (id {p.id})",
        f"  version {p.version}, saved {p.created_at:%Y-%m-%d %H:%M:%S %Z} by {p.changed_by}"
        + (f": {p.change_note}" if p.change_note else ""),
        f"  {p.side} {p.finger} finger, hand length {p.hand_length_mm:g} mm",
        f"  phalanges {l1:.1f} / {l2:.1f} / {l3:.1f} mm ({', '.join(marks)})",
        f"  Modified Ashworth {p.ashworth}; passive stiffness measured for: "
        + (", ".join(j for j in ("mcp", "pip", "dip") if getattr(p.passive, j)) or "none"),
        "  passive ROM " + ", ".join(f"{j.upper()} {_fmt_range(r)}" for j, r in rom.items()),
        f"  limits: fingertip {p.limits.max_fingertip_force_n:g} N, cuff "
        f"{p.limits.max_cuff_force_n:g} N, crank {p.limits.max_crank_speed_deg_s:g} deg/s",
        f"  device: cuff offset {p.device.cuff_offset_mm:g} mm, crank offset "
        f"{p.device.crank_reference_offset_deg:g} deg",
        "  crank friction: "
        + (
            "the device's nominal (none)"
            if p.crank_friction is None
            else f"b {p.crank_friction.viscous_nms_per_rad:.3g} N·m·s/rad, f_c "
            f"{p.crank_friction.coulomb_nm:.3g} N·m — {p.crank_friction.source}"
        ),
    ]
    if p.notes:
        lines.append(f"  notes: {p.notes}")
    lines += [f"  warning: {w}" for w in p.warnings]
    print("\n".join(lines))


def _add(args: argparse.Namespace, engine: Engine) -> int:
    profile = _profile_from_args(args)
    stored = store.create_patient(engine, profile, changed_by=args.by, change_note=args.note)
    for warning in stored.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    print(f"added patient {stored.code} (id {stored.id}), version {stored.version}")
    return EXIT_OK


def _list(args: argparse.Namespace, engine: Engine) -> int:
    rows = store.list_patients(engine, archived=bool(getattr(args, "archived", False)))
    if args.json:
        print(json.dumps([r.model_dump(mode="json") for r in rows], indent=2))
        return EXIT_OK
    if not rows:
        print("no patients stored")
        return EXIT_OK
    print(f"{'code':<20} {'side':<6} {'finger':<7} {'HL mm':>6} {'ver':>4}  saved by / id")
    for r in rows:
        print(
            f"{r.code:<20} {r.side:<6} {r.finger:<7} {r.hand_length_mm:>6g} {r.version:>4}  "
            f"{r.updated_at:%Y-%m-%d %H:%M} {r.changed_by} / {r.id}"
        )
    return EXIT_OK


def _show(args: argparse.Namespace, engine: Engine) -> int:
    patient_id = _lookup(engine, args.patient)
    if args.history:
        versions = store.patient_history(engine, patient_id)
        if args.json:
            print(json.dumps([v.model_dump(mode="json") for v in versions], indent=2))
            return EXIT_OK
        for v in versions:
            note = f": {v.change_note}" if v.change_note else ""
            print(f"version {v.version:>3}  {v.created_at:%Y-%m-%d %H:%M:%S}  {v.changed_by}{note}")
        return EXIT_OK
    profile = store.get_patient(engine, patient_id, args.version)
    if args.json:
        print(profile.model_dump_json(indent=2))
    else:
        _print_profile(profile)
    if args.fit:
        from patients.scaling import fit_patient

        try:
            fitted = fit_patient(profile)
        except DeviceFitError as error:
            raise _CliError(str(error)) from None
        print(fitted.reach.summary(), file=sys.stderr if args.json else sys.stdout)
    return EXIT_OK


def _export(args: argparse.Namespace, engine: Engine) -> int:
    text = store.export_patient_json(engine, _lookup(engine, args.patient))
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as error:
            raise _CliError(f"cannot write {args.output}: {error}") from None
        print(f"exported to {args.output}", file=sys.stderr)
    return EXIT_OK


def _import(args: argparse.Namespace, engine: Engine) -> int:
    stored = store.import_patient(engine, _read_text(args.file), changed_by=args.by)
    print(f"imported patient {stored.code} (id {stored.id}), now at version {stored.version}")
    return EXIT_OK


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database-url",
        default=None,
        help="SQLAlchemy URL (default: EXOTWIN_DATABASE_URL, else SQLite var/exotwin.db)",
    )


def _author(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--by", default=getpass.getuser(), help="who makes the change (default: login name)"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``patients`` and its sub-commands to the ``exotwin`` parser."""
    parser = subparsers.add_parser("patients", help="patient profiles (add, list, show, ...)")
    sub = parser.add_subparsers(dest="patients_command", metavar="ACTION", required=True)

    add = sub.add_parser("add", help="store a new patient profile")
    add.add_argument("--json", dest="json_file", metavar="FILE", help="whole profile as JSON")
    add.add_argument("--code", help="pseudonymous clinic code (never a name)")
    add.add_argument("--side", choices=SIDES)
    add.add_argument("--finger", choices=FINGERS, default="index")
    add.add_argument("--hand-length-mm", type=float, help="wrist crease to middle fingertip")
    add.add_argument("--proximal-mm", type=float, help="measured proximal phalanx, mm")
    add.add_argument("--middle-mm", type=float, help="measured middle phalanx, mm")
    add.add_argument("--distal-mm", type=float, help="measured distal phalanx, mm")
    add.add_argument("--ashworth", choices=ASHWORTH_GRADES, default="0")
    add.add_argument("--notes", help="free text, no identifying data")
    add.add_argument("--note", help="reason for the change (kept in the history)")
    _author(add)
    _common(add)
    add.set_defaults(func=_command(_add))

    lst = sub.add_parser("list", help="list patients (latest versions)")
    lst.add_argument("--archived", action="store_true", help="list the archived patients instead")
    lst.add_argument("--json", action="store_true", help="machine-readable output")
    _common(lst)
    lst.set_defaults(func=_command(_list))

    show = sub.add_parser("show", help="show a patient (by id or clinic code)")
    show.add_argument("patient", help="patient id or clinic code")
    show.add_argument("--version", type=int, help="a given version (default: latest)")
    show.add_argument("--history", action="store_true", help="list every version")
    show.add_argument("--json", action="store_true", help="machine-readable output")
    show.add_argument("--fit", action="store_true", help="fit the device and report its reach")
    _common(show)
    show.set_defaults(func=_command(_show))

    export = sub.add_parser("export", help="write a patient and its history as JSON")
    export.add_argument("patient", help="patient id or clinic code")
    export.add_argument("-o", "--output", help="file to write (default: stdout)")
    _common(export)
    export.set_defaults(func=_command(_export))

    imp = sub.add_parser("import", help="read a patient exported with 'export'")
    imp.add_argument("file", help="the JSON file ('-' for stdin)")
    _author(imp)
    _common(imp)
    imp.set_defaults(func=_command(_import))
