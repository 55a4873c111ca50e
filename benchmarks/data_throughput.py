"""Train-loader throughput of ``VideoClipDataModule`` next to a bare decode of the same mp4 bytes.

Both sides use the same decoder (``drivelaw.data.video_codec.decode_mp4``) and the same number of
processes, in one run, so the ratio (loader / bare decode) says what the pipeline costs on top of
decoding: tar reading, parsing, resampling, resizing, collating and shuffling. Target: >= 0.8.

    python benchmarks/data_throughput.py --scenes 48 --workers 2
"""

from __future__ import annotations

import argparse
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


def loader_pass(dm: VideoClipDataModule, frames_per_clip: int) -> dict[str, tuple[int, int, float]]:
    """(clips, decoded frames, seconds) for one epoch of the train loader: the whole epoch
    (worker start-up included) and the steady state after the first batch."""
    loader = dm.train_dataloader()
    start = time.perf_counter()
    iterator = iter(loader)
    # on_after_batch_transfer is where a training run gets its float frames (on the device there)
    first = len(dm.on_after_batch_transfer(next(iterator), 0)["key"])
    steady_start = time.perf_counter()
    rest = sum(len(dm.on_after_batch_transfer(batch, 0)["key"]) for batch in iterator)
    end = time.perf_counter()
    return {
        "train loader": (first + rest, (first + rest) * frames_per_clip, end - start),
        "  (steady)": (rest, rest * frames_per_clip, end - steady_start),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=48)
    parser.add_argument("--frames", type=int, default=49)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers = bare-decode processes")
    parser.add_argument("--num-frames", type=int, default=25, help="frames per training example")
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
    results = {"bare decode": bare_decode(shards, args.workers), **loader_pass(dm, args.frames)}
    processes = max(1, args.workers)
    frames = "float32" if args.float_frames else "uint8 (converted after the loader, as on_after_batch_transfer does)"
    print(f"\n{args.scenes} clips of {args.frames} frames at {args.width}x{args.height}, {processes} process(es), {frames} frames")
    print(f"{'':>14} {'clips/s':>9} {'frames/s':>10}")
    rates = {}
    for name, (clips, frames, seconds) in results.items():
        rates[name] = clips / seconds
        print(f"{name:>14} {clips / seconds:9.2f} {frames / seconds:10.1f}")
    print(f"ratio loader / bare decode: {rates['train loader'] / rates['bare decode']:.2f} whole epoch, "
          f"{rates['  (steady)'] / rates['bare decode']:.2f} steady state (target >= 0.80)")


if __name__ == "__main__":
    main()
