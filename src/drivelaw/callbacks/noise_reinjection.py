"""``NoiseReinjection``: installs the paper's noise-reinjection step hook (sec. 3.3) on a video model.

Inference only: the hook is in the model's ``sampling_hooks`` while predicting, validating and
testing, and removed again afterwards, so training never pays for it. A model samples with one
reinjection at most: a ``NoiseReinjection`` later in the callback list replaces the hook of an
earlier one, so an ablation overlay appends its own (``trainer.callbacks+:``, e.g. ``steps: 0`` for
off) instead of rewriting the stage's whole list, and the stage's other callbacks stay as given. The hook decodes the
x0 estimate with the model's VAE (clean decode, t = 0) before each of the first ``steps`` steps.
Cost per reinjected step: one VAE decode, plus one DiT pass with ``x0_from: extra_pass`` (the
paper, and the published implementation) or none with ``previous_step`` (reuses the previous
step's velocity; step 0 still pays one extra pass). ``benchmarks/video_sampling.py`` measures both.
``recipe: official`` runs the released inference's step instead of drivelaw's paper-following one
(:class:`~drivelaw.diffusion.reinjection.ReinjectionHook`; README "Official weights").
"""

from __future__ import annotations

from typing import Literal

from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn

from drivelaw.diffusion.reinjection import ReinjectionHook


class NoiseReinjection(Callback):
    def __init__(
        self,
        beta: float = 1.0,
        strength: float = 0.3,
        steps: int = 3,
        x0_from: Literal["extra_pass", "previous_step"] = "extra_pass",
        x0_estimate: Literal["paper", "official"] | None = None,
        recipe: Literal["paper", "official"] = "paper",
    ) -> None:
        """
        Args:
            beta: Threshold factor: a pixel is high-frequency when its |Laplacian| > beta * std of its frame.
            strength: Noise strength sigma' added on the masked latent tokens.
            steps: Reinject before the first ``steps`` sampler steps (0: never; ``configs/ablations/reinjection_off.yaml``).
            x0_from: ``extra_pass`` (one more DiT pass per reinjected step) or ``previous_step`` (reuse).
            x0_estimate: ``paper`` (``x_s - s v``, the clean estimate) or ``official`` (the released
                code's ``x_s + s v``; with ``recipe: paper`` the sign alone,
                ``configs/ablations/reinjection_official_x0.yaml``); null: the recipe's.
            recipe: ``paper`` (default: drivelaw's step, the paper's eq. 6-8) or ``official``: the
                released inference's step (x0 pass without the anchor frame, history tokens at the
                step's level, ``x_s + s v``, its mask arithmetic, noise on the history tokens too;
                ``configs/official/video_predict.yaml``). Needs ``x0_from: extra_pass``.
        """
        if steps < 0 or strength < 0 or beta < 0:
            raise ValueError(f"beta={beta}, strength={strength} and steps={steps} must be >= 0")
        self.beta, self.strength, self.steps, self.x0_from, self.x0_estimate = beta, strength, steps, x0_from, x0_estimate
        self.recipe = recipe
        # Bad x0_from / x0_estimate / recipe values are refused now, not at the first prediction.
        ReinjectionHook(lambda latents: latents, beta, strength, steps, x0_from, x0_estimate, recipe)
        self.hook: ReinjectionHook | None = None

    def install(self, pl_module) -> ReinjectionHook | None:
        if not hasattr(pl_module, "sampling_hooks"):
            rank_zero_warn(f"NoiseReinjection does nothing on {type(pl_module).__name__}: it samples no video")
            return None
        self.hook = ReinjectionHook(
            lambda latents: pl_module.vae.decode(latents), self.beta, self.strength, self.steps, self.x0_from,
            self.x0_estimate, self.recipe,
        )
        # an earlier NoiseReinjection's hook (the stage's, when an overlay appended this one) makes way
        pl_module.sampling_hooks[:] = [hook for hook in pl_module.sampling_hooks if not isinstance(hook, ReinjectionHook)]
        pl_module.sampling_hooks.append(self.hook)
        return self.hook

    def remove(self, pl_module) -> None:
        if self.hook is not None and self.hook in pl_module.sampling_hooks:
            pl_module.sampling_hooks.remove(self.hook)
        self.hook = None

    def on_predict_start(self, trainer, pl_module) -> None:
        self.install(pl_module)

    def on_predict_end(self, trainer, pl_module) -> None:
        self.remove(pl_module)

    def on_validation_start(self, trainer, pl_module) -> None:
        self.install(pl_module)

    def on_validation_end(self, trainer, pl_module) -> None:
        self.remove(pl_module)

    def on_test_start(self, trainer, pl_module) -> None:
        self.install(pl_module)

    def on_test_end(self, trainer, pl_module) -> None:
        self.remove(pl_module)
