"""PAC-Net: Wang, Wang, Zhao, Wang, Chen and Li 2023, "Propagate and calibrate: real-time passive
non-line-of-sight tracking" (CVPR 2023).

Two streams alternate over time: a *calibration* cell reads the raw frame I_t and a
*propagation* cell reads the difference frame I_{t+1} - I_t, each through its own CNN encoder
(ResNet-18 in the paper) into a GRU cell that updates one shared hidden state:

    h_x(t) = GRU_c(E_c(I_t), h_v(t-1));   x(t) = MLP(h_x(t))
    h_v(t) = GRU_p(E_p(I_{t+1} - I_t), h_x(t))

and a two-layer MLP decodes the position from h_x. The loss is the MSE of positions plus the
MSE of consecutive position differences (their ``v_loss``). Choices here: the encoders are small
ResNets (stem + four stride-2 basic blocks, global pooling, a linear layer to the hidden width)
instead of an ImageNet-pretrained ResNet-18 (no pretrained weights may be downloaded, and a
CPU must train it); the paper's separate warm-up networks over the first 32 frames are dropped
(the state starts at zero); the decoder's output is linear in normalised room units instead of
a sigmoid over the unit square (the rooms differ in size). Velocity is the finite difference of
the decoded trajectory.
"""

from __future__ import annotations

import torch
from torch import nn

from perception.baselines.layers import FrameBaseline, ResidualBlock, conv_bn_relu
from perception.baselines.options import BaselineNetOptions


class FrameEncoder(nn.Module):
    """A small ResNet: ``N C H W -> N hidden``."""

    def __init__(self, channels: int, width: int, hidden: int):
        super().__init__()
        w = width
        self.body = nn.Sequential(
            conv_bn_relu(channels, w), ResidualBlock(w, w, 2), ResidualBlock(w, 2 * w, 2),
            ResidualBlock(2 * w, 4 * w, 2), ResidualBlock(4 * w, 4 * w, 2))
        self.fc = nn.Linear(4 * w, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Global-pooled features projected to the recurrent width."""
        return self.fc(self.body(x).mean((2, 3)))


class PacNet2023(FrameBaseline):
    """Alternating calibration (raw frames) and propagation (difference frames) GRU cells."""

    recurrent = True

    def __init__(self, opts: BaselineNetOptions):
        super().__init__(opts)
        h = opts.hidden
        self.calibrate_encoder = FrameEncoder(opts.channels, opts.width, h)
        self.propagate_encoder = FrameEncoder(opts.channels, opts.width, h)
        self.calibrate_cell = nn.GRUCell(h, h)
        self.propagate_cell = nn.GRUCell(h, h)
        self.decoder = nn.Sequential(nn.Linear(h, h // 2), nn.ReLU(inplace=True),
                                     nn.Linear(h // 2, 2))

    def output_layer(self) -> nn.Linear:
        """The decoder's last layer."""
        return self.decoder[-1]

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``B T C H W`` in [0, 1] -> ``B T 2``; the state starts at zero at ``t = 0``."""
        b, t = frames.shape[:2]
        h = self.opts.hidden
        fx = self.calibrate_encoder(self.standardise(frames.flatten(0, 1))).view(b, t, h)
        fv = None
        if t > 1:
            diff = (frames[:, 1:] - frames[:, :-1]) / self.diff_std[:, None, None]
            fv = self.propagate_encoder(diff.flatten(0, 1)).view(b, t - 1, h)
        state = frames.new_zeros(b, h)
        hidden = []
        for k in range(t):  # sequential by nature: each cell reads the other's state
            hx = self.calibrate_cell(fx[:, k], state)
            hidden.append(hx)
            if fv is not None and k < t - 1:
                state = self.propagate_cell(fv[:, k], hx)
        return self.decoder(torch.stack(hidden, 1))
