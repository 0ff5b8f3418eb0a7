"""Command-line options of the simulator adapters (`reftri liggghts`, `reftri dumps`, `reftri watch`).

The flags are made from `reftri.core.config.TrackerConfig`'s fields (help, unit, default, choices), so every
adapter offers the same choices and each option is defined once. A few flags map to an option in their own
way: ``--region`` and ``--middle`` (regions), ``--keep-rattlers`` (exclude_rattlers off), ``--dim``.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Dict, List, Optional

import numpy as np

from reftri.core.config import GROUPS, TrackerConfig, default_of, default_text, iter_options
from reftri.core.frame import Frame
from reftri.core.regions import Box

#: flags that are not a field of TrackerConfig of the same name (the lead sets them from the parsed args)
_SPECIAL = ("--region", "--middle", "--keep-rattlers", "--dim")


def _type_of(f: dataclasses.Field):
    d = f.default
    t = str(f.type)
    if t.startswith("List[") or t.startswith("list["):  # repeatable (action='append'): the element type
        t = t[5:]
    if "int" in t and "float" not in t:
        return int
    if "float" in t:
        return float
    if isinstance(d, bool) or "bool" in t:
        return None
    return str


def add_tracker_options(p: argparse.ArgumentParser) -> None:
    """The options of TrackerConfig that have a flag, grouped as in the README's table."""
    groups = {g: p.add_argument_group(title) for g, title in GROUPS.items()}
    for f in iter_options():
        m = f.metadata
        flag = m.get("cli")
        if not flag:
            continue
        g = groups[m["group"]]
        unit = f" [{m['unit']}]" if m.get("unit") else ""
        default = default_text(f)
        if f.name == "rate":  # the adapters choose velocity when the frames have velocities
            g.add_argument(flag, choices=m["choices"], default=None,
                           help=f"{m['help']} (default: velocity when the frames have velocities)")
            continue
        kind = _type_of(f)
        if kind is None:
            kw: Dict[str, Any] = dict(dest=f.name, action="store_true", help=f"{m['help']}{unit}")
        else:
            req = f.name == "out"
            kw = dict(dest=f.name, type=kind, default=None if req else f.default, required=req,
                      choices=m.get("choices"),
                      help=f"{m['help']}{unit}" + ("" if req or f.default is None else f" (default {default})"))
        g.add_argument(*m.get("aliases", ()), flag, **kw)
        for old in m.get("deprecated", ()):  # renamed flags keep working
            g.add_argument(old, **{**kw, "required": False, "help": f"deprecated name of {flag}"})
    s = groups["statistics"]
    s.add_argument("--region", action="append", default=[], metavar="NAME=X0,Y0,X1,Y1",
                   help="a statistics window (axis-aligned box; 6 numbers in 3D); repeatable")
    s.add_argument("--middle", nargs=2, type=float, default=None, metavar=("FX", "FY"),
                   help="add a region 'middle': the central FX x FY fraction of the first frame's particle "
                        "bounding box (a fixed window away from bulging sides, paper fig. 8b)")
    v = groups["vertices"]
    v.add_argument("--keep-rattlers", action="store_true",
                   help="do not exclude particles with fewer than --min-contacts contacts (needs a contact count)")
    v.add_argument("--dim", type=int, choices=[2, 3], default=None,
                   help="2 for quasi-2D scenes (one layer of spheres at z = 0), 3, or automatic")


def add_options(p: argparse.ArgumentParser, of: Any) -> None:
    """The flags of an adapter's options dataclass (`reftri.core.adapter_config`), in an argument group.

    Types from the field's annotation; a bool option is a switch (store_true, or store_false when it is True
    by default: ``--no-check-order``); `argparse` metadata adds keywords (nargs, action, metavar);
    deprecated flags work and say so in their help.
    """
    for g, title in of.GROUPS.items():
        grp = p.add_argument_group(title)
        for f in iter_options(g, of):
            m = f.metadata
            if not m.get("cli"):
                continue
            unit = f" [{m['unit']}]" if m.get("unit") else ""
            extra = dict(m.get("argparse") or {})
            flags = [*m.get("aliases", ()), m["cli"]]
            kw: Dict[str, Any] = dict(dest=f.name, help=f"{m['help']}{unit}")
            kind = _type_of(f)
            if kind is None:
                kw["action"] = "store_false" if f.default is True else "store_true"
            else:
                if "action" not in extra or extra["action"] != "store_true":
                    kw["type"] = kind
                kw["default"] = default_of(of, f.name)
                if m.get("choices"):
                    kw["choices"] = m["choices"]
                if f.default not in (None, dataclasses.MISSING) and extra.get("action") != "append":
                    kw["help"] += f" (default {default_text(f)})"
            kw.update(extra)
            grp.add_argument(*flags, **kw)
            for old in m.get("deprecated", ()):
                grp.add_argument(old, **{**kw, "help": f"deprecated name of {m['cli']}"})


def adapter_options(args: argparse.Namespace, of: Any) -> Any:
    """The options dataclass `of` filled from parsed arguments (every field that has a flag)."""
    return of(**{f.name: getattr(args, f.name) for f in iter_options(None, of) if hasattr(args, f.name)})


def parse_regions(specs: List[str]) -> Dict[str, Box]:
    out: Dict[str, Box] = {}
    for spec in specs:
        try:
            name, vals = spec.split("=", 1)
            nums = [float(v) for v in vals.split(",")]
        except ValueError:
            raise SystemExit(f"--region {spec!r}: expected NAME=X0,Y0,X1,Y1 (or 6 numbers in 3D)")
        k = len(nums) // 2
        if len(nums) not in (4, 6):
            raise SystemExit(f"--region {spec!r}: expected 4 numbers (2D box) or 6 (3D box), got {len(nums)}")
        out[name] = Box(nums[:k], nums[k:])
    return out


def middle_box(frame: Frame, fx: float, fy: float) -> Box:
    """The central fx x fy fraction of the frame's particle bounding box (in x and y)."""
    lo = frame.x[:, :2].min(axis=0)
    hi = frame.x[:, :2].max(axis=0)
    c = 0.5 * (lo + hi)
    h = 0.5 * (hi - lo) * np.array([fx, fy])
    return Box(c - h, c + h)


def tracker_config(args: argparse.Namespace, *, has_velocities: bool, first: Optional[Frame] = None,
                   **overrides: Any) -> TrackerConfig:
    """The TrackerConfig of parsed arguments (every flagged field by name, plus the special flags)."""
    regions = parse_regions(args.region)
    if args.middle is not None:
        if first is None:
            raise SystemExit("--middle needs a first frame")
        regions["middle"] = middle_box(first, *args.middle)
    rate = args.rate or ("velocity" if has_velocities else "increment")
    if rate == "velocity" and not has_velocities:
        raise SystemExit("--rate velocity: the frames have no velocities (dump vx vy vz, or use --rate increment)")
    kw: Dict[str, Any] = {f.name: getattr(args, f.name) for f in iter_options()
                          if f.metadata.get("cli") and f.name != "rate" and hasattr(args, f.name)}
    kw.update(rate=rate, regions=regions, exclude_rattlers=not args.keep_rattlers)
    kw.update(overrides)
    try:
        return TrackerConfig(**kw)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}")


# ------------------------------------------------------------------------------- `reftri options`
def configure_parser(p: argparse.ArgumentParser) -> None:
    from reftri.core.adapter_config import ADAPTER_OPTIONS

    p.add_argument("--markdown", action="store_true", help="the README's Markdown table")
    p.add_argument("--readme", default=None, metavar="README.md",
                   help="rewrite every generated table of this file (between <!-- NAME:begin/end --> markers)")
    p.add_argument("--of", choices=["tracker", *ADAPTER_OPTIONS], default="tracker",
                   help="whose options: tracker (TrackerConfig, every adapter's; default), engine (the YADE "
                        "engine's own keywords), liggghts, dumps, watch (those commands' own flags)")


#: the README's generated tables: marker (between <!-- NAME:begin --> and <!-- NAME:end -->) -> `--of` name
README_TABLES = {"options": "tracker", "engine-options": "engine", "liggghts-options": "liggghts",
                 "dumps-options": "dumps", "watch-options": "watch"}


def update_readme(text: str) -> str:
    """`text` (the README) with every generated table replaced by the registry's (`reftri options --readme`)."""
    import re

    for marker, name in README_TABLES.items():
        pattern = re.compile(rf"(<!-- {marker}:begin -->\n)(.*?)(<!-- {marker}:end -->)", re.S)
        if not pattern.search(text):
            raise ValueError(f"README has no <!-- {marker}:begin --> ... <!-- {marker}:end --> block")
        text = pattern.sub(lambda m: m.group(1) + option_table_of(name) + m.group(3), text)
    return text


def option_table_of(name: str, markdown: bool = True) -> str:
    """The option table of `name` ('tracker' or a key of ADAPTER_OPTIONS), as `reftri options --of` prints it."""
    from reftri.core.adapter_config import ADAPTER_OPTIONS
    from reftri.core.config import options_table

    if name == "tracker":
        return options_table(markdown=markdown)
    return options_table(markdown=markdown, of=ADAPTER_OPTIONS[name], keyword="keyword" if name == "engine" else "name")


def run(args: argparse.Namespace) -> int:
    if args.readme:
        from pathlib import Path

        path = Path(args.readme)
        path.write_text(update_readme(path.read_text()))
        print(f"reftri options: the generated tables of {path} rewritten from the registry")
        return 0
    print(option_table_of(args.of, markdown=args.markdown), end="")
    return 0
