"""What a conversion did, kept beside its shards: ``<out>/convert-<source>.manifest.json``.

A converter rerun on the same output folder used to resume by file existence alone, so a rerun
with another ``--fps`` or size silently kept the old shards, scenes added to the dataset shifted
the shard indices under the kept shards, and the skips of earlier runs were forgotten. The
manifest records:

- ``parameters``: the converter, its root and its own options (``Converter.options``: clip
  length, camera, map radius, meta file, ...), the encoding options and units per shard;
- ``listings``: per split, the number of units and a digest of their sorted names (the shard
  plan follows from it);
- ``shards``: per written shard, its clip count and the ``(key, reason)`` of what it skipped.

A rerun with other parameters (``--fps`` or ``--clip-seconds`` alike), or a split whose listing
changed, is refused naming the difference; ``--overwrite`` deletes this source's shards of the planned splits and starts again.
A rerun with the same ones resumes, and its report includes the skips of the shards it kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path

from drivelaw.data.shard_index import index_path, write_atomically

log = logging.getLogger(__name__)
SCHEMA = "drivelaw.convert-manifest/2"
OLD_SCHEMA = "drivelaw.convert-manifest/1"
"""Written before the converters recorded their own options (clip length, camera, ...): its
``parameters.options`` is always empty, so only the other parameters can be checked."""


def listing(groups: list[tuple[int, tuple]]) -> dict:
    """``{"units": N, "digest": sha256 of the sorted unit names}`` of one split's shard plan."""
    names = sorted(unit.name for _, units in groups for unit in units)
    return {"units": len(names), "digest": hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]}


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    changed = []
    for key in sorted(set(old) | set(new)):
        before, after = old.get(key), new.get(key)
        if isinstance(before, dict) and isinstance(after, dict):
            changed += _differences(before, after, f"{prefix}{key}.")
        elif before != after:
            changed.append(f"{prefix}{key} {before!r} -> {after!r}")
    return changed


class ConversionManifest:
    def __init__(self, path: Path, record: dict) -> None:
        self.path = path
        self.record = record

    @classmethod
    def open(cls, out_dir: Path, converter, options, units_per_shard: int, plan: dict, overwrite: bool = False):
        """The manifest of ``converter``'s shards in ``out_dir``, checked against this run (see the
        module docstring); raises :class:`~drivelaw.data.convert.common.DatasetError` on a mismatch."""
        from drivelaw.data.convert.common import DatasetError

        path = out_dir / f"convert-{options.source}.manifest.json"
        parameters = json.loads(json.dumps({
            "converter": type(converter).__name__,
            "root": str(converter.root.resolve()),
            "options": converter.options,
            "encoding": dataclasses.asdict(options),
            "units_per_shard": units_per_shard,
        }, default=str))  # fmt: skip
        listings = {split: listing(groups) for split, groups in plan.items()}
        old = json.loads(path.read_text()) if path.is_file() else None
        if overwrite:
            for split in plan:
                for shard in out_dir.glob(f"{split}-{options.source}-*.tar"):
                    index_path(shard).unlink(missing_ok=True)
                    shard.unlink()
            if old is not None:
                kept = {k: v for k, v in old["shards"].items() if k.split("-")[0] not in plan}
                if kept and _differences(old["parameters"], parameters):
                    log.warning("--overwrite redoes the %s split(s) only; %d shard(s) of other splits in %s keep their old "
                                "parameters: convert those splits with --overwrite too", ", ".join(plan), len(kept), out_dir)
                old = {**old, "shards": kept}
        elif old is not None:
            before, now = old["parameters"], parameters
            if old.get("schema") == OLD_SCHEMA:
                log.warning("%s was written by an older drivelaw that did not record the %s options; the kept shards "
                            "are assumed to match this run's (%s): if not, convert again with --overwrite",
                            path, type(converter).__name__, json.dumps(parameters["options"]))
                before = {k: v for k, v in before.items() if k != "options"}
                now = {k: v for k, v in now.items() if k != "options"}
                now["encoding"] = {k: v for k, v in now["encoding"].items() if k in before.get("encoding", {})}
            changed = _differences(before, now)
            for split, now in listings.items():
                then = old["listings"].get(split)
                if then is not None and then != now:
                    changed.append(f"the {split} listing ({then['units']} units then, {now['units']} now, or other names)")
            if changed:
                raise DatasetError(
                    f"{out_dir} holds {options.source} shards converted otherwise ({'; '.join(changed)}): rerun with the "
                    f"parameters of {path.name} to resume, or add --overwrite to delete those shards and convert again"
                )
        elif any(out_dir.glob(f"*-{options.source}-*.tar")):
            log.warning("%s holds %s shards without a manifest (an older drivelaw): they are kept as they are, "
                        "unchecked against this run's parameters", out_dir, options.source)
        record = {
            "schema": SCHEMA,
            "parameters": parameters,
            "listings": {**(old or {}).get("listings", {}), **listings},
            "shards": (old or {}).get("shards", {}),
        }
        manifest = cls(path, record)
        manifest.save()
        return manifest

    def save(self) -> None:
        write_atomically(self.path, json.dumps(self.record, indent=1).encode())

    def record_shard(self, shard: Path, clips: int, skipped: list[tuple[str, str]]) -> None:
        self.record["shards"][shard.name] = {"clips": clips, "skipped": [list(item) for item in skipped]}
        self.save()

    def clips_of(self, shard: Path) -> int:
        return int(self.record["shards"].get(shard.name, {}).get("clips", 0))

    def skips_of(self, shard: Path) -> list[tuple[str, str]]:
        return [tuple(item) for item in self.record["shards"].get(shard.name, {}).get("skipped", [])]
