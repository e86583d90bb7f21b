"""Tancik, Satat and Raskar 2018, "Flash photography for data-driven hidden scene recovery".

Their localisation mode is a CNN that regresses the hidden object's 2D position from the whole
camera frame, trained on rendered data. Re-implemented here as an all-convolutional regressor:
five 3x3 stride-2 convolution blocks (batch norm, ReLU) halving the resolution each time,
global average pooling and one linear layer to (x, y). The paper subtracts a reference image
taken with the hidden object absent; with a moving camera no such reference exists, so the
network reads the raw frame (standardised per channel), as in the PathFinder paper's
comparison. Widths are scaled for CPU training (``BaselineNetOptions.width``).
"""

from __future__ import annotations

import torch
from torch import nn

from perception.baselines.layers import FrameBaseline, conv_bn_relu
from perception.baselines.options import BaselineNetOptions


class Tancik2018Net(FrameBaseline):
    """Full-frame CNN regression of the floor position."""

    def __init__(self, opts: BaselineNetOptions):
        super().__init__(opts)
        w = opts.width
        chans = [opts.channels, w, 2 * w, 4 * w, 8 * w, 8 * w]
        self.features = nn.Sequential(*[conv_bn_relu(chans[i], chans[i + 1], 2)
                                        for i in range(5)])
        self.drop = nn.Dropout(opts.dropout)
        self.head = nn.Linear(chans[-1], 2)

    def output_layer(self) -> nn.Linear:
        """The regression head."""
        return self.head

    def frame_forward(self, x: torch.Tensor) -> torch.Tensor:
        """``N C H W`` -> ``N 2``."""
        return self.head(self.drop(self.features(x).mean((2, 3))))
