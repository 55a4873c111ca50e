"""Train-loader throughput of ``VideoClipDataModule`` next to a bare decode of the same mp4 bytes.

Both sides use the same decoder (``drivelaw.data.video_codec.decode_mp4``) and the same number of
processes, in one run, so the ratio (loader / bare decode) says what the pipeline costs on top of
decoding: tar reading, parsing, resampling, resizing, collating and shuffling. Target: >= 0.8.
Frames leave the loader as uint8 and become float in ``on_after_batch_transfer``, on the GPU in
a GPU run; the ``loader+convert`` rows also pay that conversion on the CPU, as a CPU-only run does.

    python benchmarks/data_throughput.py --scenes 192 --workers 2 --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from multiprocessing import get_context

from drivelaw.data import VideoClipDataModule
from drivelaw.data.pipeline import read_shard
from drivelaw.data.synthetic import SynthSpec, synthetic_shards
from drivelaw.data.video_codec import decode_mp4


def bare_decode(shards: list[str], processes: int) -> tuple[int, int, float]:
    """(clips, frames, seconds) to decode every mp4 of ``shards`` with ``processes`` processes."""
    blobs = [sample["mp4"] for url in shards for sample, _ in read_shard(url) if sample is not None]
    start = time.perf_counter()
    if processes > 1:
        with get_context("fork").Pool(processes) as pool:
            frames = sum(pool.map(_decode_count, blobs, chunksize=1))
    else:
        frames = sum(_decode_count(blob) for blob in blobs)
    return len(blobs), frames, time.perf_counter() - start


def _decode_count(blob: bytes) -> int:
    return len(decode_mp4(blob))


def loader_pass(dm: VideoClipDataModule, loader, convert: bool) -> float:
    """Clips/s of one epoch of ``loader``. ``convert`` also runs ``on_after_batch_transfer``
    (uint8 -> float) here in the main process, as a CPU-only run does; a GPU run converts on the
    device, so its CPUs only pay for the loader."""
    start = time.perf_counter()
    clips = sum(len((dm.on_after_batch_transfer(batch, 0) if convert else batch)["key"]) for batch in loader)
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

    bare_decode(shards[:1], 1)  # warm up the codec and the page cache
    # One loader per side for the whole run, as a fit keeps its train loader: its persistent
    # workers start in the first round only. Rounds alternate the sides, so a slow spell of a
    # shared machine hits all of them alike.
    sides = [("train loader", False)] + ([] if args.float_frames else [("loader+convert", True)])
    loaders = {name: dm.train_dataloader() for name, _ in sides}
    rows: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        clips, _, seconds = bare_decode(shards, args.workers)
        rows.setdefault("bare decode", []).append(clips / seconds)
        for name, convert in sides:
            rows.setdefault(name, []).append(loader_pass(dm, loaders[name], convert))
    rates = {name: statistics.median(values) for name, values in rows.items()}

    frames = "float32" if args.float_frames else "uint8 (loader+convert: also converted to float on the CPU)"
    print(f"\n{args.scenes} clips of {args.frames} frames at {args.width}x{args.height}, {max(1, args.workers)} "
          f"process(es), {frames} frames; median of {args.repeats} interleaved rounds")
    print(f"{'':>15} {'clips/s':>9} {'frames/s':>10}   rounds")
    for name, rate in rates.items():
        each = " ".join(f"{value:.0f}" for value in rows[name])
        print(f"{name:>15} {rate:9.2f} {rate * args.frames:10.1f}   {each}")
    bare = rates["bare decode"]
    print(f"ratio loader / bare decode: {rates['train loader'] / bare:.2f} (target >= 0.80)")
    if "loader+convert" in rates:
        print(f"ratio loader+convert / bare decode (a CPU-only run): {rates['loader+convert'] / bare:.2f}")


if __name__ == "__main__":
    main()
