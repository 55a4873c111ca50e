"""The packages' layers: data never imports the models (nor what trains them), the models never
import the data, so either can be read, tested and reused without the other. Imports inside
functions count too."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "src" / "drivelaw"
ABOVE = ("drivelaw.lit", "drivelaw.callbacks", "drivelaw.commands", "drivelaw.experiments", "drivelaw.api")
FORBIDDEN = {"data": ("drivelaw.models", *ABOVE), "models": ("drivelaw.data", *ABOVE)}


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module and not node.level}
    found |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    relative = [node for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level]
    assert not relative, f"{path}: relative imports ({len(relative)}); the layer check reads absolute ones"
    return found


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_of_the_other(layer):
    crossings = [
        f"{path.relative_to(PACKAGE)} imports {name}"
        for path in sorted((PACKAGE / layer).rglob("*.py"))
        for name in sorted(imports_of(path))
        if name.startswith(FORBIDDEN[layer])
    ]
    assert crossings == []
