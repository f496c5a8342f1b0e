"""The layout shows who may import whom (issue: one room per stage of the data flow).

``calib`` imports nothing else of the project; the simulated world (``sim.world``,
``sim.devices``) imports ``calib`` only for the robot file, the parameter names, the
writer and the OCT contract, never its kinematics or solvers (measurements come from
MuJoCo); the studies import both; only the CLI imports ``fkcal.cli``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# What the world may use of calib: contracts, not kinematics.
WORLD_MAY_IMPORT = {"calib.errors", "calib.io", "calib.parameters", "calib.robot", "calib.oct", "calib.oct.volume",
                    "calib.oct.draw"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def _modules(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", _modules("calib"), ids=lambda p: str(p.relative_to(ROOT)))
def test_calib_stands_alone(path):
    bad = {m for m in _imports(path) if m.split(".")[0] in ("sim", "fkcal", "scenes")}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", _modules("sim/world") + _modules("sim/devices"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_world_uses_calib_only_for_contracts(path):
    used = {m for m in _imports(path) if m.split(".")[0] == "calib"}
    assert used <= WORLD_MAY_IMPORT, f"{path.relative_to(ROOT)} imports {sorted(used - WORLD_MAY_IMPORT)}"
    assert not {m for m in _imports(path) if m.startswith(("sim.studies", "fkcal"))}


@pytest.mark.parametrize("path", _modules("sim/devices"), ids=lambda p: str(p.relative_to(ROOT)))
def test_devices_sit_below_the_world(path):
    assert not {m for m in _imports(path) if m.startswith("sim.world")}


@pytest.mark.parametrize("folder", ["calib", "sim"])
def test_only_the_cli_imports_the_cli(folder):
    for path in _modules(folder):
        assert not {m for m in _imports(path) if m.startswith("fkcal")}, path


def test_the_layout_check_can_fail(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("from sim.world import World\nimport fkcal.cli\n")
    assert _imports(bad) == {"sim.world", "fkcal.cli"}


def test_the_cli_parser_imports_no_numerics():
    """``fkcal --help`` and ``--version`` stay fast: building the parser loads neither numpy
    nor MuJoCo, OpenCV, trimesh or matplotlib (they load in the commands that use them)."""
    import subprocess
    import sys

    code = ("import sys; import fkcal.cli as c; c.build_parser(); "
            "print(sorted(m for m in ('numpy', 'scipy', 'mujoco', 'cv2', 'trimesh', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"


def test_cli_parameter_sets_match_the_library():
    from calib.parameters import PARAMETER_SETS
    from fkcal.cli.calibrate import PARAMETER_SETS as CLI_SETS

    assert CLI_SETS == PARAMETER_SETS
