"""The Siamese encoder of G2CL (paper 3.2): F(.|Theta) and F'(.|Theta) are one network.

Both branches share every parameter, so the encoder is a single module that embeds the satellite
and the UAV images alike. It pools the backbone's feature map globally, optionally
projects to D dimensions and L2-normalises, so that a dot product of two embeddings is their
cosine similarity, the score the losses and the retrieval rank by.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbones import DEFAULT_BACKBONE, backbone_spec, create_backbone

# What the encoder does to each image before its backbone (TrainConfig.photometric):
# "none": nothing; "channel": each image's every channel brought to mean 0 and variance 1 over its
# own pixels. The latter makes the embedding blind to any per-channel gain and offset (a colour
# cast, white balance, exposure, contrast, additive haze): a map product's look that training never
# saw then cannot move the embedding through those, only through what is left (blur, mixing of
# channels, noise, compression).
PHOTOMETRIC = ("none", "channel")
# Added to each channel's variance (in units of the backbone's normalised input, where a
# channel's spread over ImageNet is 1): a flat image (an empty tile) stays finite.
_VARIANCE_FLOOR = 1e-4


def _check_photometric(photometric: str) -> None:
    if photometric not in PHOTOMETRIC:
        raise ValueError(f"unknown photometric {photometric!r}; choose one of {', '.join(PHOTOMETRIC)}")


def standardise(images: Tensor, photometric: str) -> Tensor:
    """``images`` (B, C, H, W) as the encoder's backbone sees them under ``photometric``."""
    _check_photometric(photometric)
    if photometric == "none":
        return images
    x = images.float()
    mean = x.mean(dim=(2, 3), keepdim=True)
    variance = (x - mean).square().mean(dim=(2, 3), keepdim=True)
    return (x - mean) * torch.rsqrt(variance + _VARIANCE_FLOOR)


class Encoder(nn.Module):
    """images (B, 3, H, W), normalised with `mean` and `std` -> unit-norm embeddings (B, embed_dim).

    With ``photometric="channel"`` each image is first standardised per channel
    (:func:`standardise`), so the mean/std normalisation before it no longer matters."""

    def __init__(self, backbone_name: str, backbone: nn.Module, embed_dim: int | None,
                 photometric: str = "none"):
        super().__init__()
        _check_photometric(photometric)
        self.photometric = photometric
        spec = backbone_spec(backbone_name)
        self.backbone_name = backbone_name
        self.backbone = backbone
        self.projection = None if embed_dim is None else nn.Linear(backbone.num_features, embed_dim)
        self.embed_dim = backbone.num_features if embed_dim is None else embed_dim
        self.mean = spec.mean
        self.std = spec.std
        self.input_size = spec.input_size

    def forward(self, images: Tensor) -> Tensor:
        features = self.backbone(standardise(images, self.photometric))
        if self.projection is not None:
            features = self.projection(features)
        # Normalised in fp32: bf16 keeps only ~3 significant digits, and the contrastive loss
        # divides these similarities by a small temperature, which magnifies the rounding.
        return F.normalize(features.float(), dim=1)

    def forward_pair(self, satellite: Tensor, uav: Tensor) -> tuple[Tensor, Tensor]:
        """(f^S, f^U) of a batch of pairs, both views in one forward pass.

        One pass is faster than two, and it gives a batch-norm backbone the same mix of satellite
        and UAV statistics in training that its running statistics hold at evaluation; two passes
        would train on per-view statistics that evaluation never sees.
        """
        if satellite.shape[1:] != uav.shape[1:]:
            raise ValueError(
                f"satellite images {tuple(satellite.shape[1:])} and UAV images {tuple(uav.shape[1:])} "
                "must have the same size to share one forward pass"
            )
        embeddings = self(torch.cat([satellite, uav]))
        return embeddings[: len(satellite)], embeddings[len(satellite) :]


def build_encoder(
    backbone: str = DEFAULT_BACKBONE,
    weights: str | Path = "imagenet",
    embed_dim: int | None = None,
    photometric: str = "none",
) -> Encoder:
    """The encoder for `backbone` with its ImageNet weights, the weights of a local file, or none.

    weights: "imagenet" (the backbone's installed or cached ImageNet file), a path to a state-dict
    file (timm, torchvision or Facebook layout, detected), or "random". None is refused rather than
    read as random, so that untrained weights are always asked for by name.
    embed_dim: size of a linear projection after pooling; None keeps the backbone's feature size.
    photometric: what is done to each image before the backbone (:data:`PHOTOMETRIC`).
    """
    if weights is None:
        raise ValueError('weights is None: pass "imagenet", a weights file, or "random" explicitly')
    if embed_dim is not None and embed_dim < 1:
        raise ValueError(f"embed_dim must be a positive integer or None, got {embed_dim}")
    return Encoder(backbone, create_backbone(backbone, weights), embed_dim, photometric)

