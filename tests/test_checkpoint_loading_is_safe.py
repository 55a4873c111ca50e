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



def test_training_checkpoints_are_memory_mapped_where_only_the_weights_are_read(tmp_path, monkeypatch):
    """A stage-1/2 checkpoint at the paper preset is 21.5 GiB, two thirds AdamW moments: the Video DiT
    loads of stages 2-3 (on every DDP rank) and ``read_checkpoint`` (predict, export, the NAVSIM agent)
    map the file instead of reading it whole; a torch without ``mmap`` (NAVSIM's 2.0.1) reads it."""
    import pytest
    import torch

    from drivelaw.checkpoint_files import read_checkpoint
    from drivelaw.lit.video import load_dit_weights

    path = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": {"dit.weight": torch.ones(2)}, "optimizer_states": [{"exp_avg": torch.zeros(2)}]}, path)
    real, seen = torch.load, []

    def spy(f, map_location=None, weights_only=False, mmap=None):
        seen.append({"weights_only": weights_only, "mmap": mmap})
        return real(f, map_location=map_location, weights_only=weights_only, mmap=mmap)

    monkeypatch.setattr(torch, "load", spy)
    assert read_checkpoint(path)["state_dict"]["dit.weight"].tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="not a drivelaw checkpoint"):
        load_dit_weights(torch.nn.Linear(1, 1), str(path))
    assert [(k["weights_only"], k.get("mmap")) for k in seen] == [(True, True)] * 2

    def old_load(f, map_location=None, weights_only=False):  # torch 2.0's signature
        return real(f, map_location=map_location, weights_only=weights_only)

    monkeypatch.setattr(torch, "load", old_load)
    assert read_checkpoint(path)["optimizer_states"][0]["exp_avg"].tolist() == [0.0, 0.0]
