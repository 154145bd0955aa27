"""``slicerd profile``: PrusaSlicer-family profiles and vendor presets as slicerd profiles.

``list`` shows a vendor bundle's printers (and, for one printer, the filaments and prints
that fit it), ``import`` writes a slicerd profile YAML from a PrusaSlicer config or bundle
presets, ``flatten`` the resolved presets as one flat INI for ``prusa-slicer --load``
(docs/profiles.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from daemon.prusa_profiles import (ProfileError, bundle_names, bundles_dir, flat_ini,
                                   load_bundle, read_ini, select, select_file)


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "profile", help="PrusaSlicer profiles and vendor presets: list, import, flatten",
        description="Bring PrusaSlicer (SuperSlicer, OrcaSlicer INI) profiles and the installed "
                    "vendor presets in as slicerd profiles.")
    sub = p.add_subparsers(dest="profile_command", metavar="ACTION")

    def presets(q, config_file: bool) -> None:
        if config_file:
            q.add_argument("ini", nargs="?", metavar="CONFIG.ini",
                           help="a PrusaSlicer config (File > Export > Export Config) or config "
                                "bundle; without it --bundle")
        q.add_argument("--bundle", metavar="NAME", help="an installed vendor bundle "
                                                          "(PrusaResearch, Creality, ...)")
        q.add_argument("--bundles", metavar="DIR",
                       help="the vendor bundles' folder (default: $SLICERD_PRUSA_BUNDLES or "
                            "/usr/share/PrusaSlicer/profiles)")
        q.add_argument("--printer", metavar="NAME", help="printer preset")
        q.add_argument("--filament", metavar="NAME",
                       help="filament preset (default: the printer's default)")
        q.add_argument("--print", dest="print_name", metavar="NAME",
                       help="print preset (default: the printer's default)")

    q = sub.add_parser("list", help="the bundles, a bundle's printers, or what fits one printer")
    presets(q, False)
    q.set_defaults(func=run_list)
    q = sub.add_parser("import", help="write a slicerd profile YAML")
    presets(q, True)
    q.add_argument("-o", "--output", metavar="NAME.yaml", help="where to write (default: stdout)")
    q.set_defaults(func=run_import)
    q = sub.add_parser("flatten", help="write the resolved presets as one flat PrusaSlicer INI")
    presets(q, True)
    q.add_argument("-o", "--output", metavar="FLAT.ini", help="where to write (default: stdout)")
    q.set_defaults(func=run_flatten)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_list(args) -> int:
    folder = bundles_dir(args.bundles)
    if not args.bundle:
        for name in bundle_names(folder):
            print(name)
        return 0
    bundle = load_bundle(folder, args.bundle)
    if not args.printer:
        for name in bundle.names("printer"):
            print(name)
        return 0
    printer = bundle.find("printer", args.printer)
    print(f"printer: {printer}")
    for group in ("print", "filament"):
        fitting = [n for n in bundle.names(group) if bundle.compatible(group, n, printer)]
        print(f"{group}s that fit ({len(fitting)}):")
        for name in fitting:
            condition = bundle.resolved(group, name).get("compatible_printers_condition", "")
            print(f"  {name}" + (f"   [{condition.strip()}]" if condition.strip() else ""))
    return 0


def _selection(args):
    if getattr(args, "ini", None):
        if args.bundle:
            raise ProfileError("give a CONFIG.ini or --bundle, not both")
        return select_file(read_ini(args.ini), args.printer, args.filament, args.print_name)
    if not args.bundle:
        raise ProfileError("give a CONFIG.ini, or --bundle NAME --printer NAME")
    if not args.printer:
        raise ProfileError(f"--bundle {args.bundle}: give --printer (slicerd profile list "
                           f"--bundle {args.bundle} lists them)")
    bundle = load_bundle(bundles_dir(args.bundles), args.bundle)
    return select(bundle, args.printer, args.filament, args.print_name)


def _write(text: str, output: str | None) -> None:
    if output is None:
        sys.stdout.write(text)
        return
    try:
        Path(output).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ProfileError(f"{output}: cannot write: {exc.strerror or exc}") from None


def run_import(args) -> int:
    from daemon.profile_import import render_import

    text, mapped, unmapped = render_import(_selection(args))
    _write(text, args.output)
    for warning in mapped.warnings:
        print(f"slicerd: warning: {warning}", file=sys.stderr)
    if args.output:
        print(f"slicerd: wrote {args.output}; {len(unmapped)} PrusaSlicer keys not mapped "
              f"(listed at its end)", file=sys.stderr)
    return 0


def run_flatten(args) -> int:
    _write(flat_ini(_selection(args)), args.output)
    return 0
