"""Every third-party module imported anywhere in src/ is declared in pyproject.toml."""

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared(pyproject: Path) -> set[str]:
    """Distribution names in [project] dependencies (the runtime ones, not the extras)."""
    reqs = tomllib.loads(pyproject.read_text())["project"].get("dependencies", [])
    return {_norm(re.split(r"[\s\[<>=!~;@]", r.strip(), maxsplit=1)[0]) for r in reqs}


def _imports(src: Path) -> dict[str, str]:
    """Top-level module name -> first file importing it (absolute imports, at any depth:
    function-local imports included)."""
    out: dict[str, str] = {}
    for path in sorted(src.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                out.setdefault(n.split(".")[0], str(path.relative_to(src)))
    return out


def undeclared(src: Path, pyproject: Path) -> list[str]:
    dists = importlib.metadata.packages_distributions()
    declared = _declared(pyproject)
    own = {p.name for p in src.iterdir() if p.is_dir()}
    problems = []
    for mod, where in sorted(_imports(src).items()):
        if mod in sys.stdlib_module_names or mod in own or mod == "__future__":
            continue
        names = {_norm(d) for d in dists.get(mod, [])}
        if not names:
            problems.append(f"{mod} (imported in {where}) belongs to no installed distribution")
        elif not names & declared:
            problems.append(f"{mod} (imported in {where}; distribution "
                            f"{'/'.join(sorted(names))}) is not in [project] dependencies")
    return problems


def test_every_imported_module_is_declared():
    problems = undeclared(ROOT / "src", ROOT / "pyproject.toml")
    assert not problems, "\n".join(problems)


def test_an_undeclared_import_is_reported(tmp_path):
    pkg = tmp_path / "src" / "mypkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("import json\nfrom mypkg import x\nfrom . import y\n")
    (pkg / "m.py").write_text("def f():\n    import numpy.linalg\n    from scipy import stats\n")
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "mypkg"\ndependencies = ["numpy>=2"]\n'
        '[project.optional-dependencies]\ndev = ["scipy"]\n')
    problems = undeclared(tmp_path / "src", tmp_path / "pyproject.toml")
    assert len(problems) == 1 and problems[0].startswith("scipy (imported in mypkg/m.py")
