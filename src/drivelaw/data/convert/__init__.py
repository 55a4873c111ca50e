"""``drivelaw data convert {nuscenes,nuplan,navsim,opendv}``: real datasets into ``drivelaw.clip/1``.

One module per dataset reads its documented on-disk format; :mod:`.common` resamples, encodes,
shards, resumes and reports the same way for all of them.
"""

from __future__ import annotations

import argparse
import importlib
import inspect

from drivelaw.data.convert.common import Converter, ConvertReport, DatasetError, EncodeOptions, run_conversion
from drivelaw.data.schema import SPLITS

CONVERTERS = {
    "nuscenes": ("drivelaw.data.convert.nuscenes", "NuScenesConverter"),
    "nuplan": ("drivelaw.data.convert.nuplan", "NuPlanConverter"),
    "navsim": ("drivelaw.data.convert.navsim", "NavsimConverter"),
    "opendv": ("drivelaw.data.convert.opendv", "OpenDVConverter"),
}

__all__ = ["CONVERTERS", "Converter", "ConvertReport", "DatasetError", "EncodeOptions", "converter_class", "run_conversion"]


def converter_class(name: str) -> type[Converter]:
    module, cls = CONVERTERS[name]
    return getattr(importlib.import_module(module), cls)


def add_convert_parser(commands: argparse._SubParsersAction) -> None:
    convert = commands.add_parser(
        "convert",
        help="convert a real dataset into shards",
        description="Convert a dataset in its released on-disk format into <out>/<split>-<source>-%%06d.tar "
        "shards: parallel over scenes/logs, resumable (finished shards are kept while the parameters and the "
        "listing match the folder's manifest), then inspected.",
    )
    datasets = convert.add_subparsers(dest="dataset", required=True)
    for name in CONVERTERS:
        cls = converter_class(name)
        doc = inspect.cleandoc(cls.__doc__ or name)
        parser = datasets.add_parser(
            name, help=doc.splitlines()[0], description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
        )
        parser.add_argument("--root", required=True, help="dataset root folder")
        parser.add_argument("--out", required=True, help="output folder for the shards")
        parser.add_argument("--split", choices=SPLITS, help="convert only this split (default: all)")
        parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
        parser.add_argument("--fps", type=float, default=cls.default_fps, help=f"stored frame rate in Hz (default {cls.default_fps:g})")
        parser.add_argument("--width", type=int, help="stored width in pixels (default: the camera's)")
        parser.add_argument("--height", type=int, help="stored height in pixels (default: the camera's)")
        parser.add_argument(
            "--units-per-shard", type=int, default=cls.units_per_shard,
            help=f"scenes/logs/videos per shard (default {cls.units_per_shard})",
        )
        parser.add_argument("--no-inspect", action="store_true", help="skip the final drivelaw data inspect")
        parser.add_argument(
            "--overwrite", action="store_true",
            help="delete this source's shards of the converted splits and convert again (needed when the parameters "
            "or the dataset listing differ from the folder's convert-<source>.manifest.json)",
        )
        cls.add_arguments(parser)


def convert_main(args: argparse.Namespace) -> int:
    """Run ``drivelaw data convert`` from parsed arguments; returns the exit status."""
    import sys

    from drivelaw.data.inspect_shards import inspect_shards

    prog = f"drivelaw data convert {args.dataset}"
    if (args.width is None) != (args.height is None):
        print(f"{prog}: give both --width and --height, or neither (native size)", file=sys.stderr)
        return 2
    common = {"dataset", "root", "out", "split", "workers", "fps", "width", "height", "units_per_shard", "no_inspect", "overwrite", "command"}
    extra = {k: v for k, v in vars(args).items() if k not in common}
    try:
        converter = converter_class(args.dataset)(args.root, **extra)
        options = EncodeOptions(converter.source, args.fps, args.width, args.height)
        report = run_conversion(converter, args.out, args.split, args.workers, options, args.units_per_shard, overwrite=args.overwrite)
    except DatasetError as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    print(report.format())
    shards = [str(p) for p in sorted(report.written + report.resumed)]
    if args.no_inspect or not shards:
        return 0 if shards else 1
    inspection = inspect_shards(shards)
    print(inspection.format())
    return 0 if inspection.ok else 1
