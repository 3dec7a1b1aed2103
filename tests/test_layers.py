"""The packages' layers: joint_firmware at the bottom, host_tools above it, hil_sim on top; nothing imports
upward (also not inside a function), and no two hil_sim modules import each other."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYER = {"arm_description": 0, "joint_firmware": 0, "host_tools": 1, "hil_sim": 2}


def _imports(path: Path) -> set[str]:
    """Every module a file imports (absolute names; relative ones resolved within its package)."""
    pkg = path.parent.name
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg + ("." + node.module if node.module else "")
                out |= {base} if node.module else {f"{pkg}.{a.name}" for a in node.names}
            else:
                out.add(node.module)
    return out


def test_no_package_imports_a_layer_above_it():
    bad = []
    for pkg, level in LAYER.items():
        for path in sorted((ROOT / pkg).glob("*.py")):
            for mod in _imports(path):
                top = mod.split(".")[0]
                if top in LAYER and LAYER[top] > level:
                    bad.append(f"{pkg}/{path.name} imports {mod}")
    assert not bad, bad
    assert _imports(ROOT / "host_tools" / "cli.py") & {"hil_sim", "hil_sim.rerun"} == set()


def test_no_two_simulator_modules_import_each_other():
    mods = {p.stem: {m.split(".")[1] for m in _imports(p) if m.startswith("hil_sim.")}
            for p in (ROOT / "hil_sim").glob("*.py")}
    cycles = sorted({tuple(sorted((a, b))) for a, deps in mods.items() for b in deps if a in mods.get(b, ())})
    assert not cycles, cycles


def test_jointctl_starts_without_numba_or_pinocchio():
    """The host tool only builds and checks frames: importing its CLI loads neither the compiler (numba,
    about 0.5 s) nor the dynamics library; `jointctl monitor` imports the compiled E2E monitors itself."""
    import subprocess
    import sys
    code = ("import sys, host_tools.cli; "
            "print(sorted(m for m in ('numba', 'pinocchio', 'llvmlite') if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", p.stdout
