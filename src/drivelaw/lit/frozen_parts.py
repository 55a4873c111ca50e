"""The frozen VAE and T5 are rebuilt from the config, never saved.

They are kept out of the LightningModule's state dict itself, not only out of the checkpoint file:
Lightning writes and reads a sharded (FSDP2) checkpoint through ``get_model_state_dict``, so a
key that the file lacks but the state dict has fails the resume. With these hooks a checkpoint,
a file or a folder of shards, neither holds the frozen parts nor misses them when it is loaded.
"""

from __future__ import annotations

from torch import nn


def keep_out_of_state_dict(module: nn.Module, prefixes: tuple[str, ...]) -> None:
    """Leave the entries under ``prefixes`` (e.g. ``("vae.", "text.")``) out of ``module.state_dict()``
    and out of the missing keys of ``module.load_state_dict``."""

    def drop(_module: nn.Module, state_dict: dict, prefix: str, _metadata) -> None:
        under = tuple(prefix + name for name in prefixes)
        for key in [key for key in state_dict if key.startswith(under)]:
            del state_dict[key]

    def not_missing(_module: nn.Module, incompatible) -> None:
        incompatible.missing_keys[:] = [key for key in incompatible.missing_keys if not key.startswith(prefixes)]

    module.register_state_dict_post_hook(drop)
    module.register_load_state_dict_post_hook(not_missing)
