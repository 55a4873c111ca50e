"""Train-loader throughput of ``VideoClipDataModule`` next to a bare decode of the same mp4 bytes.

Both sides use the same decoder (``drivelaw.data.video_codec.decode_mp4``) and the same number of
processes, each started once for the whole run (the loader's persistent workers, one process
pool for the bare side), in one run. Two bare decodes are timed, of mp4 bytes already in memory:

- ``bare, same frames`` (the headline): the frames the train view picks (decoding stops after its
  window's last frame), so loader / this ratio is what the pipeline costs on top of the decoding
  it must do: tar reading, parsing, shuffling, collating and moving batches to the training process;
- ``bare decode``: every frame of every clip, as a loader that decodes whole clips would (a loader
  of shorter windows decodes less, so this ratio flatters it; it is printed for reference).

Target: loader / bare decode of the same frames >= 0.8. Frames leave the loader as uint8 and become
float in ``on_after_batch_transfer``, on the GPU in a GPU run; the ``loader+convert`` rows also pay
that conversion on the CPU, as a CPU-only run does. A round runs each side over the clips
``--passes`` times, so that it lasts long enough to mean something (192 scenes, 8 passes: about
7 s a side on 2 cores; one pass is under a second); the printed rounds show the spread.

    python benchmarks/data_throughput.py --scenes 192 --workers 2 --repeats 5
    python benchmarks/data_throughput.py --scenes 192 --workers 2 --repeats 5 --num-frames 49  # whole clips
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from multiprocessing import get_context

import numpy as np

from drivelaw.data import VideoClipDataModule
from drivelaw.data.clip import parse_clip
from drivelaw.data.pipeline import read_shard
from drivelaw.data.synthetic import SynthSpec, synthetic_shards
from drivelaw.data.video_codec import decode_mp4
from drivelaw.data.video_view import VideoView

Job = tuple[bytes, np.ndarray | None]
"""``(mp4 bytes, frame indices)``; None decodes every frame."""


def decode_jobs(shards: list[str], view: VideoView) -> tuple[list[Job], list[Job]]:
    """The jobs of every clip of ``shards``, read once: whole clips, and the frames ``view`` picks
    in epoch 0 (the epoch of every pass here)."""
    clips = [parse_clip(sample, with_scene=False) for url in shards for sample, _ in read_shard(url) if sample is not None]
    whole = [(clip.mp4, None) for clip in clips]
    return whole, [(clip.mp4, view.frame_indices(clip.timestamps_us, clip.key, 0)) for clip in clips]


def bare_decode(jobs: list[Job], pool=None) -> float:
    """Clips/s to decode ``jobs`` in ``pool`` (None: in this process), as the view does (channels
    first, stopping after the last index) when indices are given."""
    start = time.perf_counter()
    if pool is not None:
        pool.map(_decode, jobs, chunksize=1)
    else:
        for job in jobs:
            _decode(job)
    return len(jobs) / (time.perf_counter() - start)


def _decode(job: Job) -> None:
    blob, indices = job
    decode_mp4(blob) if indices is None else decode_mp4(blob, indices=indices, channels_first=True)


def loader_pass(dm: VideoClipDataModule, loader, convert: bool, passes: int = 1) -> float:
    """Clips/s of ``passes`` epochs of ``loader``. ``convert`` also runs ``on_after_batch_transfer``
    (uint8 -> float) here in the main process, as a CPU-only run does; a GPU run converts on the
    device, so its CPUs only pay for the loader."""
    start = time.perf_counter()
    clips = sum(len((dm.on_after_batch_transfer(batch, 0) if convert else batch)["key"]) for _ in range(passes) for batch in loader)
    return clips / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=48)
    parser.add_argument("--frames", type=int, default=49)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers = bare-decode processes")
    parser.add_argument("--num-frames", type=int, default=25, help="frames per training example")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds; medians are printed (default 3)")
    parser.add_argument("--passes", type=int, default=8, help="passes over the clips per side and round (default 8)")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--float-frames", action="store_true", help="send float frames through the loader (uint8_frames: false)")
    args = parser.parse_args()

    cache = args.cache_dir or tempfile.mkdtemp(prefix="drivelaw-bench-")
    spec = SynthSpec(args.scenes, 0, "train", args.frames, 8.0, args.width, args.height, scenes_per_shard=4)
    shards = synthetic_shards(spec, cache, workers=max(1, args.workers))
    dm = VideoClipDataModule(
        num_frames=args.num_frames, width=args.width, height=args.height, history_frames=9,
        train_shards=shards, batch_size=4, num_workers=args.workers, shuffle_buffer=16, uint8_frames=not args.float_frames,
    )
    dm.setup("fit")

    # The clips are rendered at the view's size, so the view decodes them as the same-frames side does.
    whole, same = decode_jobs(shards, dm.datasets["train"].transform)
    bare_decode(whole[:4])  # warm up the codec and the page cache
    # The bare side's processes start once, as the loader's persistent workers do.
    pool = get_context("fork").Pool(args.workers) if args.workers > 1 else None
    # One loader per side for the whole run, as a fit keeps its train loader: its persistent
    # workers start in the first round only. Rounds alternate the sides, so a slow spell of a
    # shared machine hits all of them alike.
    sides = [("train loader", False)] + ([] if args.float_frames else [("loader+convert", True)])
    loaders = {name: dm.train_dataloader() for name, _ in sides}
    rows: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        rows.setdefault("bare decode", []).append(bare_decode(whole * args.passes, pool))
        rows.setdefault("bare, same frames", []).append(bare_decode(same * args.passes, pool))
        for name, convert in sides:
            rows.setdefault(name, []).append(loader_pass(dm, loaders[name], convert, args.passes))
    for loader in loaders.values():
        loader.shutdown_workers()
    if pool is not None:
        pool.close()
        pool.join()
    rates = {name: statistics.median(values) for name, values in rows.items()}

    frames = "float32" if args.float_frames else "uint8 (loader+convert: also converted to float on the CPU)"
    print(f"\n{args.scenes} clips of {args.frames} frames at {args.width}x{args.height}, {args.num_frames}-frame "
          f"training windows, {max(1, args.workers)} process(es), {frames} frames; median of {args.repeats} interleaved rounds "
          f"of {args.passes} passes a side")
    decoded = {"bare decode": args.frames, "bare, same frames": np.mean([indices.max() + 1 for _, indices in same])}
    print(f"{'':>17} {'clips/s':>9} {'decoded/clip':>13} {'frames out/s':>13}   rounds")
    for name, rate in rates.items():
        each = " ".join(f"{value:.0f}" for value in rows[name])
        out = args.frames if name == "bare decode" else args.num_frames
        print(f"{name:>17} {rate:9.2f} {decoded.get(name, decoded['bare, same frames']):13.1f} {rate * out:13.1f}   {each}")
    stats = [loader.collate_fn.stats() for loader in loaders.values() if hasattr(loader.collate_fn, "stats")]
    if stats:
        counts = {arrival: sum(s[arrival] for s in stats) for arrival in stats[0]}
        print("video batches received: " + ", ".join(f"{count} {arrival}" for arrival, count in counts.items()))
    loader = rates["train loader"]
    print(f"ratio loader / bare decode of the same frames: {loader / rates['bare, same frames']:.2f} (target >= 0.80)")
    if "loader+convert" in rates:
        print(f"ratio loader+convert / bare decode of the same frames (a CPU-only run): "
              f"{rates['loader+convert'] / rates['bare, same frames']:.2f}")
    print(f"for reference, loader / bare decode of whole clips (decodes more frames than the loader): "
          f"{loader / rates['bare decode']:.2f}")


if __name__ == "__main__":
    main()
