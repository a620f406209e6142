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
from .card import BATCH_NORM, PHOTOMETRIC, VIEWS

# Per-view batch norm (BATCH_NORM "per-view"): every weight still shared (the scale and shift of
# each batch norm too) but each view normalised by its own statistics, in training (its half of
# the batch) and after it (its own running statistics). A map product's overall look (its colour,
# contrast, haze and sharpness move every layer's channel statistics) is then taken out at every
# layer, as far as it is first-order. "shared": both views normalised together (one pass over the
# pair, one set of running statistics).
_STATISTICS = ("running_mean", "running_var", "num_batches_tracked")
# Photometric "channel": each image's every channel brought to mean 0 and variance 1 over its own
# pixels, which makes the embedding blind to any per-channel gain and offset (a colour cast, white
# balance, exposure, contrast, additive haze): a map product's look that training never saw then
# cannot move the embedding through those, only through what is left (blur, mixing of channels,
# noise, compression).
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


def _check_view(view: str | None) -> None:
    if view is not None and view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")


class _PerViewStatistics:
    """Mixed into a backbone's batch-norm class by :func:`keep_statistics_per_view`: its own
    buffers are the satellite view's statistics, ``*_uav`` the UAV view's. In training a batch is
    ``split`` rows of satellite images, then UAV images; after it, ``view`` says which."""

    view: str | None = None
    split: int | None = None

    def forward(self, x: Tensor) -> Tensor:
        if self.training:
            if self.split is None or not 0 < self.split < len(x):
                raise ValueError("a per-view batch norm trains on a batch of satellite images, "
                                 "then UAV images: pass split, the number of satellite rows")
            return torch.cat([super().forward(x[: self.split]), self._uav(x[self.split :])])
        if self.view is None:
            raise ValueError("this encoder keeps batch-norm statistics per view: embed with "
                             "view='satellite' or view='uav'")
        return super().forward(x) if self.view == "satellite" else self._uav(x)

    def _uav(self, x: Tensor) -> Tensor:
        # The UAV buffers in their place (updated in place in training), swapped in the buffer
        # table itself: no new buffer is registered, so no registration hook fires.
        buffers = self._buffers
        own = [buffers[name] for name in _STATISTICS]
        for name in _STATISTICS:
            buffers[name] = buffers[f"{name}_uav"]
        try:
            return super().forward(x)
        finally:
            for name, tensor in zip(_STATISTICS, own):
                buffers[name] = tensor


_PER_VIEW_CLASSES: dict[type, type] = {}


def keep_statistics_per_view(module: nn.Module) -> list[nn.Module]:
    """Give every batch norm of ``module`` a second set of statistics, for the UAV view, begun as
    a copy of its own (so ImageNet's at the start of training); returns those batch norms. Their
    weights and the names of their existing buffers are unchanged; the new ones end in ``_uav``.
    A batch norm keeps its class's forward (timm's fuse an activation into it)."""
    found = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not found:
        raise ValueError("per-view batch norm needs a backbone with batch norm; this one has none")
    for norm in found:
        if isinstance(norm, _PerViewStatistics):
            continue
        if not norm.track_running_stats:
            raise ValueError(f"{type(norm).__name__} keeps no running statistics to keep per view")
        base = type(norm)
        if base not in _PER_VIEW_CLASSES:
            _PER_VIEW_CLASSES[base] = type(f"PerView{base.__name__}", (_PerViewStatistics, base), {})
        norm.__class__ = _PER_VIEW_CLASSES[base]
        for name in _STATISTICS:
            norm.register_buffer(f"{name}_uav", getattr(norm, name).detach().clone())
    return found


class Encoder(nn.Module):
    """images (B, 3, H, W), normalised with `mean` and `std` -> unit-norm embeddings (B, embed_dim).

    With ``photometric="channel"`` each image is first standardised per channel
    (:func:`standardise`), so the mean/std normalisation before it no longer matters. With
    ``batch_norm="per-view"`` (:data:`BATCH_NORM`) every call says which view it embeds: ``view``
    after training, ``split`` (satellite rows first) in training."""

    def __init__(self, backbone_name: str, backbone: nn.Module, embed_dim: int | None,
                 photometric: str = "none", batch_norm: str = "shared"):
        super().__init__()
        _check_photometric(photometric)
        if batch_norm not in BATCH_NORM:
            raise ValueError(f"unknown batch_norm {batch_norm!r}; choose one of {', '.join(BATCH_NORM)}")
        self.photometric = photometric
        self.batch_norm = batch_norm
        # A plain list, not registered again: the batch norms are the backbone's own modules.
        self._per_view = keep_statistics_per_view(backbone) if batch_norm == "per-view" else []
        spec = backbone_spec(backbone_name)
        self.backbone_name = backbone_name
        self.backbone = backbone
        self.projection = None if embed_dim is None else nn.Linear(backbone.num_features, embed_dim)
        self.embed_dim = backbone.num_features if embed_dim is None else embed_dim
        self.mean = spec.mean
        self.std = spec.std
        self.input_size = spec.input_size

    def forward(self, images: Tensor, view: str | None = None, split: int | None = None) -> Tensor:
        """Embeddings of ``images``: all of one ``view``, or in training ``split`` satellite
        rows then UAV rows. Both matter only with per-view batch norm."""
        _check_view(view)
        for norm in self._per_view:
            norm.view, norm.split = view, split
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
        would train on per-view statistics that evaluation never sees. (With per-view batch norm
        the pass is split inside each batch norm, and evaluation keeps the views apart too.)
        """
        if satellite.shape[1:] != uav.shape[1:]:
            raise ValueError(
                f"satellite images {tuple(satellite.shape[1:])} and UAV images {tuple(uav.shape[1:])} "
                "must have the same size to share one forward pass"
            )
        embeddings = self(torch.cat([satellite, uav]), split=len(satellite))
        return embeddings[: len(satellite)], embeddings[len(satellite) :]


def build_encoder(
    backbone: str = DEFAULT_BACKBONE,
    weights: str | Path = "imagenet",
    embed_dim: int | None = None,
    photometric: str = "none",
    batch_norm: str = "shared",
) -> Encoder:
    """The encoder for `backbone` with its ImageNet weights, the weights of a local file, or none.

    weights: "imagenet" (the backbone's installed or cached ImageNet file), a path to a state-dict
    file (timm, torchvision or Facebook layout, detected), or "random". None is refused rather than
    read as random, so that untrained weights are always asked for by name.
    embed_dim: size of a linear projection after pooling; None keeps the backbone's feature size.
    photometric: what is done to each image before the backbone (:data:`PHOTOMETRIC`).
    batch_norm: the backbone's batch-norm statistics shared by both views or kept per view
    (:data:`BATCH_NORM`); per view, the UAV view's begin as a copy of the weights' own.
    """
    if weights is None:
        raise ValueError('weights is None: pass "imagenet", a weights file, or "random" explicitly')
    if embed_dim is not None and embed_dim < 1:
        raise ValueError(f"embed_dim must be a positive integer or None, got {embed_dim}")
    return Encoder(backbone, create_backbone(backbone, weights), embed_dim, photometric, batch_norm)
