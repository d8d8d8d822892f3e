"""The official ZebraPose EfficientNet-B4 network (BOP'22, ``model/efficientnet.py:
efficientnet_upsampled`` + ``model/aspp.py: ASPP_Efficientnet_upsampled``) built from torchvision's
own EfficientNet modules, as the official code builds it (zebrapose-reference §5.5), so that its
``state_dict()`` is ``official_state_dict_effnet_b4.tsv`` plus the aliases listed beside it.
Import only after :func:`import_torchvision` succeeded.
"""

from __future__ import annotations

import copy
import sys
import types
from functools import partial


def import_torchvision():
    """torchvision, or None.  Its PyPI wheel is built against the CUDA torch: beside the CPU-only
    torch wheel its compiled operators do not register and ``torchvision._meta_registrations``
    raises on import.  The model code used here is pure Python, so that module is skipped."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    try:
        import torchvision
        return torchvision
    except ImportError:
        return None
    except RuntimeError:
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.modules["torchvision._meta_registrations"] = types.ModuleType(
            "torchvision._meta_registrations")
        import torchvision
        return torchvision


def official_b4_network(bits: int = 16):
    """``BinaryCodeNet`` with ``efficientnet_key = b4``: forward (B, 3, S, S) -> (mask
    (B, 1, S/2, S/2), codes (B, bits, S/2, S/2)) logits."""
    import torch
    from torch import nn
    from torchvision.models import efficientnet_b4
    from torchvision.models.efficientnet import MBConv, MBConvConfig
    from torchvision.ops.misc import Conv2dNormActivation

    from tests import torch_twin

    class EfficientnetUpsampled(nn.Module):
        def __init__(self):
            super().__init__()
            self.efficientnet = nn.Sequential(*list(efficientnet_b4().children())[0])
            children = list(self.efficientnet.children())
            self.eff_layer_2 = nn.Sequential(*children[:2])
            self.eff_layer_3 = nn.Sequential(*children[2:3])
            self.eff_layer_4 = nn.Sequential(*children[3:4])
            norm = partial(nn.BatchNorm2d, eps=0.001, momentum=0.01)
            conf = partial(MBConvConfig, width_mult=1.4, depth_mult=1.8)
            setting = [conf(6, 3, 1, 40, 80, 3), conf(6, 5, 1, 80, 112, 3),
                       conf(6, 5, 1, 112, 192, 4), conf(6, 3, 1, 192, 320, 1)]
            total = sum(c.num_layers for c in setting)
            layers, block_id = [], 0
            for cnf in setting:
                stage = []
                for _ in range(cnf.num_layers):
                    c = copy.copy(cnf)
                    if stage:
                        c.input_channels, c.stride = c.out_channels, 1
                    stage.append(MBConv(c, 0.2 * block_id / total, norm))
                    block_id += 1
                layers.append(nn.Sequential(*stage))
            last = setting[-1].out_channels
            layers.append(Conv2dNormActivation(last, last, kernel_size=1, norm_layer=norm,
                                               activation_layer=nn.SiLU))
            self.final_layer = nn.Sequential(*layers)

        def forward(self, x):
            l2 = self.eff_layer_2(x)
            l3 = self.eff_layer_3(l2)
            return self.final_layer(self.eff_layer_4(l3)), l3, l2

    class DeepLab(nn.Module):
        def __init__(self):
            super().__init__()
            self.efficientnet = EfficientnetUpsampled()
            self.aspp = torch_twin.ASPP(1 + bits, 64, cin=448, skip_64=32, skip_128=24)

        def forward(self, x):
            final, l3, l2 = self.efficientnet(x)
            return self.aspp(final, l2, l3)

    class BinaryCodeNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = DeepLab()

        def forward(self, x):
            y = self.net(x)
            return y[:, :1], y[:, 1:]

    torch.manual_seed(0)
    return BinaryCodeNet()
