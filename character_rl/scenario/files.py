"""What every generated scenario folder has in common: atomic creation, the .sumocfg, scenario.json."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from character_rl.atomic import new_mode
from character_rl.config import read_json
from character_rl.sim.binaries import run_netconvert, sumo_version

SCENARIO_FILE = "scenario.json"


def check_range(field: str, value: float, low: float | None = None, high: float | None = None,
                integer: bool = False) -> None:
    """Raise ValueError naming ``field`` and its allowed range when ``value`` falls outside it (or, with
    ``integer``, is not a whole number)."""
    ok = math.isfinite(value) and (low is None or value >= low) and (high is None or value <= high) and (
        not integer or int(value) == value)
    if not ok:
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{field}: must be {kind} in [{lo}, {hi}], got {value:g}")


def check_positive(field: str, value: float) -> None:
    """Raise ValueError naming ``field`` when ``value`` is not a finite number > 0."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{field}: must be a finite number > 0, got {value:g}")


def _make_temp_dir(out: Path) -> Path:
    """A fresh temporary folder beside ``out``; ValueError naming ``out`` when that is impossible, or when
    ``out`` is a folder with other things in it than a scenario (replacing it would delete them)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / SCENARIO_FILE).exists():
        raise ValueError(f"out: {out} is a folder that holds no scenario ({SCENARIO_FILE}) but other files; "
                         f"choose a new or empty folder, or an earlier scenario's, which is replaced")
    try:
        out.resolve().parent.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.resolve().parent))
    except OSError as exc:
        raise ValueError(f"out: cannot write the scenario folder {out} ({exc.strerror})") from exc


@contextmanager
def atomic_directory(out: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out`` (with the mode of a newly made folder,
    0777 less the umask, not mkdtemp's private 0700), on failure it vanishes."""
    tmp = _make_temp_dir(out)
    try:
        yield tmp
        os.chmod(tmp, new_mode(0o777))
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` (UTF-8, LF)."""
    path.write_text(text, encoding="utf-8", newline="\n")


def write_sumocfg(root: Path, name: str, net: str, route_files: list[str], step_length_s: float,
                  seed: int | None = None) -> str:
    """Write ``name.sumocfg`` that plain ``sumo -c`` and ``sumo-gui -c`` open (with SUMO's random ``seed`` when
    given: random departures and driver imperfection then repeat); return its file name."""
    cfg = f"{name}.sumocfg"
    random = "" if seed is None else f"""    <random_number>
        <seed value="{seed}"/>
    </random_number>
"""
    write_text(
        root / cfg,
        f"""<?xml version="1.0" encoding="UTF-8"?>
<configuration>
    <input>
        <net-file value="{net}"/>
        <route-files value="{",".join(route_files)}"/>
    </input>
    <time>
        <step-length value="{step_length_s:g}"/>
    </time>
    <processing>
        <time-to-teleport value="-1"/>
        <collision.action value="warn"/>
    </processing>
{random}</configuration>
""",
    )
    return cfg


def write_scenario_json(root: Path, params: dict[str, Any], files: dict[str, str], command: str,
                        netconvert_args: list[str]) -> None:
    """Record the parameters, SUMO version, files and the exact command in scenario.json."""
    record = {
        "params": params,
        "files": files,
        "sumo_version": sumo_version(),
        "command": command,
        "netconvert_args": netconvert_args,
    }
    write_text(root / SCENARIO_FILE, json.dumps(record, indent=2, sort_keys=True) + "\n")


def read_scenario(root: Path | str) -> dict[str, Any]:
    """Read a scenario folder's scenario.json; clear error when the folder is not a scenario."""
    path = Path(root) / SCENARIO_FILE
    if not path.exists():
        raise ValueError(f"scenario: {root} has no {SCENARIO_FILE}; make one with `character-rl scenario ring ...`")
    record = read_json(path, "scenario")
    if (not isinstance(record, dict) or not isinstance(record.get("params"), dict)
            or not isinstance(record.get("files"), dict) or "net" not in record["files"]):
        raise ValueError(f"scenario: {path} is not a scenario record (needs 'params' and 'files' with 'net'); "
                         "rebuild the folder with `character-rl scenario ...`")
    return record


def build_command(cli: list[str], spec: Any, cli_fields: set[str], builder: str, out: Path | str) -> str:
    """The command that builds ``spec`` (a frozen dataclass of defaults) at ``out``: the CLI line ``cli`` when
    every field that differs from its default is one the CLI takes (``cli_fields``), else the library call
    ``builder(spec, out)`` run by ``python -c`` (a spec made in Python may set fields the CLI has no option for)."""
    default = type(spec)()
    if all(f.name in cli_fields or getattr(spec, f.name) == getattr(default, f.name) for f in dataclasses.fields(spec)):
        return shlex.join(cli)
    module, name = type(spec).__module__, type(spec).__name__
    return shlex.join(["python", "-c", f"from {module} import {name}, {builder}; {builder}({spec!r}, {str(out)!r})"])


def write_network(root: Path, name: str, nodes_xml: str, edges_xml: str,
                  extra_args: list[str]) -> tuple[dict[str, str], list[str]]:
    """Write the plain-XML nodes and edges, run netconvert on them; return (files, the netconvert command)."""
    files = {"nodes": f"{name}.nod.xml", "edges": f"{name}.edg.xml", "net": f"{name}.net.xml"}
    write_text(root / files["nodes"], nodes_xml)
    write_text(root / files["edges"], edges_xml)
    args = ["--node-files", files["nodes"], "--edge-files", files["edges"], "--output-file", files["net"],
            "--no-turnarounds", "true", "--output.street-names", "false", *extra_args]
    run_netconvert(args, cwd=root)
    return files, ["netconvert", *args]


def finish_scenario(root: Path, name: str, files: dict[str, str], route_keys: list[str], step_length_s: float,
                    params: dict[str, Any], command: str, netconvert_command: list[str],
                    sumo_seed: int | None = None) -> None:
    """Write the .sumocfg (net + the route files named by ``route_keys``, SUMO's seed if given) and
    scenario.json."""
    routes = [files[k] for k in route_keys]
    files["sumocfg"] = write_sumocfg(root, name, files["net"], routes, step_length_s, sumo_seed)
    write_scenario_json(root, params, files, command, netconvert_command)


def build_scenario(out: Path, build: Callable[[Path], None]) -> Path:
    """Run ``build`` into a temporary folder and move it to ``out`` only when it succeeded."""
    with atomic_directory(out) as tmp:
        build(tmp)
    return out


def node_xml(node_id: str, radius_m: float, angle_rad: float) -> str:
    """A plain-XML `<node>` at polar coordinates (m, rad) around the origin."""
    x, y = radius_m * math.cos(angle_rad), radius_m * math.sin(angle_rad)
    return f'    <node id="{node_id}" x="{x:.3f}" y="{y:.3f}" type="priority"/>'


def arc_shape(radius_m: float, a0_rad: float, a1_rad: float, points: int) -> str:
    """A SUMO `shape` string: ``points`` segments along the arc from angle a0 to a1 (counter-clockwise)."""
    angles = [a0_rad + (a1_rad - a0_rad) * k / points for k in range(points + 1)]
    return " ".join(f"{radius_m * math.cos(a):.3f},{radius_m * math.sin(a):.3f}" for a in angles)
