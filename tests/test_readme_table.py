"""README.md's "Measured" table is bench/readme_table.py's output from bench/results (a drift test), and says how
each result was measured (bench/results_io.py's run block)."""

from __future__ import annotations

import datetime as dt
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench(name: str) -> ModuleType:
    """A module of bench/, loaded from its file (bench/ is not put on sys.path: its names would shadow others)."""
    key = f"_bench_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "bench" / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


def test_readme_table_is_the_scripts_output() -> None:
    rt = _bench("readme_table")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert readme.count(rt.BEGIN) == 1 and readme.count(rt.END) == 1
    table = readme.split(rt.BEGIN, 1)[1].split(rt.END, 1)[0]
    assert table == "\n" + rt.render(), (
        "README.md's Measured table is stale: run .venv/bin/python bench/readme_table.py --write"
    )
    assert rt.main(["--check"]) == 0


def test_every_results_file_is_in_the_table() -> None:
    rt = _bench("readme_table")
    table = rt.render()
    stored = {
        p.relative_to(ROOT / "bench" / "results").as_posix() for p in (ROOT / "bench" / "results").rglob("*.json")
    }
    assert stored, "no stored results"
    missing = sorted(name for name in stored if f"`{name}`:" not in table)
    assert not missing, f"results with no row in the README table: {missing}"


def test_the_3d_view_baseline_quotes_camera_figures() -> None:
    """The viser per-client-setter baseline quotes that run's camera figures, not its scene (tip) figures."""
    rt = _bench("readme_table")
    scene = json.loads((ROOT / "bench/results/scene.json").read_text(encoding="utf-8"))
    handle = next(r for r in scene["runs"] if r["mode"] == "fly-through" and r["camera_path"] == "handle")
    row = next(line for line in rt.render().splitlines() if line.startswith("| 3D view"))
    assert f"{100 * handle['camera_delivered']:.1f} %, p99 {handle['camera_delay_ms_p99']:.0f} ms" in row
    if f"{100 * handle['scene_delivered']:.1f}" != f"{100 * handle['camera_delivered']:.1f}":
        assert f"{100 * handle['scene_delivered']:.1f} %" not in row


def test_written_results_carry_date_load_and_quick(tmp_path: Path) -> None:
    io, rt = _bench("results_io"), _bench("readme_table")
    path = io.write_results(tmp_path / "x.json", {"results": {"a": 1}, "run": "replaced"}, quick=True)
    data = json.loads(path.read_text(encoding="utf-8"))
    run = data["run"]
    assert data["results"] == {"a": 1} and run["quick"] is True and len(run["load_average_1_5_15"]) == 3
    date = dt.datetime.fromisoformat(run["date_utc"].replace("Z", "+00:00"))
    assert date.tzinfo is not None and abs(dt.datetime.now(dt.UTC) - date) < dt.timedelta(days=1)
    label = rt.run_label("x.json", data)
    assert label == f"`x.json`: {run['date_utc'][:10]}, load {run['load_average_1_5_15'][0]:.1f}, --quick"
    assert rt.run_label("old.json", {"quick": False}) == "`old.json`: date not recorded, load not recorded, full run"
    assert rt.run_label("old.json", {}) == "`old.json`: date not recorded, load not recorded, mode not recorded"


def test_a_readme_without_markers_is_a_clear_error() -> None:
    rt = _bench("readme_table")
    with pytest.raises(SystemExit, match="markers"):
        rt.replace_table("# no table here\n", "| a |\n")
