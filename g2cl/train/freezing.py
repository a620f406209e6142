"""Fine-tuning with the first stages of the network kept as they start: their features are
the most generic (edges, textures), and no gradient flows through them, which saves most of
the backward pass over the largest feature maps."""

from __future__ import annotations

from torch import nn

# (stem modules, the sequence of stages) of the backbone families this project builds: timm's
# EfficientNet family (MobileNetV2, EfficientNet) and its ConvNeXt.
LAYOUTS = ((("conv_stem", "bn1"), "blocks"), (("stem",), "stages"))


def freeze_stages(backbone: nn.Module, stages: int) -> int:
    """Stop training ``backbone``'s stem and its first ``stages`` stages (0: nothing); their
    batch norms still follow the batches' statistics. Returns how many parameters were frozen;
    ValueError when the backbone has no stem-and-stages layout or fewer stages."""
    if stages <= 0:
        return 0
    for stem, sequence in LAYOUTS:
        if all(hasattr(backbone, name) for name in (*stem, sequence)):
            blocks = getattr(backbone, sequence)
            if stages > len(blocks):
                raise ValueError(f"the backbone has {len(blocks)} stages")
            modules = [getattr(backbone, name) for name in stem] + list(blocks[:stages])
            frozen = 0
            for module in modules:
                for parameter in module.parameters():
                    parameter.requires_grad_(False)
                    frozen += parameter.numel()
            return frozen
    raise ValueError(f"needs a backbone with a stem and stages; {type(backbone).__name__} has "
                     "neither layout")
