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
   ``param_dtype`` (bf16 by default) and whose gradients are reduced in float32. A root module with
   ``casts_own_inputs = True`` (the Video DiT, the Action DiT) receives its inputs uncast and casts
   them itself, keeping its noise levels float32. A root or block with ``uncast_inputs`` (names of
   its ``forward`` arguments: the LTX VAE decoder's and its up blocks' ``temb``) gets those uncast
   and the others cast to ``param_dtype``, as FSDP2 would cast them.

Building: the whole model exists on rank 0's host only. While the ``drivelaw`` CLI builds the
model of an FSDP2 run it holds :func:`sharded_build`; under it, :func:`sharded_init_device` tells the
LightningModules to build their sharded transformers on the meta device on every other rank (no
weights read, no memory). :func:`parallelize_for_trainer` shards each transformer, materializes its
shard on the training device and fills it from rank 0's full weights
(``set_model_state_dict(..., broadcast_from_rank0=True)``), so every rank starts from exactly
rank 0's weights.

Process launch and communication are Lightning's and PyTorch's (SLURM, torchrun, or Lightning's
own launcher for ``devices: N`` on one machine).
"""

from __future__ import annotations

import contextvars
import inspect
import shutil
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Literal

import torch
from lightning.fabric.plugins.collectives.torch_collective import default_pg_timeout
from lightning.pytorch.strategies import ModelParallelStrategy
from lightning.pytorch.utilities import rank_zero_only
from torch import nn

from drivelaw.errors import ConfigError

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


def any_rank(strategy, flag: bool) -> bool:
    """Whether ``flag`` holds on any rank of a Lightning ``strategy`` (a max all-reduce: every rank
    calls it at the same point)."""
    return bool(strategy.reduce(torch.tensor(float(flag), device=strategy.root_device), reduce_op="max") > 0)


FSDP2_OPTIMIZER_LAYOUT = "drivelaw_fsdp2_optimizer_layout"
"""The mark of a one-file checkpoint an FSDP2 run wrote: its optimizer state numbers the parameters
as Lightning's FSDP2 loading expects, by the module's parameter order (a one-process or DDP run's
``Optimizer.state_dict()`` numbers them by the optimizer's own order, the trained ones only)."""


def optimizer_state_by_name(state: dict, optimizer: torch.optim.Optimizer, model: torch.nn.Module) -> dict:
    """``state``, an ``Optimizer.state_dict()`` written by one process or DDP (parameters numbered 0,
    1, ... in ``optimizer``'s order over its param groups), keyed by parameter name instead, as
    ``set_optimizer_state_dict(..., full_state_dict=True)`` takes it. The names, in that order, are
    torch's own (``get_optimizer_state_dict``: wrapper prefixes such as activation checkpointing's
    removed). Raises ConfigError when the groups or the state's shapes do not fit ``optimizer``'s."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    groups = get_optimizer_state_dict(model, optimizer)["param_groups"]  # this optimizer's groups, by name
    sizes, saved_sizes = [len(g["params"]) for g in groups], [len(g["params"]) for g in state["param_groups"]]
    if sizes != saved_sizes:
        raise ConfigError(
            f"the checkpoint's optimizer holds param groups of {saved_sizes} parameters, this run's {sizes}: "
            "was it written by another stage or with other parameters trained?"
        )
    name, shape = {}, {}
    for saved, group, live in zip(state["param_groups"], groups, optimizer.param_groups):
        for index, fqn, parameter in zip(saved["params"], group["params"], live["params"]):
            name[index], shape[fqn] = fqn, tuple(parameter.shape)  # a DTensor's shape is the whole parameter's
    by_name = {}
    for index, values in state["state"].items():
        fqn = name[index]
        for key, value in values.items():
            if isinstance(value, torch.Tensor) and value.ndim and tuple(value.shape) != shape[fqn]:
                raise ConfigError(
                    f"the checkpoint's optimizer state {key!r} of {fqn} has shape {tuple(value.shape)}, the "
                    f"parameter {shape[fqn]}: was it written by another preset?"
                )
        by_name[fqn] = values
    saved_groups = [{**g, "params": [name[index] for index in g["params"]]} for g in state["param_groups"]]
    return {"state": by_name, "param_groups": saved_groups}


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

    def save_checkpoint(self, checkpoint: dict, filepath, storage_options=None) -> None:
        """A sharded checkpoint is written whole into a hidden sibling folder first, then put in
        place (:func:`~drivelaw.checkpoint_files.replace_folder`): Lightning writes the shards over
        the old folder's, so a kill while saving would leave a mix of two checkpoints."""
        if not self._save_distributed_checkpoint:  # one file, its optimizer state in FSDP2's layout: say so
            return super().save_checkpoint({**checkpoint, FSDP2_OPTIMIZER_LAYOUT: True}, filepath, storage_options)
        from drivelaw.checkpoint_files import replace_folder

        path = Path(self.broadcast(str(filepath)))
        partial = path.with_name(f".{path.name}.partial")
        if self.global_rank == 0 and partial.exists():
            shutil.rmtree(partial)  # left by a kill during an earlier save
        self.barrier()
        super().save_checkpoint(checkpoint, partial, storage_options)
        self.barrier()
        if self.global_rank == 0:
            replace_folder(partial, path)
        self.barrier()

    def load_checkpoint(self, checkpoint_path, weights_only: bool | None = None) -> dict:
        """Lightning's loading, with one-file checkpoints (one process's, an imported one, or
        ``save_distributed_checkpoint: false``'s) held to the module's own state dict: Lightning's
        FSDP2 loading asks the file for every parameter and buffer, and the frozen parts a module
        keeps out of its state dict (``keep_out_of_state_dict``: the VAE, T5) are in no checkpoint.
        Missing or extra keys of the state dict itself are still refused. A resume from the optimizer
        state of a file that an FSDP2 run did not write (one process's, DDP's: numbered by the
        optimizer's order, not the module's) reads it by parameter name (:func:`optimizer_state_by_name`)."""
        path = Path(self.broadcast(str(checkpoint_path)))
        module = self.lightning_module
        if not path.is_file() or not module.strict_loading:
            return super().load_checkpoint(path, weights_only)
        checkpoint = torch.load(path, mmap=True, map_location="cpu", weights_only=True)
        foreign_optimizer = bool(self.optimizers and checkpoint.get("optimizer_states")) and not checkpoint.get(FSDP2_OPTIMIZER_LAYOUT)
        saved = set(checkpoint["state_dict"])
        del checkpoint  # its keys are all this needs; Lightning reads the file itself
        wanted = set(module.state_dict())  # under FSDP2 its shards: only the names are read
        missing, extra = sorted(wanted - saved), sorted(saved - wanted)
        if missing or extra:
            raise ConfigError(
                f"checkpoint {path} does not fit this model: {len(missing)} of its weights missing ({missing[:3]}), "
                f"{len(extra)} unknown ({extra[:3]}); was it written by another stage or preset?"
            )
        # Lightning would read a one-process optimizer state's numbers as the module's parameter order:
        # such a state is loaded here instead, by name, after Lightning has loaded the rest.
        optimizers = self.optimizers
        module.strict_loading = False  # the state dict's keys match: what Lightning would miss are the frozen parts
        if foreign_optimizer:
            self.optimizers = []
        try:
            checkpoint = super().load_checkpoint(path, weights_only)
        finally:
            module.strict_loading = True
            if foreign_optimizer:
                self.optimizers = optimizers
        if foreign_optimizer:
            self._load_foreign_optimizer_states(checkpoint["optimizer_states"])
        return checkpoint

    def _load_foreign_optimizer_states(self, states: list[dict]) -> None:
        """Load one process's (or DDP's) optimizer ``states``, one per optimizer, into the sharded ones."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        if len(states) != len(self.optimizers):
            raise ConfigError(f"the checkpoint holds {len(states)} optimizer states, this run has {len(self.optimizers)} optimizers")
        options = StateDictOptions(full_state_dict=True, broadcast_from_rank0=True)
        for optimizer, state in zip(self.optimizers, states):
            by_name = optimizer_state_by_name(state, optimizer, self.model)
            set_optimizer_state_dict(self.model, optimizer, optim_state_dict=by_name, options=options)

    def setup_environment(self) -> None:
        # Known only once the cluster environment is: every process of every node shards the model.
        self._data_parallel_size = self.num_nodes * self.num_processes
        self._tensor_parallel_size = 1
        super().setup_environment()


_SHARDED_BUILD = contextvars.ContextVar("drivelaw_sharded_build", default=False)


@contextmanager
def sharded_build(enabled: bool = True) -> Iterator[None]:
    """Models built inside are for an FSDP2 run (:func:`sharded_init_device`); the CLI holds it
    while it instantiates the model when ``trainer.strategy`` is an :class:`FSDP2Strategy`."""
    token = _SHARDED_BUILD.set(enabled)
    try:
        yield
    finally:
        _SHARDED_BUILD.reset(token)


def sharded_init_device() -> torch.device | None:
    """Where a LightningModule builds the transformers it shards: ``meta`` inside
    :func:`sharded_build` on every rank but 0 (the rank is read from the launcher's environment, as
    Lightning does), None (as usual) everywhere else. A model built on the meta device gets its
    weights from rank 0 in :func:`parallelize_for_trainer`, so it must not load any itself."""
    return torch.device("meta") if _SHARDED_BUILD.get() and rank_zero_only.rank != 0 else None


def is_sharded(module: nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(module, FSDPModule)


def reshard(module: nn.Module) -> None:
    """Register the shards as the parameters of every FSDP unit in ``module`` again, freeing the
    gathered ones; nothing for a module that is not sharded. :func:`parallelize` shards a root with
    ``reshard_after_forward=False``, so after a forward no backward follows (evaluation, a plan) the
    root's ``parameters()`` are its gathered full tensors, not DTensor shards, and the next forward
    would reuse them as they are: code that writes parameters in place (the planner's EMA swap) must
    write the shards, and the next forward then gathers what it wrote."""
    from torch.distributed.fsdp import FSDPModule

    for unit in module.modules():
        if isinstance(unit, FSDPModule):
            unit.reshard()  # not recursive; a no-op for a unit already sharded


def enable_activation_checkpointing(module: nn.Module) -> None:
    """Per-block recomputation through the model's own switch (drivelaw's DiTs, or diffusers')."""
    if hasattr(module, "set_gradient_checkpointing"):
        module.set_gradient_checkpointing(True)
    elif hasattr(module, "enable_gradient_checkpointing"):
        module.enable_gradient_checkpointing()
    elif getattr(module, "gradient_checkpointing", False):
        return  # a diffusers submodule whose model switched it on (VideoAutoencoder.configure_model)
    else:
        raise TypeError(f"{type(module).__name__} has no gradient-checkpointing switch; set activation_checkpointing: false")


def average_replicated_grads(module: nn.Module) -> None:
    """Average over the ranks the gradients of the parameters :func:`parallelize` left whole on
    every rank (0-d ones); call it from ``on_after_backward``, when FSDP2 has reduced the rest, so
    every rank issues it at the same point. Nothing happens for a module that is not sharded."""
    import torch.distributed as dist

    names, mesh = getattr(module, "_replicated", ((), None))
    for name in names:
        parameter = module.get_parameter(name)
        if parameter.grad is not None:
            dist.all_reduce(parameter.grad, group=mesh.get_group())  # a sum: gloo has no average
            parameter.grad.div_(mesh.size())


def _cast_all_but(unit: nn.Module, keep: tuple[str, ...], dtype: torch.dtype) -> None:
    """Cast ``unit``'s floating tensor inputs to ``dtype`` before its forward, but for the arguments named in ``keep``."""
    names = list(inspect.signature(unit.forward).parameters)

    def cast(name: str | None, value):
        if name in keep or not (isinstance(value, torch.Tensor) and value.is_floating_point()):
            return value
        return value.to(dtype)

    def hook(_module, args, kwargs):
        args = tuple(cast(names[i] if i < len(names) else None, value) for i, value in enumerate(args))
        return args, {name: cast(name, value) for name, value in kwargs.items()}

    unit.register_forward_pre_hook(hook, with_kwargs=True)


def _input_policy(unit: nn.Module, policy, root: bool):
    """The ``MixedPrecisionPolicy`` of one FSDP unit: ``policy`` itself, or without FSDP2's input cast for
    a root that casts its own inputs and for a unit with ``uncast_inputs`` (cast here, but those)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy

    keep = tuple(getattr(unit, "uncast_inputs", ()))
    if not keep and not (root and getattr(unit, "casts_own_inputs", False)):
        return policy
    if keep:
        _cast_all_but(unit, keep, policy.param_dtype)
    return MixedPrecisionPolicy(param_dtype=policy.param_dtype, reduce_dtype=policy.reduce_dtype, cast_forward_inputs=False)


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
    # FSDP2's cast of the floating inputs to ``param_dtype`` would round noise levels before they are
    # scaled to timesteps (bf16: sigma 0.9983 -> 1.0, timestep 1000 not 998.3; the VAE decoder's temb
    # 0.1987 -> timestep 198 not 198.7). ``casts_own_inputs`` / ``uncast_inputs`` keep them float32,
    # as they are under one GPU's autocast.
    root_policy = _input_policy(module, policy, root=True)
    blocks = list(blocks)
    # FSDP2 cannot shard 0-d parameters (the LTX VAE decoder's timestep_scale_multiplier): each rank
    # keeps them whole; average_replicated_grads averages their gradients after each backward.
    scalars = {p for p in module.parameters() if p.dim() == 0}
    # By name: materializing a meta-device module (load_from_rank0) replaces these parameter objects.
    module._replicated = ([name for name, p in module.named_parameters() if p.dim() == 0 and p.requires_grad], mesh)
    if config.activation_checkpointing and blocks:
        enable_activation_checkpointing(module)
    for block in blocks:
        if config.compile:
            block.compile()
        fully_shard(block, mesh=mesh, mp_policy=_input_policy(block, policy, root=False), reshard_after_forward=config.reshard_after_forward,
                    ignored_params=scalars or None)  # fmt: skip
    # The root's parameters are gathered for its whole forward and kept for the backward.
    fully_shard(module, mesh=mesh, mp_policy=root_policy, reshard_after_forward=False, ignored_params=scalars or None)
    # On the root too, so that a plan's first call initializes FSDP from the root.
    for unit in (*blocks, module):
        for name in FORWARD_METHODS:
            if hasattr(unit, name):
                register_fsdp_forward_method(unit, name)
    return module


def load_from_rank0(module: nn.Module, full_state: dict[str, torch.Tensor], device: torch.device) -> None:
    """Materialize the sharded ``module`` on ``device`` and fill its shards from ``full_state``
    (rank 0's whole state dict; ``{}`` on the other ranks, whose ``module`` may be on the meta device)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

    # A non-persistent buffer is in no state dict: built on the meta device, nothing could fill it.
    unfillable = [f"{prefix}.{name}".lstrip(".") for prefix, sub in module.named_modules()
                  for name in sub._non_persistent_buffers_set if getattr(sub, name, None) is not None and getattr(sub, name).is_meta]  # fmt: skip
    if unfillable:
        raise RuntimeError(f"{type(module).__name__}: non-persistent buffers {unfillable[:3]} were built on the meta device")
    module.to_empty(device=device)
    set_model_state_dict(module, full_state, options=StateDictOptions(full_state_dict=True, broadcast_from_rank0=True))


def parallel_config(trainer) -> ParallelConfig | None:
    """The :class:`ParallelConfig` when ``trainer`` runs an :class:`FSDP2Strategy`, else None."""
    strategy = getattr(trainer, "strategy", None)
    return strategy.parallel_config if isinstance(strategy, FSDP2Strategy) else None


def parallelize_for_trainer(
    trainer, modules: Iterable[tuple[nn.Module, Iterable[nn.Module]]], whole: nn.Module | None = None
) -> None:
    """Apply :func:`parallelize` to each ``(module, blocks)`` when ``trainer`` (a LightningModule's
    ``_trainer``) runs an :class:`FSDP2Strategy`, then give every rank rank 0's weights
    (:func:`load_from_rank0`): of each module, or of ``whole`` at once, a module that holds them all
    and tensors of its own (the VAE's latent statistics beside its sharded encoder and decoder).
    Nothing happens under any other strategy or without a trainer (``load_from_checkpoint`` calls
    ``configure_model`` too), nor to modules already sharded (``configure_model`` runs again for
    ``test`` after ``fit``)."""
    strategy = getattr(trainer, "strategy", None)
    if not isinstance(strategy, FSDP2Strategy):
        return
    modules = [(module, blocks) for module, blocks in modules if not is_sharded(module)]
    if not modules:
        return
    mesh = strategy.device_mesh["data_parallel"]
    loaded = [whole] if whole is not None else [module for module, _ in modules]
    full_states = [part.state_dict() if strategy.global_rank == 0 else {} for part in loaded]
    for part, state in zip(loaded, full_states):
        if any(tensor.is_meta for tensor in state.values()):
            raise RuntimeError(f"rank 0 built {type(part).__name__} on the meta device; it must hold the weights every rank loads")
    for module, blocks in modules:
        parallelize(module, blocks, mesh, strategy.parallel_config)
    for part, state in zip(loaded, full_states):
        load_from_rank0(part, state, strategy.root_device)
    del full_states
