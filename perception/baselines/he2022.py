"""He, Wu, Wei and Zhang 2022, "Non-line-of-sight imaging and tracking of moving objects based on
deep learning" (Optics Express 30, 16758).

Their positioning network is a CNN followed by fully connected layers that maps a raw RGB frame
of the relay surface to the hidden target's coordinates. Re-implemented as four blocks of 3x3
convolution, batch norm, ReLU and 2x2 max pooling (input/16 resolution left), flattened --
keeping where in the frame a feature is, which the fully connected layers then read -- and
three fully connected layers (2*hidden, hidden, 2) with dropout. Sizes scaled for CPU training.
"""

from __future__ import annotations

import torch
from torch import nn

from perception.baselines.layers import FrameBaseline, conv_bn_relu
from perception.baselines.options import BaselineNetOptions


class He2022Net(FrameBaseline):
    """CNN + fully connected regression of the floor position from one raw frame."""

    def __init__(self, opts: BaselineNetOptions):
        super().__init__(opts)
        w, h = opts.width, opts.hidden
        chans = [opts.channels, w, 2 * w, 4 * w, 4 * w]
        blocks: list[nn.Module] = []
        for i in range(4):
            blocks += [conv_bn_relu(chans[i], chans[i + 1]), nn.MaxPool2d(2)]
        self.features = nn.Sequential(*blocks)
        rows, cols = opts.input_size
        flat = chans[-1] * (rows // 16) * (cols // 16)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(flat, 2 * h), nn.ReLU(inplace=True), nn.Dropout(opts.dropout),
            nn.Linear(2 * h, h), nn.ReLU(inplace=True), nn.Linear(h, 2))

    def output_layer(self) -> nn.Linear:
        """The last fully connected layer."""
        return self.fc[-1]

    def frame_forward(self, x: torch.Tensor) -> torch.Tensor:
        """``N C H W`` -> ``N 2``."""
        return self.fc(self.features(x))
