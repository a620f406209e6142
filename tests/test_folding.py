"""Batch norms folded into their convolutions for inference (g2cl.model.folding): the folded copy
embeds as the encoder does, with each view's own statistics, follows the encoder's changes, and
refuses a fold that would change the answer."""

import numpy as np
import pytest
import torch
from torch import nn

from g2cl.model.embed import embed_arrays
from g2cl.model.encoder import Encoder, build_encoder
from g2cl.model.folding import fold_batch_norms, inference_module


def _with_statistics(encoder: Encoder, seed: int) -> Encoder:
    """Running statistics and affine weights far from the identity, so an unfolded or wrongly
    folded batch norm shows."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for norm in encoder.modules():
            if isinstance(norm, nn.modules.batchnorm._BatchNorm):
                for name in [n for n, _ in norm.named_buffers() if "running_mean" in n]:
                    getattr(norm, name).copy_(torch.randn(norm.num_features, generator=generator) * 0.3)
                for name in [n for n, _ in norm.named_buffers() if "running_var" in n]:
                    getattr(norm, name).copy_(torch.rand(norm.num_features, generator=generator) + 0.5)
                norm.weight.copy_(torch.rand(norm.num_features, generator=generator) + 0.5)
                norm.bias.copy_(torch.randn(norm.num_features, generator=generator) * 0.1)
    return encoder.eval()


def _images(count: int, size: int = 96, seed: int = 1) -> torch.Tensor:
    return torch.randn(count, 3, size, size, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("backbone", ["mobilenet_v2", "efficientnet_lite0"])
def test_folded_copy_embeds_as_the_encoder(backbone):
    encoder = _with_statistics(build_encoder(backbone, "random"), 0)
    norms = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in encoder.modules())
    folded, count = fold_batch_norms(encoder)
    assert count == norms  # every batch norm of these backbones follows a convolution
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    images = _images(4)
    with torch.no_grad():
        expected, got = encoder(images), folded(images)
    assert (got - expected).abs().max() < 1e-5
    # the encoder itself is untouched
    assert sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in encoder.modules()) == norms


def test_per_view_statistics_are_folded_per_view():
    encoder = _with_statistics(build_encoder("mobilenet_v2", "random", batch_norm="per-view"), 2)
    images = _images(3)
    with torch.no_grad():
        satellite, uav = encoder(images, view="satellite"), encoder(images, view="uav")
        assert (satellite - uav).abs().max() > 1e-2  # the two views' statistics differ
        for view, expected in (("satellite", satellite), ("uav", uav)):
            folded = inference_module(encoder, view)
            assert folded is not encoder
            assert (folded(images, view=view) - expected).abs().max() < 1e-5
    # with no view the statistics to fold are unknown: the encoder answers (and refuses) itself
    assert inference_module(encoder, None) is encoder


def test_the_folded_copy_follows_the_encoders_changes():
    encoder = _with_statistics(build_encoder("mobilenet_v2", "random"), 3)
    first = inference_module(encoder, "uav")
    assert inference_module(encoder, "uav") is first  # kept while nothing changes
    with torch.no_grad():
        encoder.backbone.conv_stem.weight.mul_(1.5)  # as an optimiser step does, in place
    second = inference_module(encoder, "uav")
    assert second is not first
    images = _images(2)
    with torch.no_grad():
        assert (second(images) - encoder(images)).abs().max() < 1e-5
        assert (first(images) - encoder(images)).abs().max() > 1e-3
    other = build_encoder("mobilenet_v2", "random")
    encoder.load_state_dict(_with_statistics(other, 4).state_dict())
    third = inference_module(encoder, "uav")
    assert third is not second
    with torch.no_grad():
        assert (third(images) - other(images)).abs().max() < 1e-5
    # a weight replaced by a new parameter object, not changed in place
    stem = encoder.backbone.conv_stem
    stem.weight = nn.Parameter(stem.weight.detach() * 0.5)
    fourth = inference_module(encoder, "uav")
    assert fourth is not third
    with torch.no_grad():
        assert (fourth(images) - encoder(images)).abs().max() < 1e-5


class _SharedOutput(nn.Module):
    """A convolution whose output feeds a batch norm and, beside it, a sum: folding the norm into
    it would change the sum."""

    num_features = 8

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)
        self.norm = nn.BatchNorm2d(8)

    def forward(self, x):
        y = self.conv(x)
        return (self.norm(y) + y).mean(dim=(2, 3))


def test_a_fold_that_changes_the_answer_is_refused():
    encoder = _with_statistics(Encoder("mobilenet_v2", _SharedOutput(), None), 5)
    module, count = fold_batch_norms(encoder, sample=_images(2, 32))
    assert (module, count) == (encoder, 0)


class _NoNorm(nn.Module):
    num_features = 8

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)

    def forward(self, x):
        return self.conv(x).mean(dim=(2, 3))


def test_an_encoder_with_nothing_to_fold_embeds_itself_and_is_not_kept_alive():
    import gc
    import weakref

    encoder = Encoder("mobilenet_v2", _NoNorm(), None).eval()
    assert inference_module(encoder, "uav") is encoder
    gone = weakref.ref(encoder)
    del encoder
    gc.collect()
    assert gone() is None  # the cache holds no reference to the encoder it is keyed on


def test_embed_arrays_unchanged_by_folding():
    encoder = _with_statistics(build_encoder("mobilenet_v2", "random"), 6)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (5, 96, 96, 3), dtype=np.uint8)
    from g2cl.model.embed import normalise

    batch = normalise(torch.from_numpy(images).permute(0, 3, 1, 2), encoder.mean, encoder.std)
    with torch.no_grad():
        expected = encoder(batch)
    got = embed_arrays(encoder, images, batch_size=2, view="uav")
    assert torch.allclose(got, expected, atol=1e-5)
    encoder.train()  # the mode a training loop's validation leaves it in is given back
    embed_arrays(encoder, images, view="uav")
    assert encoder.training
