"""The three layers import only downward, and no module reaches into another's private names.

model (tacpromp_torch/) <- world (sim/) <- application (tacpromp_app/, train.py, infer.py).
Read from the source (every import statement, at module level or inside a function), so an
import that only runs on some code path is caught too.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}

# third-party packages each layer may import (besides the standard library and its own package)
MODEL = {"torch", "numpy", "tqdm"}
# scipy: the executor's C2 joint path (sim.executor.retime_accel)
WORLD = MODEL | {"pybullet", "pybullet_data", "pybullet_utils", "pytorch_kinematics", "yaml",
                 "imageio", "scipy"}
# what the world may use of the model: the dataset format and the one rotation module
WORLD_FROM_MODEL = {"tacpromp_torch", "tacpromp_torch.data", "tacpromp_torch.orientation"}


def imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(absolute module, imported names, line) of every import in the file at ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            out.append((module, [a.name for a in node.names], node.lineno))
    return out


def modules(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def offences(path: Path, allowed_third_party: set, own: str, allowed_internal) -> list[str]:
    bad = []
    for module, names, line in imports(path):
        top = module.split(".")[0]
        where = f"{path.relative_to(ROOT)}:{line} imports {module}"
        if top in STDLIB or top == own:
            pass
        elif top in ("tacpromp_torch", "sim", "tacpromp_app", "train", "infer"):
            if not allowed_internal(module, names):
                bad.append(where)
        elif top not in allowed_third_party:
            bad.append(where)
        # private names of another module: `from x import _helper`
        private = [n for n in names if n.startswith("_") and not n.startswith("__")]
        if private and module != ".".join(path.relative_to(ROOT).with_suffix("").parts):
            bad.append(f"{where} private {private}")
    return bad


def test_model_layer_imports_only_torch_numpy_and_itself():
    bad = []
    for path in modules("tacpromp_torch"):
        third = MODEL | ({"lightning"} if path.name == "lightning.py" else set())
        bad += offences(path, third, "tacpromp_torch", lambda m, n: False)
    assert not bad, "\n".join(bad)


def test_world_layer_uses_only_the_dataset_format_and_rotations_of_the_model():
    def internal(module, names):
        if module == "tacpromp_torch":   # `from tacpromp_torch import X`: X must be allowed
            return all(n in ("data", "orientation", "Demonstration", "DemoDataset",
                             "load_dataset", "save_dataset") for n in names)
        return module in WORLD_FROM_MODEL
    bad = []
    for path in modules("sim"):
        bad += offences(path, WORLD, "sim", internal)
    assert not bad, "\n".join(bad)


def test_entry_points_do_not_import_each_other():
    for name, other in (("train.py", "infer"), ("infer.py", "train")):
        found = [m for m, _, _ in imports(ROOT / name) if m.split(".")[0] == other]
        assert not found, f"{name} imports {found}"


def test_no_private_names_across_application_modules():
    bad = []
    for path in modules("tacpromp_app") + [ROOT / "train.py", ROOT / "infer.py"]:
        bad += [b for b in offences(path, set(), "tacpromp_app", lambda m, n: True)
                if "private" in b]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("heavy", ["pybullet", "pytorch_kinematics", "matplotlib", "omegaconf",
                                   "hydra", "lightning"])
def test_importing_the_model_loads_no_world_or_framework_package(heavy):
    code = (f"import sys, tacpromp_torch, tacpromp_torch.selection, tacpromp_torch.checkpoint; "
            f"sys.exit(1 if {heavy!r} in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0, \
        f"import tacpromp_torch loads {heavy}"


def test_checker_sees_a_violation(tmp_path, monkeypatch):
    """The checker itself works: a planted upward import is reported."""
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    pkg = tmp_path / "tacpromp_torch"
    pkg.mkdir()
    (pkg / "bad.py").write_text("import numpy\nfrom sim.robot import Robot\n"
                                "from .em import _private\n")
    bad = offences(pkg / "bad.py", MODEL, "tacpromp_torch", lambda m, n: False)
    assert any("sim.robot" in b for b in bad)
    assert any("_private" in b for b in bad)
    assert not any("numpy" in b for b in bad)
