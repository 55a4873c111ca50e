"""The two ``drivelaw preprocess`` modules share :mod:`drivelaw.commands.shard_encoding`, never each other."""

import ast
from pathlib import Path

COMMANDS = Path(__file__).parents[1] / "src" / "drivelaw" / "commands"


def imported_modules(name: str) -> set[str]:
    tree = ast.parse((COMMANDS / f"{name}.py").read_text())
    return {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)} | {
        alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names
    }


def test_preprocess_planning_and_shard_encoding_do_not_import_preprocess():
    assert "drivelaw.commands.preprocess" not in imported_modules("preprocess_planning")
    assert not {"drivelaw.commands.preprocess", "drivelaw.commands.preprocess_planning"} & imported_modules("shard_encoding")
