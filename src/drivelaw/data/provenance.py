"""Reading the provenance record of derived shards (latent shards, feature shards)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from drivelaw.data.pipeline import read_shard
from drivelaw.data.schema import decode_json
from drivelaw.data.skips import DATA_ERRORS

log = logging.getLogger("drivelaw.data")


def read_first_provenance(urls: list[str], parse: Callable[[dict], dict], schema: str) -> dict:
    """``parse(json)`` of the first readable sample in ``urls`` (in order).

    ``parse`` raises a data error for a sample without a valid record; such samples and unreadable
    shards are passed over, and when nothing is readable the error names the first reason.
    """
    reasons = []
    for url in urls:
        for sample, failure in read_shard(url):
            if failure is not None:
                reasons.append(f"{url}: {failure}")
                break
            try:
                return parse(decode_json(sample["json"]))
            except DATA_ERRORS as exn:
                reasons.append(f"{url} key={sample.get('__key__')}: {exn}")
                log.warning("no provenance in shard=%s key=%s: %s", url, sample.get("__key__"), exn)
    raise ValueError(
        f"no readable {schema} sample in {len(urls)} shard(s) starting at {urls[0] if urls else '-'}: "
        f"{reasons[0] if reasons else 'the shards are empty'}"
    )
