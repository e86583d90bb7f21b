"""Building blocks shared by the full-frame baselines, and their common base class.

Every learned baseline maps frames ``(B, T, C, H, W)`` in [0, 1] (already area-averaged to its
``input_size``) to the hidden person's floor position ``(B, T, 2)`` in normalised room units
(``(X - room_centre) / room_size``, as the paper normalises positions by the room's size).
Input standardisation (per-channel mean and std of the training frames, and the std of
difference frames for PAC-Net) lives in buffers, so a checkpoint is self-contained.
"""

from __future__ import annotations

import torch
from torch import nn

from perception.baselines.options import BaselineNetOptions


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 convolution, batch norm, ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class ResidualBlock(nn.Module):
    """A ResNet basic block (two 3x3 convolutions and a shortcut)."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True), nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout))
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``N cin H W -> N cout H/stride W/stride``."""
        return torch.relu(self.body(x) + self.skip(x))


class FrameBaseline(nn.Module):
    """Base of the learned baselines: input standardisation and the (B, T) bookkeeping."""

    #: Whether the model carries state over time (it then needs whole sequences).
    recurrent: bool = False

    def __init__(self, opts: BaselineNetOptions):
        super().__init__()
        self.opts = opts
        c = opts.channels
        self.register_buffer("in_mean", torch.zeros(c))
        self.register_buffer("in_std", torch.ones(c))
        self.register_buffer("diff_std", torch.ones(c))

    def standardise(self, x: torch.Tensor) -> torch.Tensor:
        """Raw frames ``... C H W`` -> zero mean, unit variance per channel."""
        return (x - self.in_mean[:, None, None]) / self.in_std[:, None, None]

    def per_frame(self, frames: torch.Tensor) -> torch.Tensor:
        """Run ``self.frame_forward`` on every frame: ``B T C H W -> B T 2``."""
        b, t = frames.shape[:2]
        y = self.frame_forward(self.standardise(frames.flatten(0, 1)))
        return y.view(b, t, 2)

    def frame_forward(self, x: torch.Tensor) -> torch.Tensor:
        """Standardised frames ``N C H W`` -> positions ``N 2`` (per-frame models)."""
        raise NotImplementedError

    def output_layer(self) -> nn.Linear:
        """The last linear layer (its output is the normalised position)."""
        raise NotImplementedError

    def zero_output(self) -> None:
        """Make the network answer 0 -- the room centre -- whatever it reads (training starts
        from the reference it must beat; the earlier layers still learn, since the output
        layer's gradient is not zero)."""
        layer = self.output_layer()
        with torch.no_grad():
            layer.weight.zero_()
            if layer.bias is not None:
                layer.bias.zero_()

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``B T C H W`` in [0, 1] -> normalised floor positions ``B T 2``."""
        return self.per_frame(frames)
