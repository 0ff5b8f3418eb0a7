"""The `reftri` command line. Each subcommand lives in its own module, which defines
`configure_parser(parser)` and `run(args) -> int`; modules are imported when the
parser is built, so they must not import heavy libraries (pyvista, vtk) at top level.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

from reftri import __version__

#: subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "selftest": ("reftri.analysis.selftest", "check the kernel on analytic cases and print pass/fail"),
    "liggghts": ("reftri.cli.liggghts", "run a LIGGGHTS input through the library with the reference-simplex hook"),
    "dumps": ("reftri.cli.dumps", "process LIGGGHTS dump files after the run"),
    "watch": ("reftri.cli.dumps", "process LIGGGHTS dump files while the run writes them"),
    "bench": ("reftri.analysis.bench", "compare strain estimators: accuracy against time, stability"),
    "inspect": ("reftri.analysis.inspect_run", "make the paper's figures from a run folder"),
    "options": ("reftri.cli.options", "list every option of the engine, the hook and the dump post-hook"),
    "validate": ("reftri.analysis.validation", "check a biaxial run against its boundary conditions (eqs. 14, 17)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reftri",
        description="Reference-triangle (Fu & Dafalias) deformation measurement for YADE and LIGGGHTS runs.",
    )
    parser.add_argument("--version", action="version", version=f"reftri {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        mod = importlib.import_module(module)  # an import error is a bug: it must show, not hide the command
        p = sub.add_parser(name, help=help_text, description=help_text)
        configure = getattr(mod, f"configure_{name}", None) or mod.configure_parser
        configure(p)
        p.set_defaults(_run=getattr(mod, f"run_{name}", None) or mod.run)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
