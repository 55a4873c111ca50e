"""``drivelaw data synth | inspect | index | convert``: make and check ``drivelaw.clip/1`` shards.

``synth`` renders the procedural driving world (:mod:`drivelaw.data.synthetic`), ``inspect``
validates shards (:mod:`drivelaw.data.inspect_shards`), ``index`` writes the sample-count index
of shards that came without one (:mod:`drivelaw.data.shard_index`), ``convert`` turns real
datasets into shards (:mod:`drivelaw.data.convert`); each imports its stack only when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivelaw.data.schema import SPLITS


def _data_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivelaw data", description="Make and check drivelaw.clip/1 shards.")
    commands = parser.add_subparsers(dest="command", required=True)

    synth = commands.add_parser(
        "synth",
        help="render synthetic driving clips into shards",
        description="Render clips of the procedural driving world (deterministic by seed) into "
        "<out>/<split>-synthetic-%%06d.tar shards.",
    )
    synth.add_argument("--out", required=True, help="output folder")
    synth.add_argument("--scenes", type=int, default=32, help="number of clips (default 32)")
    synth.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    synth.add_argument("--frames", type=int, default=49, help="frames per clip (default 49: 6 s at 8 Hz)")
    synth.add_argument("--fps", type=float, default=8.0, help="frame rate in Hz (default 8)")
    synth.add_argument("--width", type=int, default=256, help="frame width in pixels (default 256)")
    synth.add_argument("--height", type=int, default=128, help="frame height in pixels (default 128)")
    synth.add_argument("--split", choices=SPLITS, default="train", help="split written into the shards")
    synth.add_argument("--scenes-per-shard", type=int, default=16, help="clips per shard (default 16)")
    synth.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    synth.add_argument("--preview", metavar="PNG", help="also write a contact sheet of the first clips to this PNG")

    inspect = commands.add_parser(
        "inspect", help="validate shards", description="Validate every sample of the given shards; exit 1 if any is bad."
    )
    inspect.add_argument("shards", nargs="+", help="shard files, folders, globs or brace patterns")

    index = commands.add_parser(
        "index",
        help="index shards written without one",
        description="Write <shard>.tar.index.json (sample count, sha256) for every shard of the folders that has "
        "none, so that readers count every sample a damaged shard loses. drivelaw's own writers index as they write.",
    )
    index.add_argument("folders", nargs="+", help="folders of .tar shards")
    index.add_argument("--overwrite", action="store_true", help="re-index shards that already have an index")

    from drivelaw.data.convert import add_convert_parser

    add_convert_parser(commands)
    return parser


def data_main(argv: list[str]) -> int:
    args = _data_parser().parse_args(argv)
    if args.command == "synth":
        from drivelaw.data.synthetic import SynthSpec, write_synthetic_shards

        try:
            spec = SynthSpec(args.scenes, args.seed, args.split, args.frames, args.fps, args.width, args.height, args.scenes_per_shard)
        except ValueError as error:
            print(f"drivelaw data synth: {error}", file=sys.stderr)
            return 2
        written = write_synthetic_shards(spec, args.out, workers=args.workers)
        print(f"wrote {spec.scenes} clips in {len(written)} shard(s) to {args.out}")
        if args.preview:
            from drivelaw.data.preview import write_contact_sheet

            write_contact_sheet([str(p) for p in written], args.preview)
            print(f"preview: {args.preview}")
        return 0
    if args.command == "inspect":
        from drivelaw.data.inspect_shards import inspect_shards

        try:
            report = inspect_shards(args.shards)
        except FileNotFoundError as error:
            print(f"drivelaw data inspect: {error}", file=sys.stderr)
            return 2
        print(report.format())
        return 0 if report.ok else 1
    if args.command == "index":
        from drivelaw.data.shard_index import index_folder

        failed_any = False
        for folder in args.folders:
            if not Path(folder).is_dir():
                print(f"drivelaw data index: {folder} is not a folder of shards", file=sys.stderr)
                return 2
            indexed, failed = index_folder(folder, overwrite=args.overwrite)
            print(f"{folder}: indexed {len(indexed)} shard(s)")
            for shard, reason in failed:
                print(f"  not indexed (cannot be read to its end): {shard}: {reason}")
            failed_any |= bool(failed)
        return 1 if failed_any else 0
    if args.command == "convert":
        from drivelaw.data.convert import convert_main

        return convert_main(args)
    raise AssertionError(args.command)
