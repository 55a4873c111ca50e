"""FSDP2 for drivelaw's transformers, applied from ``configure_model`` (torchtitan's ``parallelize.py`` order).

:class:`FSDP2Strategy` is Lightning's ``ModelParallelStrategy`` with a 1-D data-parallel mesh over
every rank (Lightning's ``"auto"`` would give a 2-D mesh with a tensor-parallel dimension drivelaw
does not use) and the :class:`ParallelConfig` that :func:`parallelize` reads. The LightningModules
call :func:`parallelize_for_trainer` from ``configure_model`` with the modules they train; under any
other strategy (single device, DDP) it does nothing, so the models stay plain ``nn.Module``s and
single-device runs are unchanged.

:func:`parallelize`, per transformer:

1. activation checkpointing per block (the model's own ``set_gradient_checkpointing``);
2. ``torch.compile`` per block (optional);
3. ``fully_shard`` per block, then the root, with a ``MixedPrecisionPolicy`` whose parameters are
   ``param_dtype`` (bf16 by default) and whose gradients are reduced in float32.

Process launch and communication are Lightning's and PyTorch's (SLURM, torchrun, or Lightning's
own launcher for ``devices: N`` on one machine).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import timedelta
from typing import Literal

import torch
from lightning.fabric.plugins.collectives.torch_collective import default_pg_timeout
from lightning.pytorch.strategies import ModelParallelStrategy
from torch import nn

DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}

FORWARD_METHODS = ("project_features",)
"""Methods that run outside ``forward`` (the Action DiT's once-per-plan key/value projection, on the
root and on each block) and so must gather parameters as ``forward`` does."""


@dataclass(frozen=True)
class ParallelConfig:
    """How :func:`parallelize` shards a transformer.

    Args:
        param_dtype: Dtype of the gathered parameters in forward and backward (the sharded master
            copy stays in its own dtype, float32 for training).
        reduce_dtype: Dtype of the gradient reduce-scatter (float32: exact sums over many ranks).
        activation_checkpointing: Recompute each block's activations in the backward pass.
        compile: ``torch.compile`` each block before sharding it.
        reshard_after_forward: Free the gathered parameters of a block after its forward (ZeRO-3);
            False keeps them to the backward (ZeRO-2-like: more memory, one all-gather less).
    """

    param_dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16"
    reduce_dtype: Literal["bfloat16", "float16", "float32"] = "float32"
    activation_checkpointing: bool = False
    compile: bool = False
    reshard_after_forward: bool = True

    def __post_init__(self) -> None:
        for name in ("param_dtype", "reduce_dtype"):
            if getattr(self, name) not in DTYPES:
                raise ValueError(f"{name}={getattr(self, name)!r}; choose one of {sorted(DTYPES)}")


class FSDP2Strategy(ModelParallelStrategy):
    """``ModelParallelStrategy`` for FSDP2 only: all ranks in one data-parallel dimension.

    Args:
        param_dtype, reduce_dtype, activation_checkpointing, compile, reshard_after_forward:
            the :class:`ParallelConfig` given to :func:`parallelize`.
        save_distributed_checkpoint: Each rank writes its shard (a checkpoint folder); False gathers
            full weights on rank 0 into one file.
        process_group_backend: ``nccl`` on GPUs, ``gloo`` on CPUs when null.
        timeout: How long a collective may wait.
    """

    def __init__(
        self,
        param_dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16",
        reduce_dtype: Literal["bfloat16", "float16", "float32"] = "float32",
        activation_checkpointing: bool = False,
        compile: bool = False,
        reshard_after_forward: bool = True,
        save_distributed_checkpoint: bool = True,
        process_group_backend: str | None = None,
        timeout: timedelta = default_pg_timeout,
    ) -> None:
        super().__init__(
            save_distributed_checkpoint=save_distributed_checkpoint, process_group_backend=process_group_backend, timeout=timeout
        )
        self.parallel_config = ParallelConfig(param_dtype, reduce_dtype, activation_checkpointing, compile, reshard_after_forward)

    def setup_environment(self) -> None:
        # Known only once the cluster environment is: every process of every node shards the model.
        self._data_parallel_size = self.num_nodes * self.num_processes
        self._tensor_parallel_size = 1
        super().setup_environment()


def is_sharded(module: nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(module, FSDPModule)


def enable_activation_checkpointing(module: nn.Module) -> None:
    """Per-block recomputation through the model's own switch (drivelaw's DiTs, or diffusers')."""
    if hasattr(module, "set_gradient_checkpointing"):
        module.set_gradient_checkpointing(True)
    elif hasattr(module, "enable_gradient_checkpointing"):
        module.enable_gradient_checkpointing()
    else:
        raise TypeError(f"{type(module).__name__} has no gradient-checkpointing switch; set activation_checkpointing: false")


def parallelize(module: nn.Module, blocks: Iterable[nn.Module], mesh, config: ParallelConfig) -> nn.Module:
    """Shard ``module`` in place: each of ``blocks`` (its transformer blocks) is one FSDP unit, the
    rest (embeddings, final layers) the root's. Returns ``module``. A module already sharded is left
    as it is (``configure_model`` runs again for ``test`` after ``fit``).

    ``mesh`` is a 1-D device mesh over the data-parallel ranks.
    """
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method

    if is_sharded(module):
        return module
    policy = MixedPrecisionPolicy(param_dtype=DTYPES[config.param_dtype], reduce_dtype=DTYPES[config.reduce_dtype])
    blocks = list(blocks)
    if config.activation_checkpointing and blocks:
        enable_activation_checkpointing(module)
    for block in blocks:
        if config.compile:
            block.compile()
        fully_shard(block, mesh=mesh, mp_policy=policy, reshard_after_forward=config.reshard_after_forward)
    # The root's parameters are gathered for its whole forward and kept for the backward.
    fully_shard(module, mesh=mesh, mp_policy=policy, reshard_after_forward=False)
    # On the root too, so that a plan's first call initializes FSDP from the root.
    for unit in (*blocks, module):
        for name in FORWARD_METHODS:
            if hasattr(unit, name):
                register_fsdp_forward_method(unit, name)
    return module


def parallelize_for_trainer(trainer, modules: Iterable[tuple[nn.Module, Iterable[nn.Module]]]) -> None:
    """Apply :func:`parallelize` to each ``(module, blocks)`` when ``trainer`` (a LightningModule's
    ``_trainer``) runs an :class:`FSDP2Strategy`; do nothing under any other strategy or without a
    trainer (``load_from_checkpoint`` calls ``configure_model`` too)."""
    strategy = getattr(trainer, "strategy", None)
    if not isinstance(strategy, FSDP2Strategy):
        return
    mesh = strategy.device_mesh["data_parallel"]
    for module, blocks in modules:
        parallelize(module, blocks, mesh, strategy.parallel_config)
