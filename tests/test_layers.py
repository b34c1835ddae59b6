"""The package's layers point one way, and no module reaches into another's private names.

Layers, each importing only itself and those before it: core (geometry, image I/O, the model,
the line refinement, the calibrator, shared backends) <- data and training <- evaluation <- apps
<- web (the study and the calibration service) <- the command line (the ``photocal.cli``
package, and ``photocal/__main__.py``, its ``python -m photocal``). The package itself
(``photocal/__init__.py``) is the facade of the public names and may name any layer.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "photocal"
LAYERS = ("core", "data", "eval", "apps", "web", "cli")


def layer(module: str) -> str:
    parts = module.split(".")[1:] or [""]
    if parts[0] in ("cli", "__main__"):
        return "cli"
    if parts[0] in ("data", "training"):
        return "data"
    return {"eval": "eval", "apps": "apps", "study": "web", "service": "web"}.get(parts[0], "core")


def _imports():
    """(importing module, imported module, names) for every relative import in the package."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = parts[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ((node.module,) if node.module else ()))
                yield module, target, [a.name for a in node.names]


def test_the_layer_rule_itself():
    assert layer("photocal.camera") == "core" and layer("photocal.training.train") == "data"
    assert layer("photocal.apps.insert") == "apps" and layer("photocal.cli.apps") == "cli"
    assert layer("photocal.__main__") == "cli"
    assert len(list(_imports())) > 50


@pytest.mark.parametrize("rule", ["one way", "no private names"])
def test_imports_keep_the_layers(rule):
    bad = []
    for module, target, names in _imports():
        if rule == "one way":
            if module == "photocal":  # the package's facade re-exports public names, lazily
                continue
            for name in names:  # "from . import x" imports the module photocal.x
                full = f"{target}.{name}" if target == "photocal" else target
                if LAYERS.index(layer(full)) > LAYERS.index(layer(module)):
                    bad.append(f"{module} ({layer(module)}) imports {full} ({layer(full)})")
        else:
            bad += [
                f"{module} imports {target}.{n}"
                for n in names
                if n.startswith("_") and not n.startswith("__")
            ]
    assert not bad, "\n".join(bad)
