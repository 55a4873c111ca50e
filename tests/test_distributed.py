"""FSDP2 on 2 CPU processes (gloo): sharded training matches one process step by step, and a
sharded checkpoint serves the single-process commands."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from drivelaw.distributed import FSDP2Strategy, ParallelConfig

from helpers import drivelaw_command, subprocess_env, tiny_clip_overrides

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def sharded_runs(tmp_path_factory) -> Path:
    """Both cases of ``distributed_worker.py`` on 2 gloo processes, in one launch."""
    out = tmp_path_factory.mktemp("sharded")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               str(HERE / "distributed_worker.py"), str(out)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=subprocess_env())
    assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.mark.parametrize("case", ["video", "action"])  # the Video DiT with activation checkpointing, the Action DiT
def test_sharded_training_matches_one_process_step_by_step(case, sharded_runs):
    ranks = [json.loads((sharded_runs / f"{case}-rank{rank}.json").read_text()) for rank in range(2)]
    for record in ranks:
        assert record["sharded"] == pytest.approx(record["reference"], rel=1e-5, abs=1e-6)
        assert record["reference"][0] != record["reference"][-1]  # it trained
        if case == "action":  # the trained models plan alike, the sharded one through project_features
            reference_plan, sharded_plan = record["planned"]
            assert torch.allclose(torch.tensor(sharded_plan), torch.tensor(reference_plan), atol=1e-5)
    # Each rank holds about half of every parameter.
    assert sum(r["local_params"] for r in ranks) == ranks[0]["params"]
    assert max(r["local_params"] for r in ranks) < 0.6 * ranks[0]["params"]


def test_sharded_build_puts_the_dit_on_rank_0_only(sharded_runs):
    """Rank 1 builds the Video DiT on the meta device (another seed, no weights) and ends with rank 0's."""
    ranks = [json.loads((sharded_runs / f"meta-rank{rank}.json").read_text()) for rank in range(2)]
    assert [r["device"] for r in ranks] == ["None", "meta"]
    assert [r["built_on_meta"] for r in ranks] == [False, True]
    assert all(r["equal_to_rank0"] for r in ranks)


def test_sharded_dits_embed_float32_timesteps_under_bf16_parameters(sharded_runs):
    """FSDP2 casts a root's floating inputs to ``param_dtype``; the DiTs cast their own, so the noise
    levels reach the timestep embeddings unrounded (bf16 made sigma 0.9983 timestep 1000, as 1.0)."""
    for rank in range(2):
        record = json.loads((sharded_runs / f"timestep-rank{rank}.json").read_text())
        assert record["output_dtypes"] == ["torch.bfloat16"] * 2  # the blocks did run in bf16
        video = torch.tensor(record["video"]["values"]).view(4, 2)  # (frame, token)
        assert record["video"]["dtype"] == "torch.float32"
        assert torch.allclose(video, torch.tensor(record["sigma"])[:, None].expand(4, 2) * 1000, rtol=0, atol=1e-3)
        assert len(set(video[:, 0].tolist())) == 4
        assert record["action"]["dtype"] == "torch.float32"
        assert record["action"]["values"] == record["sigma"]


def test_sharded_vae_decoder_embeds_float32_timesteps_under_bf16_parameters(sharded_runs):
    """Stage 0 under FSDP2: the decoder and its up blocks (FSDP units) keep ``temb`` float32, so every
    timestep embedding sees 1000 t unrounded (bf16 gave 198.0 for t = 0.1987), while the blocks run in bf16."""
    for rank in range(2):
        record = json.loads((sharded_runs / f"vae-timestep-rank{rank}.json").read_text())
        assert record["output_dtype"] == "torch.bfloat16"
        assert len(record["seen"]) == 5  # the mid block's, three up blocks', the decoder's own
        for name, seen in record["seen"].items():
            assert seen["dtype"] == "torch.float32", name
            assert seen["values"] == pytest.approx([1000 * t for t in record["temb"]], abs=1e-3), name


def test_sharded_init_device_is_none_outside_a_sharded_build():
    from drivelaw.distributed import sharded_build, sharded_init_device

    assert sharded_init_device() is None
    with sharded_build():
        assert sharded_init_device() is None  # this process is rank 0
    with sharded_build(False):
        assert sharded_init_device() is None


def test_parallel_config_refuses_unknown_dtypes():
    with pytest.raises(ValueError, match="param_dtype='bf16'"):
        ParallelConfig(param_dtype="bf16")
    with pytest.raises(ValueError, match="reduce_dtype"):
        FSDP2Strategy(reduce_dtype="half")


CONFIGS = HERE.parent / "configs"
EXACT = ["--data.init_args.rank_split=batch", "--model.init_args.training_noise=keyed"]
"""One process's batches sliced over the ranks, and noise per sample key: N ranks train as one process."""
EMA_AVERAGING = ["--model.init_args.ema.update_after_step=0", "--model.init_args.ema.decay=0.9"]
"""Stage 3's EMA averaging from the first step (configs/stage3.yaml's copies the weights for 3000 steps):
decays 0, 0.56, 0.70, 0.77 in 4 steps (the released warm-up)."""


def tiny_fit_args(stage: str, root: Path, cache: Path, trainer: str | None = None, step_log: bool = True) -> list[str]:
    """A 4-step tiny ``stage`` fit validating on one batch after step 3 (stage 3) or 4 (stage 2): on
    2 processes at batch 1 under ``configs/trainer/<trainer>``, or on one at batch 2 without it;
    ``step_log``: logging its step losses to ``root/steps.jsonl`` and its ``val/`` metrics to
    ``root/val.jsonl``."""
    if trainer:
        stacked = ["--config", str(CONFIGS / "trainer" / trainer), "--trainer.devices=2", "--data.init_args.batch_size=1"]
        if trainer == "fsdp.yaml":
            stacked.append("--trainer.strategy.init_args.param_dtype=float32")  # exact comparison: no bf16 gather
    else:
        stacked = ["--trainer.devices=1", "--data.init_args.batch_size=2"]
    if stage == "stage2":
        specific = ["--model.init_args.init_checkpoint=none", "--trainer.val_check_interval=4", "--trainer.limit_val_batches=1",
                    "--model.init_args.ema_decay=0.9"]  # fmt: skip
    else:  # 4 history frames at 2 Hz and 8 poses at 2 Hz need 49 frames at 8 fps
        specific = ["--model.init_args.video_checkpoint=none", "--data.init_args.synthetic.frames=49",
                    "--model.init_args.normalizer_batches=2", "--trainer.val_check_interval=3", "--trainer.limit_val_batches=1",
                    *EMA_AVERAGING]  # fmt: skip
    log = ["--trainer.callbacks+=step_log.StepLog", f"--trainer.callbacks.path={root / 'steps.jsonl'}",
           f"--trainer.callbacks.val_path={root / 'val.jsonl'}"] if step_log else []  # fmt: skip
    return ["--config", str(CONFIGS / f"{stage}.yaml"), "--config", str(CONFIGS / "tiny.yaml"), *stacked,
            "--trainer.accelerator=cpu", "--trainer.max_steps=4", "--data.init_args.num_workers=0",
            *tiny_clip_overrides(), *specific, *EXACT,
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}", *log]  # fmt: skip


def fit(args: list[str], torchrun: bool = False) -> None:
    """``drivelaw fit`` in a subprocess; ``torchrun``: its 2 processes started by torchrun, else
    Lightning starts them itself from ``--trainer.devices``."""
    command = drivelaw_command("fit", *args, processes=2 if torchrun else 1)
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=subprocess_env())
    assert done.returncode == 0, done.stderr[-3000:]


def global_steps(root: Path) -> dict[int, tuple[list[str], float]]:
    """Per step: the global batch's keys (rank 0's first) and its loss (the mean over ranks)."""
    records: dict[int, list[dict]] = {}
    for record in map(json.loads, (root / "steps.jsonl").read_text().splitlines()):
        records.setdefault(record["step"], []).append(record)
    steps = {}
    for step, ranks in records.items():
        ranks.sort(key=lambda r: r["rank"])
        steps[step] = ([key for r in ranks for key in r["keys"]], sum(r["loss"] for r in ranks) / len(ranks))
    return steps


def assert_same_training(root: Path, reference: Path) -> None:
    ours, theirs = global_steps(root), global_steps(reference)
    assert sorted(ours) == sorted(theirs) == [1, 2, 3, 4]
    for step, (keys, loss) in theirs.items():
        assert ours[step][0] == keys, step  # the same global batch
        assert ours[step][1] == pytest.approx(loss, rel=1e-5), step
    assert len({loss for _, loss in theirs.values()}) == 4  # it trained on 4 different batches


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """The synthetic shards (and nothing else) all runs of this module share."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def single_runs(tmp_path_factory, cache):
    """``stage -> root`` of the one-process reference fit, run on first use."""
    base, roots = tmp_path_factory.mktemp("single"), {}

    def run(stage: str) -> Path:
        if stage not in roots:
            from drivelaw.commands.main import main

            roots[stage] = base / stage
            assert main(["fit", *tiny_fit_args(stage, roots[stage], cache)]) == 0  # here: no second import of the stack
        return roots[stage]

    return run


def test_fsdp_stage2_fit_matches_one_process_and_its_checkpoint_serves_predict_and_export(tmp_path, cache, single_runs):
    from drivelaw.checkpoint_files import checkpoint_file, is_sharded_checkpoint
    from drivelaw.commands.main import main

    root = tmp_path / "fsdp"
    # Clips generated with the sharded EMA after steps 2 and 4: every rank runs the generation (its
    # forwards gather from all ranks), and the EMA, gathered by it, is averaged on its shards after.
    generations = ["--trainer.callbacks+=drivelaw.callbacks.FVDLogger", "--trainer.callbacks.every_n_steps=2",
                   "--trainer.callbacks.num_clips=1", "--trainer.callbacks.sampling_steps=2"]  # fmt: skip
    fit([*tiny_fit_args("stage2", root, cache, "fsdp.yaml"), *generations], torchrun=True)
    assert_same_training(root, single_runs("stage2"))
    assert sorted(path.parent.name for path in root.rglob("generations/*/*.mp4")) == ["step_0000002", "step_0000004"]
    (folder,) = root.rglob("last.ckpt")
    assert is_sharded_checkpoint(folder) and len(list(folder.glob("*.distcp"))) == 2  # one shard per rank
    # The EMA of the Video DiT, sharded like it, ends where one process's does (Adam turns the
    # gradients' summation order into weight differences of ~4e-5 here; EMA and DiT differ by ~2e-3).
    (reference,) = single_runs("stage2").rglob("last.ckpt")
    ours, theirs = (torch.load(checkpoint_file(str(path)), map_location="cpu", weights_only=True)["state_dict"]
                    for path in (folder, reference))  # fmt: skip
    ema = [key for key in theirs if key.startswith("ema.module.")]
    assert ema and int(ours["ema.n_averaged"]) == int(theirs["ema.n_averaged"]) == 4
    assert all(torch.allclose(ours[key], theirs[key], atol=2e-4) for key in ema)

    single = tiny_fit_args("stage2", root, cache, step_log=False)
    assert main(["predict", *single, f"--ckpt_path={folder}", "--trainer.limit_predict_batches=1"]) == 0
    assert list(root.rglob("predictions/*.png"))
    assert main(["export", "--ckpt", str(folder), "--out", str(tmp_path / "export")]) == 0
    assert (tmp_path / "export" / "transformer" / "config.json").is_file()


def test_ddp_stage2_fit_matches_one_process(tmp_path, cache, single_runs):
    """Launched as the README does: Lightning starts the second process from ``--trainer.devices=2``."""
    fit(tiny_fit_args("stage2", tmp_path / "ddp", cache, "ddp.yaml"))
    assert_same_training(tmp_path / "ddp", single_runs("stage2"))
    (checkpoint,) = (tmp_path / "ddp").rglob("last.ckpt")
    assert checkpoint.is_file()


def validation_plans(root: Path) -> dict[int, dict[str, float]]:
    """Per validation (by step): the L2 errors of its plans (``val/l2_*``) and its action loss (noise
    per sample key, as the plans'), averaged over the ranks."""
    records = map(json.loads, (root / "val.jsonl").read_text().splitlines())
    wanted = ("val/l2_", "val/action_loss")
    return {r["step"]: {name: value for name, value in r["metrics"].items() if name.startswith(wanted)} for r in records}


def last_state(root: Path) -> dict[str, torch.Tensor]:
    """The ``state_dict`` of the run's ``last.ckpt`` (a sharded folder read through its consolidated copy)."""
    from drivelaw.checkpoint_files import checkpoint_file

    (path,) = root.rglob("last.ckpt")
    return torch.load(checkpoint_file(path), map_location="cpu", weights_only=True)["state_dict"]


def ema_pairs(state: dict[str, torch.Tensor]) -> list[tuple[str, str]]:
    """``(averaged, live)`` keys of every EMA weight in a planner ``state``."""
    from drivelaw.models.planning_policy import EMA_PART_PREFIXES, EMA_PREFIX

    pairs = []
    for key in (key for key in state if key.startswith(EMA_PREFIX)):
        part, rest = key[len(EMA_PREFIX) :].split(".", 1)
        pairs.append((key, EMA_PART_PREFIXES[part] + rest))
    return pairs


@pytest.mark.parametrize("trainer", ["fsdp.yaml", "ddp.yaml"])
def test_stage3_fit_on_two_processes_matches_one_process(tmp_path, cache, single_runs, trainer):
    """The tiny planner with its Video DiT (video_mode: isolated: action and video losses) and an EMA
    that averages: the validation after step 3 plans with the EMA swapped in (under FSDP2 into the
    sharded modules, whose roots stay gathered after a forward without backward), step 4 trains the
    live weights again, and last.ckpt holds one process's EMA, which planning from it uses."""
    root, reference = tmp_path / "run", single_runs("stage3")
    fit(tiny_fit_args("stage3", root, cache, trainer), torchrun=True)
    assert_same_training(root, reference)
    plans, reference_plans = validation_plans(root), validation_plans(reference)
    assert sorted(plans) == sorted(reference_plans) == [3]
    assert plans[3] == pytest.approx(reference_plans[3], rel=1e-5)
    # The EMA's weights end where one process's do (here within 8e-6); they stand apart from the live
    # weights (by 1.6e-3), so an average of other weights, or none, would show.
    ours, theirs = last_state(root), last_state(reference)
    pairs = ema_pairs(theirs)
    assert pairs and int(ours["ema.averaged.n_averaged"]) == int(theirs["ema.averaged.n_averaged"]) == 4
    assert all(torch.allclose(ours[average], theirs[average], atol=1e-4) for average, _ in pairs)
    assert max((theirs[average] - theirs[live]).abs().max().item() for average, live in pairs) > 1e-3
    if trainer == "fsdp.yaml":  # the sharded checkpoint, read on one process, plans with the average
        from drivelaw.api import DriveLaW

        (folder,) = root.rglob("last.ckpt")
        planning = DriveLaW.from_checkpoint(folder).model.state_dict()
        assert all(torch.equal(planning[live], ours[average]) for average, live in pairs)
        assert_two_process_test_scores_as_one(tmp_path, cache, folder, trainer)


def assert_two_process_test_scores_as_one(tmp_path: Path, cache: Path, checkpoint: Path, trainer: str) -> None:
    """``drivelaw test`` of ``checkpoint`` on 2 processes under ``trainer`` gives one process's metrics:
    every clip once, the padding step run and not scored (:func:`tiny_test_args`)."""
    from drivelaw.commands.main import main

    one, two = tmp_path / "test-one", tmp_path / "test-two"
    assert main(["test", *tiny_test_args(one, cache, checkpoint, processes=1)]) == 0
    run_on_two_processes("test", tiny_test_args(two, cache, checkpoint, processes=2, trainer=trainer))
    ours, theirs = reported_metrics(two), reported_metrics(one)
    assert theirs["scenes"] == ours["scenes"] == 5  # every clip, none twice
    assert sorted(ours) == sorted(theirs)
    for name, value in theirs.items():
        assert ours[name] == pytest.approx(value, rel=1e-5, abs=1e-5, nan_ok=True), name


def test_an_fsdp_fit_saving_one_file_checkpoints_resumes_from_them(tmp_path, cache, single_runs):
    """``save_distributed_checkpoint: false`` gathers each checkpoint into one file, without the
    frozen VAE and T5; Lightning's FSDP2 loading asked that file for them (KeyError), so such a run
    could not resume (FSDP2Strategy.load_checkpoint); the file resumes on one process too. A
    one-process run's file, whose optimizer state numbers the parameters by the optimizer's order (it
    stopped Lightning's FSDP2 loading with a size mismatch), resumes under FSDP2 and trains on as one
    process does."""
    from drivelaw.commands.main import main

    root = tmp_path / "one-file"
    args = [arg for arg in tiny_fit_args("stage3", root, cache, "fsdp.yaml", step_log=False) if not arg.startswith("--trainer.max_steps")]
    args += ["--trainer.strategy.init_args.save_distributed_checkpoint=false", "--trainer.val_check_interval=2"]
    fit([*args, "--trainer.max_steps=2"], torchrun=True)
    (checkpoint,) = root.rglob("last.ckpt")
    assert checkpoint.is_file()
    fit([*args, "--trainer.max_steps=3", f"--ckpt_path={checkpoint}"], torchrun=True)
    resumed = max(root.rglob("last.ckpt"), key=lambda path: path.stat().st_mtime)  # the resumed run's own folder
    assert resumed != checkpoint and torch.load(resumed, map_location="cpu", weights_only=True)["global_step"] == 3
    # The same file resumed on one process trains step 3 as the FSDP2 resume did.
    def single(root: Path) -> list[str]:  # the same run on one process
        return [*tiny_fit_args("stage3", root, cache, step_log=False), "--trainer.val_check_interval=2"]

    assert main(["fit", *single(tmp_path / "from-fsdp-single"), "--trainer.max_steps=3", f"--ckpt_path={checkpoint}"]) == 0
    assert_trained_on_alike(resumed, tmp_path / "from-fsdp-single", step=3)

    # The one-process reference's step-4 checkpoint, resumed to step 5 under FSDP2 and on one process.
    (one_process,) = single_runs("stage3").rglob("last.ckpt")
    sharded_root, single_root = tmp_path / "from-one-process-fsdp", tmp_path / "from-one-process-single"
    sharded_args = [arg for arg in args if not arg.startswith("--trainer.default_root_dir")]
    fit([*sharded_args, f"--trainer.default_root_dir={sharded_root}", "--trainer.max_steps=5", f"--ckpt_path={one_process}"], torchrun=True)
    assert main(["fit", *single(single_root), "--trainer.max_steps=5", f"--ckpt_path={one_process}"]) == 0
    (sharded_file,) = sharded_root.rglob("last.ckpt")
    assert_trained_on_alike(sharded_file, single_root, step=5)


def assert_trained_on_alike(checkpoint: Path, single_root: Path, step: int) -> None:
    """``checkpoint`` (one file) and ``single_root``'s last.ckpt, both resumed from one checkpoint and
    trained to ``step``: Adam's moments went on from the resumed step (a fresh optimizer state would
    count 1 step and move each weight by ~lr), and the weights are equal (measured within 2e-7;
    from a fresh state 1.8e-3 apart)."""
    (single_file,) = single_root.rglob("last.ckpt")
    ours, alone = (torch.load(path, map_location="cpu", weights_only=True) for path in (checkpoint, single_file))
    assert ours["global_step"] == alone["global_step"] == step
    for state in (ours, alone):
        assert {int(values["step"]) for optimizer in state["optimizer_states"] for values in optimizer["state"].values()} == {step}
    weights = [key for key, value in alone["state_dict"].items() if value.is_floating_point()]
    assert weights and all(torch.allclose(ours["state_dict"][key], alone["state_dict"][key], atol=1e-5) for key in weights)


def tiny_stage0_args(root: Path, cache: Path, trainer: str, *extra: str) -> list[str]:
    """A tiny stage-0 fit on 2 processes at batch 1 under ``configs/trainer/<trainer>``, without validation."""
    return ["--config", str(CONFIGS / "stage0_vae.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--config", str(CONFIGS / "trainer" / trainer), "--trainer.devices=2", "--trainer.accelerator=cpu",
            "--trainer.limit_val_batches=0", "--data.init_args.batch_size=1", "--data.init_args.num_workers=0",
            *[arg for arg in tiny_clip_overrides() if "sampling_steps" not in arg],
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}", *extra]  # fmt: skip


def test_fsdp_stage0_fit_gives_a_vae_that_exports(tmp_path, cache):
    """Stage 0 under FSDP2: encoder and decoder sharded (rank 1 builds them on the meta device), the
    decoder's 0-d parameter whole on each rank, the GAN's discriminator on from step 1 (its optimizer
    steps through the strategy, uncounted); the sharded checkpoint exports a diffusers VAE."""
    from diffusers import AutoencoderKLLTXVideo

    from drivelaw.commands.main import main

    root = tmp_path / "stage0"
    args = tiny_stage0_args(root, cache, "fsdp.yaml", "--trainer.strategy.init_args.param_dtype=float32",
                            "--trainer.max_steps=2", "--model.init_args.gan_start_step=1")  # fmt: skip
    fit(args)
    (folder,) = root.rglob("last.ckpt")
    assert main(["export", "--ckpt", str(folder), "--out", str(tmp_path / "vae")]) == 0
    vae = AutoencoderKLLTXVideo.from_pretrained(tmp_path / "vae" / "vae")
    assert vae.decoder.timestep_scale_multiplier.dim() == 0 and vae.latents_std.gt(0).all()


def test_ddp_stage0_gan_is_refused_without_find_unused_parameters_and_keeps_the_ranks_equal_with_it(tmp_path, cache):
    """The discriminator steps on a second backward pass a batch, which reaches its parameters only.
    Under ddp.yaml as shipped (``find_unused_parameters: false``) DDP stopped at the step after the GAN
    came on (step 5001 of stage0_vae.yaml) with "parameters that were not used"; the run is now
    refused before its first step. With the flag on, both ranks keep equal VAEs and discriminators
    (their batches differ, so unsynchronized gradients would part them)."""
    args = tiny_stage0_args(tmp_path / "stage0", cache, "ddp.yaml", "--trainer.max_steps=3", "--model.init_args.gan_start_step=0")
    done = subprocess.run(drivelaw_command("fit", *args, processes=2), capture_output=True, text=True, timeout=240, env=subprocess_env())
    assert done.returncode != 0 and "under DDP needs find_unused_parameters" in done.stderr
    assert not list((tmp_path / "stage0").rglob("*.ckpt"))
    digest = tmp_path / "digest"
    fit([*args, "--trainer.strategy.init_args.find_unused_parameters=true",
         "--trainer.callbacks+=rank_digest.ParameterDigest", f"--trainer.callbacks.path={digest}"], torchrun=True)  # fmt: skip
    ranks = [json.loads(Path(f"{digest}.{rank}.json").read_text()) for rank in (0, 1)]
    assert ranks[0]["discriminator"] and ranks[0] == ranks[1]


def validation_metrics(root: Path) -> dict[int, dict[str, float]]:
    """Per validation (by step): its ``val/`` metrics."""
    return {r["step"]: r["metrics"] for r in map(json.loads, (root / "val.jsonl").read_text().splitlines())}


def micro_batch_steps(root: Path, accumulated: int) -> dict[int, tuple[list[str], float]]:
    """Per optimizer step of a one-process run under ``accumulate_grad_batches=accumulated``: its
    micro-batches' keys and their summed losses (Lightning logs each divided by ``accumulated``)."""
    records = [json.loads(line) for line in (root / "steps.jsonl").read_text().splitlines()]
    groups = [records[i : i + accumulated] for i in range(0, len(records), accumulated)]
    return {group[-1]["step"]: ([key for r in group for key in r["keys"]], sum(r["loss"] for r in group)) for group in groups}


@pytest.mark.parametrize("stage", ["stage2", "stage3"])
def test_gradient_accumulation_trains_and_validates_as_the_whole_batch(tmp_path, cache, single_runs, stage):
    """Batch 1 with 2 accumulated micro-batches (README: how a smaller GPU keeps the paper's global
    batch) against batch 2: the same batches and losses, the EMA updated once per optimizer step, and
    the same validation (noise per sample key; Lightning counts ``val_check_interval`` and
    ``normalizer_batches`` in micro-batches)."""
    from drivelaw.commands.main import main

    root, reference = tmp_path / "accumulated", single_runs(stage)
    args = [arg for arg in tiny_fit_args(stage, root, cache) if arg != "--data.init_args.batch_size=2"]
    twice = {"stage2": ["--trainer.val_check_interval=8"],
             "stage3": ["--trainer.val_check_interval=6", "--model.init_args.normalizer_batches=4"]}[stage]  # fmt: skip
    assert main(["fit", *args, "--data.init_args.batch_size=1", "--trainer.accumulate_grad_batches=2",
                 "--trainer.limit_val_batches=2", *twice]) == 0  # fmt: skip
    ours, theirs = micro_batch_steps(root, 2), global_steps(reference)
    assert sorted(ours) == sorted(theirs) == [1, 2, 3, 4]
    for step, (keys, loss) in theirs.items():
        assert ours[step][0] == keys and ours[step][1] == pytest.approx(loss, rel=1e-5), step
    validations, expected = validation_metrics(root), validation_metrics(reference)
    assert sorted(validations) == sorted(expected) == ([3] if stage == "stage3" else [4])
    for step, metrics in expected.items():
        assert validations[step] == pytest.approx(metrics, rel=1e-5), step
    mine, yours = last_state(root), last_state(reference)
    counter = "ema.averaged.n_averaged" if stage == "stage3" else "ema.n_averaged"
    assert int(mine[counter]) == int(yours[counter]) == 4
    floats = [key for key in yours if yours[key].is_floating_point()]
    assert all(torch.allclose(mine[key], yours[key], atol=2e-4) for key in floats)


def tiny_test_args(root: Path, cache: Path, checkpoint: Path, processes: int, trainer: str = "ddp.yaml") -> list[str]:
    """``drivelaw test`` of the tiny stage-3 planner at batch 2 on 5 test clips (shards of 2, 2 and 1):
    on 2 processes the ranks hold 3 and 2 clips, so one rank pads a step; equal batches would have
    scored 4 of the 5. Each rank reads its own shards (``rank_split: shard``)."""
    fit_args = [arg for arg in tiny_fit_args("stage3", root, cache, step_log=False)
                if arg not in ("--trainer.devices=1", "--data.init_args.rank_split=batch")]  # fmt: skip
    ranks = ["--config", str(CONFIGS / "trainer" / trainer), "--trainer.devices=2"] if processes > 1 else []
    if processes > 1 and trainer == "fsdp.yaml":
        ranks.append("--trainer.strategy.init_args.param_dtype=float32")  # exact comparison: no bf16 gather
    return [*fit_args, *ranks, "--data.init_args.batch_size=2", "--data.init_args.synthetic.test_scenes=5",
            f"--ckpt_path={checkpoint}", "--trainer.logger=false"]  # fmt: skip


def reported_metrics(root: Path) -> dict:
    (path,) = root.rglob("test_metrics.json")
    return json.loads(path.read_text())["planning"]["metrics"]


def trajectories_of(root: Path) -> dict[str, dict]:
    (path,) = root.rglob("trajectories.json")
    return json.loads(path.read_text())["trajectories"]


def run_on_two_processes(command: str, args: list[str]) -> None:
    done = subprocess.run(drivelaw_command(command, *args, processes=2), capture_output=True, text=True, timeout=240,
                          env=subprocess_env())  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]


def test_ddp_test_and_predict_on_two_processes_take_every_test_clip_once_as_one_process(tmp_path, cache, single_runs):
    """The shorter rank pads its last step with a copy of its last batch (the other's last batch has
    one clip, whose reliance forwards run unscored); the padding rows are neither scored nor written."""
    from drivelaw.commands.main import main

    (checkpoint,) = single_runs("stage3").rglob("last.ckpt")
    one, two = tmp_path / "one", tmp_path / "two"
    assert_two_process_test_scores_as_one(tmp_path, cache, checkpoint, "ddp.yaml")
    # Under FSDP2 too, from the same one-file checkpoint (without the frozen VAE and T5, which
    # Lightning's FSDP2 loading asked the file for: KeyError).
    assert_two_process_test_scores_as_one(tmp_path / "fsdp", cache, checkpoint, "fsdp.yaml")

    predict = ["--data.init_args.predict_split=test"]
    assert main(["predict", *tiny_test_args(one, cache, checkpoint, processes=1), *predict]) == 0
    run_on_two_processes("predict", [*tiny_test_args(two, cache, checkpoint, processes=2), *predict])
    ours, theirs = trajectories_of(two), trajectories_of(one)
    assert sorted(ours) == sorted(theirs) and len(theirs) == 5  # both ranks' plans, each once
    for key, record in theirs.items():
        assert torch.allclose(torch.tensor(ours[key]["plan"]), torch.tensor(record["plan"]), atol=2e-4), key  # noise per key


def cached_keys(folder: Path) -> list[str]:
    """The sample keys of every feature shard in ``folder`` (all ranks'), repeats kept."""
    import tarfile

    keys = []
    for path in sorted(folder.glob("*-features-*.tar")):
        with tarfile.open(path) as tar:
            keys += [member.name.split(".", 1)[0] for member in tar if member.name.endswith(".features.npy")]
    return keys


def test_cache_features_on_two_processes_writes_every_test_clip_once(tmp_path, cache):
    """Both ranks' shards together hold each of the 5 test clips once: the padding step's features are computed, not written."""
    args = [arg for arg in tiny_test_args(tmp_path, cache, Path("none"), processes=2) if not arg.startswith("--ckpt_path")]
    args += ["--config", str(CONFIGS / "ablations" / "video_mode_frozen.yaml"), "--out", str(tmp_path / "features"),
             "--split", "test", "--dtype", "float32"]  # fmt: skip
    run_on_two_processes("cache-features", args)
    keys = cached_keys(tmp_path / "features")
    assert len(keys) == len(set(keys)) == 5
    assert {path.name.split("-")[2] for path in (tmp_path / "features").glob("*.tar")} == {"r0", "r1"}
