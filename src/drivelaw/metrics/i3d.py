"""Inception-I3D (Carreira & Zisserman 2017), RGB stream, Kinetics-400 head: the FVD detector.

The standard architecture: Inception-v1 inflated to 3D, TensorFlow "SAME" padding computed from the
input size, batch norm after every convolution, a ``[2, 7, 7]`` average pool and a 1x1x1 logits
convolution. Module and parameter names follow the widely used PyTorch port (piergiaj/pytorch-i3d,
as loaded by VideoGPT/TATS), so its ``i3d_pretrained_400.pt`` state dict loads with a strict check:
``Conv3d_1a_7x7.conv3d.weight``, ``Mixed_3b.b1b.bn.running_mean``, ``logits.conv3d.bias``, ...

Input: ``(B, 3, T, 224, 224)`` RGB in [-1, 1], ``T = 16`` by the FVD convention.
Output: the 400 Kinetics logits (pre-softmax), averaged over the remaining time steps: ``(B, 400)``.
At 224 px and ``T >= 9`` the final pool is the standard ``[2, 7, 7]`` one; smaller inputs (smoke
tests only) pool over the whole remaining map instead of failing.

Dropout before the logits is left out (identity at evaluation); it holds no weights.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ---------------------------------------------------------------------------------------------
# Same-padding helpers
# ---------------------------------------------------------------------------------------------


def same_padding(size: tuple[int, ...], kernel: tuple[int, ...], stride: tuple[int, ...]) -> tuple[int, ...]:
    """``F.pad`` amounts (last dim first) of TensorFlow "SAME" padding for a ``(T, H, W)`` input."""
    pads: list[int] = []
    for length, k, s in zip(reversed(size), reversed(kernel), reversed(stride)):
        total = max(k - s, 0) if length % s == 0 else max(k - length % s, 0)
        pads += [total // 2, total - total // 2]
    return tuple(pads)


class MaxPool3dSame(nn.Module):
    """3D max pool with "SAME" padding. Pads with zeros: every input follows a ReLU, so >= 0."""

    def __init__(self, kernel: tuple[int, int, int], stride: tuple[int, int, int]) -> None:
        super().__init__()
        self.kernel, self.stride = kernel, stride

    def forward(self, x: Tensor) -> Tensor:
        x = F.pad(x, same_padding(x.shape[2:], self.kernel, self.stride))
        return F.max_pool3d(x, self.kernel, self.stride)


class Unit3D(nn.Module):
    """Conv3d ("SAME" padding) -> BatchNorm3d -> ReLU; the logits unit has bias and neither of the rest."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel: tuple[int, int, int] = (1, 1, 1),
        stride: tuple[int, int, int] = (1, 1, 1),
        batch_norm: bool = True,
        activation: bool = True,
        bias: bool = False,
        batch_norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.kernel, self.stride, self.activation = kernel, stride, activation
        self.conv3d = nn.Conv3d(in_channels, out_channels, kernel, stride, padding=0, bias=bias)
        self.bn = nn.BatchNorm3d(out_channels, eps=batch_norm_eps, momentum=0.001) if batch_norm else None

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv3d(F.pad(x, same_padding(x.shape[2:], self.kernel, self.stride)))
        if self.bn is not None:
            x = self.bn(x)
        return F.relu(x) if self.activation else x


class InceptionBlock3D(nn.Module):
    """Four branches: 1x1; 1x1 -> 3x3; 1x1 -> 3x3; 3x3 max pool -> 1x1. Concatenated on channels."""

    def __init__(self, in_channels: int, widths: tuple[int, int, int, int, int, int], batch_norm_eps: float) -> None:
        super().__init__()
        eps = batch_norm_eps
        self.b0 = Unit3D(in_channels, widths[0], batch_norm_eps=eps)
        self.b1a = Unit3D(in_channels, widths[1], batch_norm_eps=eps)
        self.b1b = Unit3D(widths[1], widths[2], (3, 3, 3), batch_norm_eps=eps)
        self.b2a = Unit3D(in_channels, widths[3], batch_norm_eps=eps)
        self.b2b = Unit3D(widths[3], widths[4], (3, 3, 3), batch_norm_eps=eps)
        self.b3a = MaxPool3dSame((3, 3, 3), (1, 1, 1))
        self.b3b = Unit3D(in_channels, widths[5], batch_norm_eps=eps)
        self.out_channels = widths[0] + widths[2] + widths[4] + widths[5]

    def forward(self, x: Tensor) -> Tensor:
        return torch.cat([self.b0(x), self.b1b(self.b1a(x)), self.b2b(self.b2a(x)), self.b3b(self.b3a(x))], dim=1)


# ---------------------------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------------------------

# (name, input channels, branch widths) of the inception blocks, in order.
_BLOCKS = {
    "Mixed_3b": (192, (64, 96, 128, 16, 32, 32)),
    "Mixed_3c": (256, (128, 128, 192, 32, 96, 64)),
    "Mixed_4b": (480, (192, 96, 208, 16, 48, 64)),
    "Mixed_4c": (512, (160, 112, 224, 24, 64, 64)),
    "Mixed_4d": (512, (128, 128, 256, 24, 64, 64)),
    "Mixed_4e": (512, (112, 144, 288, 32, 64, 64)),
    "Mixed_4f": (528, (256, 160, 320, 32, 128, 128)),
    "Mixed_5b": (832, (256, 160, 320, 32, 128, 128)),
    "Mixed_5c": (832, (384, 192, 384, 48, 128, 128)),
}


class InceptionI3d(nn.Module):
    """Inception-I3D returning time-averaged logits ``(B, num_classes)``; see the module docstring.

    Args:
        num_classes: logits; 400 for the Kinetics-400 checkpoint.
        batch_norm_eps: 1e-5 as in the port that ``i3d_pretrained_400.pt`` was saved from
            (the TensorFlow original uses 1e-3).
    """

    num_features: int

    def __init__(self, num_classes: int = 400, in_channels: int = 3, batch_norm_eps: float = 1e-5) -> None:
        super().__init__()
        eps = batch_norm_eps
        self.num_features = num_classes
        self.Conv3d_1a_7x7 = Unit3D(in_channels, 64, (7, 7, 7), (2, 2, 2), batch_norm_eps=eps)
        self.MaxPool3d_2a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.Conv3d_2b_1x1 = Unit3D(64, 64, batch_norm_eps=eps)
        self.Conv3d_2c_3x3 = Unit3D(64, 192, (3, 3, 3), batch_norm_eps=eps)
        self.MaxPool3d_3a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.Mixed_3b = InceptionBlock3D(*_BLOCKS["Mixed_3b"], eps)
        self.Mixed_3c = InceptionBlock3D(*_BLOCKS["Mixed_3c"], eps)
        self.MaxPool3d_4a_3x3 = MaxPool3dSame((3, 3, 3), (2, 2, 2))
        self.Mixed_4b = InceptionBlock3D(*_BLOCKS["Mixed_4b"], eps)
        self.Mixed_4c = InceptionBlock3D(*_BLOCKS["Mixed_4c"], eps)
        self.Mixed_4d = InceptionBlock3D(*_BLOCKS["Mixed_4d"], eps)
        self.Mixed_4e = InceptionBlock3D(*_BLOCKS["Mixed_4e"], eps)
        self.Mixed_4f = InceptionBlock3D(*_BLOCKS["Mixed_4f"], eps)
        self.MaxPool3d_5a_2x2 = MaxPool3dSame((2, 2, 2), (2, 2, 2))
        self.Mixed_5b = InceptionBlock3D(*_BLOCKS["Mixed_5b"], eps)
        self.Mixed_5c = InceptionBlock3D(*_BLOCKS["Mixed_5c"], eps)
        self.logits = Unit3D(1024, num_classes, batch_norm=False, activation=False, bias=True)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """He-normal convolutions, unit batch norms: random-weight features keep an O(1) scale (tests)."""
        for module in self.modules():
            if isinstance(module, nn.Conv3d):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.logits.conv3d.weight, std=1.0 / math.sqrt(1024))

    def forward(self, x: Tensor) -> Tensor:
        x = self.Conv3d_1a_7x7(x)  # (B, 64, T/2, 112, 112)
        x = self.MaxPool3d_2a_3x3(x)  # (B, 64, T/2, 56, 56)
        x = self.Conv3d_2c_3x3(self.Conv3d_2b_1x1(x))  # (B, 192, T/2, 56, 56)
        x = self.MaxPool3d_3a_3x3(x)  # (B, 192, T/2, 28, 28)
        x = self.Mixed_3c(self.Mixed_3b(x))  # (B, 480, T/2, 28, 28)
        x = self.MaxPool3d_4a_3x3(x)  # (B, 480, T/4, 14, 14)
        for block in (self.Mixed_4b, self.Mixed_4c, self.Mixed_4d, self.Mixed_4e, self.Mixed_4f):
            x = block(x)  # (B, 832, T/4, 14, 14) after Mixed_4f
        x = self.MaxPool3d_5a_2x2(x)  # (B, 832, T/8, 7, 7)
        x = self.Mixed_5c(self.Mixed_5b(x))  # (B, 1024, T/8, 7, 7)
        pool = tuple(min(k, n) for k, n in zip((2, 7, 7), x.shape[2:]))
        x = F.avg_pool3d(x, pool, stride=1)  # (B, 1024, T/8 - 1, H', W'), H' = W' = 1 at 224
        x = self.logits(x)  # (B, num_classes, T', H', W')
        return x.mean(dim=(2, 3, 4))  # (B, num_classes)
