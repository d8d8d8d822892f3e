"""A PyTorch twin of the official ``BinaryCodeNet_Deeplab`` (ResNet-34 OS8 + ASPP + decoder),
written from zebrapose-reference §5 so that its ``state_dict()`` keys and shapes are exactly
those of ``../shared/reference/official_state_dict.tsv`` (tests assert it).  Import only after
``pytest.importorskip("torch")``.

Structure (``model/resnet.py``, ``model/aspp.py``, ``model/BinaryCodeNet.py`` of the official
code): ``net.resnet.resnet`` is ``Sequential(*torchvision_resnet34.children()[:-4])`` and
``resnet_layer_1/2/3`` re-wrap the same modules (hence the aliased keys); ``layer4``/``layer5`` are
new dilated stages; the ASPP module also holds the decoder and the head.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class BasicBlock(nn.Module):
    """torchvision / official BasicBlock (padding = dilation; 1x1 projection when the shape
    changes)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                            nn.BatchNorm2d(cout))
        else:
            self.downsample = None

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


def make_layer(cin: int, cout: int, blocks: int, stride: int = 1, dilation: int = 1):
    layers = [BasicBlock(cin, cout, stride, dilation)]
    layers += [BasicBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class TorchvisionResNet34(nn.Module):
    """The torchvision ``resnet34`` module tree (same state-dict names), up to ``fc``."""

    def __init__(self, width: int = 64):
        super().__init__()
        w = width
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = make_layer(w, w, 3)
        self.layer2 = make_layer(w, 2 * w, 4, stride=2)
        self.layer3 = make_layer(2 * w, 4 * w, 6, stride=2)
        self.layer4 = make_layer(4 * w, 8 * w, 3, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(8 * w, 1000)

    def features(self, x):
        """(x_128 after the stem, x_64 after layer1, x_32 after layer2)."""
        x_128 = self.relu(self.bn1(self.conv1(x)))
        x_64 = self.layer1(self.maxpool(x_128))
        return x_128, x_64, self.layer2(x_64)


class ResNet34OS8(nn.Module):
    def __init__(self, width: int = 64, blocks=(3, 4, 6, 3)):
        super().__init__()
        w = width
        resnet = TorchvisionResNet34(w)
        resnet.layer1 = make_layer(w, w, blocks[0])
        resnet.layer2 = make_layer(w, 2 * w, blocks[1], stride=2)
        children = list(resnet.children())  # conv1, bn1, relu, maxpool, layer1..4, avgpool, fc
        self.resnet = nn.Sequential(*children[:-4])
        self.resnet_layer_1 = nn.Sequential(*children[:-7])  # conv1, bn1, relu
        self.resnet_layer_2 = nn.Sequential(*children[-7:-5])  # maxpool, layer1
        self.resnet_layer_3 = nn.Sequential(*children[-5:-4])  # layer2
        self.layer4 = make_layer(2 * w, 4 * w, blocks[2], stride=1, dilation=2)
        self.layer5 = make_layer(4 * w, 8 * w, blocks[3], stride=1, dilation=4)

    def forward(self, x):
        x_128 = self.resnet_layer_1(x)
        x_64 = self.resnet_layer_2(x_128)
        x = self.resnet_layer_3(x_64)
        return self.layer5(self.layer4(x)), x_128, x_64


def _upsample(cin: int, cout: int):
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False),
        nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ASPP(nn.Module):
    """``ASPP`` (ResNet: input 8 x width, skips of width channels) or, with ``cin`` and the skip
    widths given, ``ASPP_Efficientnet_upsampled`` (input 448, skips 32 at 64^2 and 24 at 128^2)."""

    def __init__(self, num_classes: int, width: int = 64, cin: int | None = None,
                 skip_64: int | None = None, skip_128: int | None = None):
        super().__init__()
        cin, f = cin or 8 * width, 4 * width
        skip_64, skip_128 = skip_64 or width, skip_128 or width
        self.conv_1x1_1 = nn.Conv2d(cin, f, 1)
        self.bn_conv_1x1_1 = nn.BatchNorm2d(f)
        self.conv_3x3_1 = nn.Conv2d(cin, f, 3, 1, padding=6, dilation=6)
        self.bn_conv_3x3_1 = nn.BatchNorm2d(f)
        self.conv_3x3_2 = nn.Conv2d(cin, f, 3, 1, padding=12, dilation=12)
        self.bn_conv_3x3_2 = nn.BatchNorm2d(f)
        self.conv_3x3_3 = nn.Conv2d(cin, f, 3, 1, padding=18, dilation=18)
        self.bn_conv_3x3_3 = nn.BatchNorm2d(f)
        self.avg_pool = nn.AdaptiveAvgPool2d(1)
        self.conv_1x1_2 = nn.Conv2d(cin, f, 1)
        self.bn_conv_1x1_2 = nn.BatchNorm2d(f)
        self.conv_1x1_3 = nn.Conv2d(5 * f, f, 1)
        self.bn_conv_1x1_3 = nn.BatchNorm2d(f)
        self.upsample_1 = _upsample(f, f)
        self.upsample_2 = _upsample(f + skip_64, f)
        self.conv_1x1_4 = nn.Conv2d(f + skip_128, num_classes, 1)

    def forward(self, x, x_128, x_64):
        h, w = x.shape[2:]
        branches = [F.relu(self.bn_conv_1x1_1(self.conv_1x1_1(x))),
                    F.relu(self.bn_conv_3x3_1(self.conv_3x3_1(x))),
                    F.relu(self.bn_conv_3x3_2(self.conv_3x3_2(x))),
                    F.relu(self.bn_conv_3x3_3(self.conv_3x3_3(x)))]
        img = F.relu(self.bn_conv_1x1_2(self.conv_1x1_2(self.avg_pool(x))))
        branches.append(F.interpolate(img, size=(h, w), mode="bilinear", align_corners=False))
        out = F.relu(self.bn_conv_1x1_3(self.conv_1x1_3(torch.cat(branches, 1))))
        out = torch.cat([self.upsample_1(out), x_64], 1)
        out = torch.cat([self.upsample_2(out), x_128], 1)
        return self.conv_1x1_4(out)


class DeepLabV3(nn.Module):
    def __init__(self, num_classes: int, width: int, blocks):
        super().__init__()
        self.resnet = ResNet34OS8(width, blocks)
        self.aspp = ASPP(num_classes, width)

    def forward(self, x):
        feat, x_128, x_64 = self.resnet(x)
        return self.aspp(feat, x_128, x_64)


class BinaryCodeNet(nn.Module):
    """``BinaryCodeNet_Deeplab``: forward (B, 3, S, S) -> (mask (B, 1, S/2, S/2), codes
    (B, bits, S/2, S/2)) logits."""

    def __init__(self, bits: int = 16, width: int = 64, blocks=(3, 4, 6, 3)):
        super().__init__()
        self.net = DeepLabV3(1 + bits, width, blocks)

    def forward(self, x):
        y = self.net(x)
        return y[:, :1], y[:, 1:]


@torch.no_grad()
def randomize(module: nn.Module, seed: int = 0) -> nn.Module:
    """Random weights and BatchNorm statistics, scaled so that activations stay O(1) through
    the 30-odd layers (what a trained network looks like to the comparison), in eval mode."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            fan_in = m.weight[0].numel() if isinstance(m, nn.Conv2d) else (
                m.weight.shape[0] * m.weight[0, 0].numel())
            m.weight.copy_(torch.randn(m.weight.shape, generator=g) * (1.0 / fan_in) ** 0.5)
            if m.bias is not None:
                m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=g))
        elif isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.weight.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.copy_(0.2 * torch.randn(n, generator=g))
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.num_batches_tracked.fill_(int(torch.randint(1, 10_000, (1,), generator=g)))
        elif isinstance(m, nn.Linear):
            m.weight.copy_(0.01 * torch.randn(m.weight.shape, generator=g))
            m.bias.zero_()
    return module.eval()


def numpy_state_dict(module: nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


# --------------------------------------------------------------------------------------------
# The EfficientNet-Lite0 ZebraPose network (zebrajax net.encoder = "efficientnet_lite0"), for
# speed comparisons: the same layers, TF "SAME" padding by F.pad, ReLU6, no squeeze-excite.
# --------------------------------------------------------------------------------------------

LITE0_STAGES = ((1, 3, 1, 32, 16, 1), (6, 3, 2, 16, 24, 2), (6, 5, 2, 24, 40, 2),
                (6, 3, 2, 40, 80, 3), (6, 5, 1, 80, 112, 3), (6, 5, 2, 112, 192, 4),
                (6, 3, 1, 192, 320, 1))  # expand, kernel, stride, in, out, layers


class SameConv(nn.Conv2d):
    """Conv2d with TF "SAME" padding (the extra row / column below and right)."""

    def forward(self, x):
        h, w = x.shape[2:]
        pads = []
        for n, k, s, d in ((w, self.kernel_size[1], self.stride[1], self.dilation[1]),
                           (h, self.kernel_size[0], self.stride[0], self.dilation[0])):
            out = -(-n // s)
            total = max((out - 1) * s + (k - 1) * d + 1 - n, 0)
            pads += [total // 2, total - total // 2]
        return F.conv2d(F.pad(x, pads), self.weight, self.bias, self.stride, 0, self.dilation,
                        self.groups)


class LiteBlock(nn.Module):
    def __init__(self, cin, cout, expand, k, stride, dilation, eps=1e-3, momentum=0.01):
        super().__init__()
        mid = cin * expand
        bn = lambda c: nn.BatchNorm2d(c, eps=eps, momentum=momentum)  # noqa: E731
        self.expand = None
        if expand != 1:
            self.expand = nn.Sequential(SameConv(cin, mid, 1, bias=False), bn(mid), nn.ReLU6())
        self.dw = nn.Sequential(SameConv(mid, mid, k, stride, dilation=dilation, groups=mid,
                                         bias=False), bn(mid), nn.ReLU6())
        self.project = nn.Sequential(SameConv(mid, cout, 1, bias=False), bn(cout))
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = x if self.expand is None else self.expand(x)
        y = self.project(self.dw(y))
        return y + x if self.residual else y  # (stochastic depth: a no-op for timing)


class LiteZebraNet(nn.Module):
    """Lite0 stem + stages 1-3 at their strides, stages 4-7 at stride 1 (dilated for
    tail="imagenet"), 1x1 conv-BN-ReLU6, the ZebraPose ASPP and decoder (``aspp`` = 4 x width)."""

    def __init__(self, bits: int, width: int, decoder_width: int, tail: str = "new",
                 tail_stages: int = 4):
        super().__init__()
        self.stem = nn.Sequential(SameConv(3, 32, 3, 2, bias=False),
                                  nn.BatchNorm2d(32, eps=1e-3, momentum=0.01), nn.ReLU6())
        stages, d = [], 1
        for si, (e, k, s, cin, cout, n) in enumerate(LITE0_STAGES[:3 + tail_stages]):
            if si >= 3:
                d = d * s if tail == "imagenet" else 1
                s = 1
            stages.append(nn.Sequential(*[LiteBlock(cin if b == 0 else cout, cout, e, k,
                                                    s if b == 0 else 1, d) for b in range(n)]))
        self.stages = nn.ModuleList(stages)
        top = LITE0_STAGES[2 + tail_stages][4]
        self.final = nn.Sequential(SameConv(top, top, 1, bias=False),
                                   nn.BatchNorm2d(top, eps=1e-3, momentum=0.01), nn.ReLU6())
        aspp = ASPP(1 + bits, width, cin=top, skip_64=24, skip_128=16)
        f = 4 * width
        aspp.upsample_1 = _upsample(f, decoder_width)
        aspp.upsample_2 = _upsample(decoder_width + 24, decoder_width)
        aspp.conv_1x1_4 = nn.Conv2d(decoder_width + 16, 1 + bits, 1)
        self.aspp = aspp

    def forward(self, x):
        x = self.stem(x)
        skips = []
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i < 2:
                skips.append(x)
        y = self.aspp(self.final(x), skips[0], skips[1])
        return y[:, :1], y[:, 1:]
