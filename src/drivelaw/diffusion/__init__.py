"""Flow matching for the video model: math, schedules, Euler sampler, noise reinjection.

Plain torch, no Lightning. One convention throughout (details in ``flow.py``):
``x_s = (1 - s) x0 + s eps`` with ``s = 0`` clean and ``s = 1`` noise, the model predicts
``v = eps - x0``; latents are ``(B, C, F, h, w)`` and noise levels are per token ``(B, F, h, w)``.
"""

from drivelaw.diffusion.anchor import AnchorFrame, anchored
from drivelaw.diffusion.flow import (
    TokenSigmas,
    add_noise,
    conditioning_frame_mask,
    expand_sigma,
    flow_matching_loss,
    noise_from_velocity,
    sample_token_sigmas,
    velocity_target,
    x0_from_velocity,
)
from drivelaw.diffusion.reinjection import ReinjectionHook, high_frequency_mask, to_latent_mask
from drivelaw.diffusion.sampler import FlowEulerSampler, SampleResult, StepState, guided
from drivelaw.diffusion.schedules import (
    LTX_VIDEO_091,
    PLAIN,
    FlowSchedule,
    LinearQuadraticSchedule,
    linear_quadratic_sigmas,
    time_shift,
)

__all__ = [
    "LTX_VIDEO_091",
    "AnchorFrame",
    "PLAIN",
    "FlowEulerSampler",
    "FlowSchedule",
    "LinearQuadraticSchedule",
    "ReinjectionHook",
    "SampleResult",
    "StepState",
    "TokenSigmas",
    "add_noise",
    "anchored",
    "conditioning_frame_mask",
    "expand_sigma",
    "flow_matching_loss",
    "guided",
    "high_frequency_mask",
    "linear_quadratic_sigmas",
    "noise_from_velocity",
    "sample_token_sigmas",
    "time_shift",
    "to_latent_mask",
    "velocity_target",
    "x0_from_velocity",
]
