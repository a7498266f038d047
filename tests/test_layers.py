"""Layers without backward arrows: nothing under ``consistentex/`` imports prefect, dask,
distributed, ``consistentex.tasks`` or ``consistentex.flows`` (DESIGN.md, issue 9)."""

import ast
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LIB = REPO / "consistentex"
FORBIDDEN = ("prefect", "prefect_dask", "dask", "distributed", "consistentex.tasks", "consistentex.flows")


def _library_modules() -> list[str]:
    mods = []
    for p in sorted(LIB.rglob("*.py")):
        rel = p.relative_to(REPO).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods.append(".".join(parts))
    return mods


def _forbidden(name: str) -> bool:
    return any(name == f or name.startswith(f + ".") for f in FORBIDDEN)


def test_no_library_source_names_a_forbidden_import():
    """Static scan, relative imports resolved (``from ..tasks import x`` counts too)."""
    found = []
    for p in sorted(LIB.rglob("*.py")):
        pkg = ".".join(p.relative_to(REPO).with_suffix("").parts[:-1])
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            found += [f"{p.relative_to(REPO)}:{node.lineno} {n}" for n in names if _forbidden(n)]
    assert not found, found


def test_importing_every_library_module_loads_no_forbidden_package():
    """Dynamic check in a fresh interpreter: import each module, list what got loaded."""
    mods = _library_modules()
    assert "consistentex.mesh" in mods and "consistentex.cli" not in mods
    code = (
        "import importlib, json, sys\n"
        f"mods = {mods!r}\n"
        f"bad = {FORBIDDEN!r}\n"
        "out = {}\n"
        "for m in mods:\n"
        "    importlib.import_module(m)\n"
        "    out[m] = sorted(k for k in sys.modules if any(k == b or k.startswith(b + '.') for b in bad))\n"
        "print(json.dumps(out))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    loaded = json.loads(r.stdout.strip().splitlines()[-1])
    offenders = {m: v for m, v in loaded.items() if v}
    assert not offenders, offenders


def test_the_console_script_points_at_the_flows_cli():
    import tomllib

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["consistentex"] == "consistentex.flows.cli:main"
    assert not (LIB / "cli.py").exists()
    from consistentex.flows.cli import main  # noqa: F401  (importable under the installed name)
