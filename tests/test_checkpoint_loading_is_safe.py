"""Every checkpoint the package or its scripts load is read with ``weights_only=True``, said
explicitly: a checkpoint a user downloads cannot run code, whatever torch's default becomes."""

import re
from pathlib import Path

ROOT = Path(__file__).parents[1]
LOADS = re.compile(r"(torch\.load|\.load_from_checkpoint)\(")


def checkpoint_loads() -> list[tuple[str, str]]:
    """``(file:line, call text up to its closing parenthesis)`` of every load in src/ and scripts/."""
    found = []
    for path in sorted([*(ROOT / "src").rglob("*.py"), *(ROOT / "scripts").rglob("*.py")]):
        text = path.read_text()
        for match in LOADS.finditer(text):
            depth, end = 0, match.end() - 1
            for end in range(match.end() - 1, len(text)):
                depth += {"(": 1, ")": -1}.get(text[end], 0)
                if depth == 0:
                    break
            line = text.count("\n", 0, match.start()) + 1
            found.append((f"{path.relative_to(ROOT)}:{line}", text[match.start() : end + 1]))
    return found


def test_every_checkpoint_load_says_weights_only_true():
    loads = checkpoint_loads()
    assert any("navsim.py" in where for where, _ in loads)  # the scan sees the calls it must check
    unsafe = [where for where, call in loads if "weights_only=True" not in call]
    assert not unsafe, f"checkpoint loads without weights_only=True: {unsafe}"


def test_training_checkpoints_are_memory_mapped_where_only_the_weights_are_read():
    """A stage-1/2 checkpoint at the paper preset is 21.5 GiB, two thirds AdamW moments: the Video DiT
    loads of stages 2-3 (on every DDP rank) and ``read_checkpoint`` (predict, export, the notebook
    facade) map the file instead of reading it whole."""
    sites = [(where, call) for where, call in checkpoint_loads()
             if (where.startswith("src/drivelaw/lit/video.py") and "checkpoint_path" in call)
             or (where.startswith("src/drivelaw/checkpoint_files.py") and "torch.load(file" in call)]  # fmt: skip
    assert len(sites) == 2, sites
    assert all("mmap=True" in call for _, call in sites), sites
