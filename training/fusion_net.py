"""The fusion network (paper sec. III-C): SfMLearner's single-view depth net shape, an
encoder-decoder with skip connections and multi-scale prediction, made small enough for
the latency budget (it runs at half the image resolution on 2 CPU threads).

Inputs and outputs are those of the contract in `src/fusion/onnx.rs`:

- `rgb` 1 x 3 x H x W (R/255, G/255, B/255), `proposals` 1 x 8 x H x W (per slot k:
  channel 2k = ln(d_k) - ln(s), 2k+1 = c_k; 0 where the slot has no depth), `log_s` 1 x 1
  (ln s itself; 0 without any proposal);
- `log_depth` 1 x 1 x H x W (ln D - ln s) and `log_scale` 1 x 1 x H x W (ln b of a Laplace
  distribution of ln D). H and W must be multiples of 16 (4 downsamplings; the sidecar's
  `pad_multiple`).

The depth head predicts a residual on top of a prior, the confidence^2-weighted mean of
the slots' log-depths (clamped to +-3, i.e. a factor 20 from s) shrunk towards 0 (= s)
where the confidence is low (0 where no slot has depth), so that where the proposals are good the network
only has to keep them; where they are missing or bad it inpaints from the image and the
context. A global head adds one correction g per image to every log-depth: a small MLP
of the global average of the bottleneck features and ln s. The proposal channels are
relative to s, so they cannot tell the network whether the proposals' absolute scale is
right (translation noise on short baselines scales a whole proposal); with ln s and the
image's appearance it can learn a scene's metric scale and pull the proposals' scale
towards it (and give RGB-only input, where ln s = 0, a metric scale). The same head gives
ln b_g, the image's global (scale) uncertainty: the Laplace scale is b = b_local + b_g, so
the confidence also falls on images whose scale the network is unsure of. Training
(`forward(..., all_scales=True)`) also returns the coarser predictions (1/2, 1/4, 1/8),
each upsampled to the input size, for the multi-scale loss.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

# Channel widths per level (input resolution, 1/2, 1/4, 1/8, 1/16): narrow where the
# pixels are many, wide where they are few (FLOPs per pixel stay low; the parameters sit
# in the deep levels).
DEFAULT_WIDTHS = (8, 16, 32, 64, 192)
LOG_SCALE_RANGE = (-7.0, 3.0)
SLOTS = 4
GLOBAL_HIDDEN = 64
LOG_DEPTH_CLAMP = 3.0
PRIOR_SHRINK = 0.01


ACTIVATION = nn.ReLU


def conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), ACTIVATION(inplace=True))


class FusionNet(nn.Module):
    def __init__(self, widths=DEFAULT_WIDTHS, slots=SLOTS):
        super().__init__()
        self.slots = slots
        c = list(widths)
        cin = 3 + 2 * slots
        # Encoder: level 0 at the input resolution, then 4 stride-2 levels.
        self.enc = nn.ModuleList([nn.Sequential(conv(cin, c[0]), conv(c[0], c[0]))])
        for i in range(1, len(c)):
            self.enc.append(nn.Sequential(conv(c[i - 1], c[i], stride=2), conv(c[i], c[i])))
        # Decoder: upsample (nearest) + conv, concatenate the skip, conv.
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        for i in range(len(c) - 2, -1, -1):
            self.up.append(conv(c[i + 1], c[i]))
            self.fuse.append(conv(2 * c[i], c[i]))
        # Heads: depth residual at levels 3, 2, 1 (training only) and 0; log-scale at 0.
        self.depth_heads = nn.ModuleList([nn.Conv2d(c[i], 1, 3, padding=1) for i in range(len(c) - 2, -1, -1)])
        self.scale_head = nn.Sequential(conv(c[0] + 1, 8), nn.Conv2d(8, 1, 3, padding=1))
        # Global log-scale correction g from the pooled bottleneck and ln s.
        # Two outputs: g, and ln b_g of the image's global (scale) uncertainty.
        self.global_head = nn.Sequential(nn.Linear(c[-1] + 1, GLOBAL_HIDDEN), ACTIVATION(inplace=True), nn.Linear(GLOBAL_HIDDEN, 2))
        nn.init.zeros_(self.global_head[2].weight)
        nn.init.zeros_(self.global_head[2].bias)
        with torch.no_grad():
            self.global_head[2].bias[1] = -4.0
        for head in self.depth_heads:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        nn.init.constant_(self.scale_head[1].bias, -2.0)
        # Input normalisation (ImageNet-like statistics for the image).
        self.register_buffer("rgb_mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor([0.225, 0.225, 0.225]).view(1, 3, 1, 1))

    def clamp_proposals(self, proposals):
        """The slots with ln d - ln s clamped to +-LOG_DEPTH_CLAMP: low-confidence flow
        pixels can be off by factors of 10^6 (ln 14), which would otherwise reach the
        encoder and the prior unbounded."""
        ld = proposals[:, 0::2].clamp(-LOG_DEPTH_CLAMP, LOG_DEPTH_CLAMP)
        cf = proposals[:, 1::2]
        return torch.stack([ld, cf], dim=2).flatten(1, 2)

    def prior(self, proposals):
        """Mean of the slots' (clamped) log-depths weighted by confidence^2 and shrunk to 0
        (the scale s, the median of the confident depth) where the confidence is low:
        sum(c^2 ld) / (sum(c^2) + PRIOR_SHRINK). A pixel of confidence 0.1 gets half its
        proposal, one of 0.5 96%; 0 without any proposal."""
        ld = proposals[:, 0::2]
        w = proposals[:, 1::2] ** 2
        return (w * ld).sum(dim=1, keepdim=True) / (w.sum(dim=1, keepdim=True) + PRIOR_SHRINK)

    def forward(self, rgb, proposals, log_s, all_scales=False):
        proposals = self.clamp_proposals(proposals)
        x = torch.cat([(rgb - self.rgb_mean) / self.rgb_std, proposals], dim=1)
        skips = []
        for layer in self.enc:
            x = layer(x)
            skips.append(x)
        x = skips.pop()
        pooled = x.mean(dim=(2, 3))
        head = self.global_head(torch.cat([pooled, log_s.reshape(-1, 1)], dim=1))
        g = head[:, 0:1].view(-1, 1, 1, 1)
        global_log_b = head[:, 1:2].view(-1, 1, 1, 1).clamp(*LOG_SCALE_RANGE)
        residuals = []
        for up, fuse, head in zip(self.up, self.fuse, self.depth_heads):
            x = up(F.interpolate(x, scale_factor=2.0, mode="nearest"))
            x = fuse(torch.cat([x, skips.pop()], dim=1))
            residuals.append(head(x))
        prior = self.prior(proposals) + g
        log_depth = prior + residuals[-1]
        local_log_b = self.scale_head(torch.cat([x, residuals[-1]], dim=1)).clamp(*LOG_SCALE_RANGE)
        # b = b_local + b_global: the pixel's own uncertainty plus the image's scale uncertainty.
        log_scale = torch.log(torch.exp(local_log_b) + torch.exp(global_log_b)).clamp(*LOG_SCALE_RANGE)
        if not all_scales:
            return log_depth, log_scale
        size = rgb.shape[-2:]
        coarse = [prior + F.interpolate(r, size=size, mode="bilinear", align_corners=False) for r in residuals[:-1]]
        return log_depth, log_scale, coarse


class ExportWrapper(nn.Module):
    """What goes into the ONNX file: the three contract inputs (rgb, proposals, log_s), the
    two contract outputs."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, rgb, proposals, log_s):
        return self.net(rgb, proposals, log_s)


def parameter_count(net):
    return sum(p.numel() for p in net.parameters())
