"""Reading the provenance record of derived shards (latent shards, feature shards)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from drivelaw.data.pipeline import read_shard
from drivelaw.data.schema import SchemaError, decode_json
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


def provenance_record(meta: dict, field: str, schema: str, keys: tuple[str, ...], instead: str, writer: str) -> dict:
    """``meta[field]``, the provenance record of a derived sample, checked: it exists (else the
    sample is not a ``schema`` one; ``instead`` says what to do), holds ``keys`` (else an older
    ``writer`` made it) and names ``schema``. Raises :class:`SchemaError` naming the problem."""
    record = meta.get(field) if isinstance(meta, dict) else None
    if not isinstance(record, dict):
        raise SchemaError(f"json has no {field!r} record: this is not a {schema} sample ({instead})")
    missing = [k for k in keys if k not in record]
    if missing:
        raise SchemaError(f"json[{field!r}] lacks {missing} (written by an older {writer}?)")
    if record["schema"] != schema:
        raise SchemaError(f"json[{field!r}] schema is {record['schema']!r}, this reader understands {schema!r}")
    return record
