"""Synthetic ``drivelaw.clip/1`` shards from the procedural driving world (:mod:`drivelaw.data.synth`).

``write_synthetic_shards`` is what ``drivelaw data synth`` runs; ``synthetic_shards`` is the
``source: synthetic`` path of the DataModules: it generates the shards once into a cache folder
keyed by their parameters and returns the shard list, so a fresh machine trains with no data
preparation and a changed parameter never reuses stale data.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from filelock import FileLock
from tqdm.auto import tqdm

from drivelaw.data.ego import driving_commands
from drivelaw.data.schema import SCHEMA, SPLITS
from drivelaw.data.synth.events import EventMix
from drivelaw.data.video_codec import encode_mp4
from drivelaw.data.writer import ShardSink, encode_clip_sample

SOURCE = "synthetic"
MANIFEST = "manifest.json"
WORLD_VERSION = 3
"""Bumped whenever the synthetic world's dynamics, rendering or event detection change, so a cache
made by an older world is never reused (version 2: staged events, crossing traffic, lamps in fog;
version 3: a 40-degree camera instead of 70, the same scenes and trajectories).
The json's ``ego_shape`` came without a bump: a version-2 cache without it reads the same box
(:data:`drivelaw.data.schema.SYNTHETIC_EGO`, by its source), and frames and arrays are unchanged."""
MAP_VERSION = 2
"""Bumped whenever the exported ``map.json`` changes but the frames do not (version 2: polylines
simplified to 1 cm, ``drivelaw.data.synth.scene.MAP_TOLERANCE_M``): it names the shard cache
folder, not the tiny VAE's (which follows the frames, :data:`WORLD_VERSION`)."""


@dataclass(frozen=True)
class SynthSpec:
    """What a set of synthetic shards is made of; its hash names the cache folder."""

    scenes: int = 32
    """Number of clips (one scene each)."""
    seed: int = 0
    """World seed; with ``split`` it fixes every byte of the output."""
    split: str = "train"
    """train | val | test (each split draws different scenes from the same seed)."""
    frames: int = 49
    """Frames per clip."""
    fps: float = 8.0
    """Frame rate (Hz)."""
    width: int = 256
    """Frame width (pixels)."""
    height: int = 128
    """Frame height (pixels)."""
    scenes_per_shard: int = 16
    """Clips per tar shard."""
    events: EventMix = field(default_factory=EventMix)
    """Share of scenes built around an event only the camera shows (``drivelaw.data.synth.events``)."""
    drawn_frames: int | None = None
    """Frames drawn from each clip's start; the later ones are black (null: all). A planner that
    reads only history frames needs only those drawn: drawing is most of a clip's time."""

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        for name in ("scenes", "frames", "width", "height", "scenes_per_shard"):
            if getattr(self, name) < 1:
                raise ValueError(f"synthetic {name} must be positive, got {getattr(self, name)}")
        if self.fps <= 0:
            raise ValueError(f"synthetic fps must be positive, got {self.fps}")
        if self.drawn_frames is not None and not 1 <= self.drawn_frames <= self.frames:
            raise ValueError(f"synthetic drawn_frames={self.drawn_frames} must be between 1 and frames={self.frames}")

    def digest(self) -> str:
        fields = asdict(self)
        if self.drawn_frames is None:
            del fields["drawn_frames"]  # the folders written before the field existed stay valid
        payload = json.dumps({"schema": SCHEMA, "world_version": WORLD_VERSION, "map_version": MAP_VERSION, **fields}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:12]


def scene_seed(spec: SynthSpec, index: int) -> int:
    """Independent seed of scene ``index``: scenes can be generated in any order or in parallel."""
    sequence = np.random.SeedSequence([spec.seed, SPLITS.index(spec.split), index])
    return int(sequence.generate_state(1)[0])


def clip_timestamps_us(frames: int, fps: float) -> list[int]:
    """The frame times (us) of a synthetic clip: ``frames`` at ``fps`` from 0."""
    return [round(frame * 1e6 / fps) for frame in range(frames)]


def render_clip_sample(spec: SynthSpec, index: int) -> dict:
    """Simulate, render and encode scene ``index`` of ``spec`` as a WebDataset sample dict."""
    from drivelaw.data.synth.scene import make_scene

    scene = make_scene(scene_seed(spec, index), spec.frames, spec.fps, spec.width, spec.height, events=spec.events,
                       drawn_frames=spec.drawn_frames)
    timestamps_us = clip_timestamps_us(spec.frames, spec.fps)
    commands = driving_commands(scene.ego, np.asarray(timestamps_us))
    name = f"{spec.split}-s{spec.seed}-{index:06d}"
    meta = {
        "schema": SCHEMA,
        "source": SOURCE,
        "scene": name,
        "split": spec.split,
        "fps": spec.fps,
        "width": spec.width,
        "height": spec.height,
        "num_frames": spec.frames,
        **({} if spec.drawn_frames is None else {"drawn_frames": spec.drawn_frames}),
        "timestamps_us": timestamps_us,
        "command": [int(c) for c in commands],
        "camera": scene.camera,
        "has_ego": True,
        "ego_shape": scene.ego_shape.to_json(),
        "events": scene.events,
        "synthetic": scene.info,
    }
    mp4 = encode_mp4(scene.frames, spec.fps)
    return encode_clip_sample(name, meta, mp4, scene.ego, scene.agents, scene.map)


def _render_job(job: tuple[SynthSpec, int]) -> dict:
    return render_clip_sample(*job)


def write_synthetic_shards(spec: SynthSpec, out_dir: str | os.PathLike, workers: int = 1, progress: bool = True) -> list[Path]:
    """Write ``spec.scenes`` clips as shards under ``out_dir``; returns the shard paths.

    Scenes render in ``workers`` processes; shards are written in scene order, so the output does
    not depend on ``workers``.
    """
    jobs = [(spec, index) for index in range(spec.scenes)]
    bar = tqdm(total=spec.scenes, desc=f"synth {spec.split}", unit="clip", disable=not progress)
    with ShardSink(out_dir, spec.split, SOURCE, max_count=spec.scenes_per_shard) as sink:
        if workers > 1:
            with get_context("spawn").Pool(workers) as pool:
                for sample in pool.imap(_render_job, jobs):
                    sink.write(sample)
                    bar.update()
        else:
            for job in jobs:
                sink.write(_render_job(job))
                bar.update()
    bar.close()
    return sink.written


def default_cache_dir() -> Path:
    """``$DRIVELAW_CACHE`` or ``~/.cache/drivelaw``."""
    return Path(os.environ.get("DRIVELAW_CACHE", Path.home() / ".cache" / "drivelaw"))


def cache_lock(folder: Path) -> FileLock:
    """The lock that processes building the cache folder ``folder`` take turns on (``<folder>.lock``
    beside it): one builds, the others wait and then find it complete."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(f"{folder}.lock")


def _complete_shards(folder: Path) -> list[str] | None:
    """The shards listed by ``folder``'s manifest if it and all of them exist, else None."""
    manifest = folder / MANIFEST
    if not manifest.is_file():
        return None
    shards = json.loads(manifest.read_text())["shards"]
    return [str(folder / name) for name in shards] if all((folder / name).is_file() for name in shards) else None


def synthetic_shards(spec: SynthSpec, cache_dir: str | os.PathLike | None = None, workers: int = 1) -> list[str]:
    """Shards for ``spec``, generated on first use into ``<cache_dir>/synthetic/<split>-<digest>``.

    The manifest is written last, so a folder without one (an interrupted run) is regenerated.
    Processes that ask for a missing folder at once (sweep agents sharing a node's cache) take
    turns on its :func:`cache_lock`: one renders, the others then read its manifest. A complete
    folder is read without the lock (a read-only shared cache works).
    """
    folder = Path(cache_dir or default_cache_dir()) / "synthetic" / f"{spec.split}-{spec.digest()}"
    if (shards := _complete_shards(folder)) is not None:
        return shards
    with cache_lock(folder):
        if (shards := _complete_shards(folder)) is not None:
            return shards
        written = write_synthetic_shards(spec, folder, workers=workers)
        (folder / MANIFEST).write_text(json.dumps({"spec": asdict(spec), "shards": [p.name for p in written]}, indent=1))
        return [str(p) for p in written]
