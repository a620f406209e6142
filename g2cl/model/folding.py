"""Batch norms folded into the convolutions before them, for inference.

In eval mode a batch norm is a fixed per-channel scale and shift, so a convolution followed by
one equals a single convolution with scaled weights and a shifted bias. On a CPU the folded
copy of MobileNetV2 embeds 1.5-1.9x as fast at 96-128 px, EfficientNet-Lite0's 1.1-1.5x
(``python -m benchmarks.bench_fold``); its embeddings differ from the encoder's by float
rounding (below 1e-6 on unit-norm vectors).

The encoder itself is never changed: :func:`inference_module` keeps one folded copy per view,
made again whenever a weight or statistic of the encoder has changed since (training steps,
``load_state_dict``, ``.to()``) or a module was given a new parameter, buffer or submodule.
Which batch norm follows which convolution is read from one traced forward pass (a batch norm
whose input is exactly a convolution's output), and the copy is checked against the encoder on
that pass: where the two disagree, the encoder is used as it is.
"""

from __future__ import annotations

import copy
import itertools
import weakref

import torch
from torch import Tensor, nn
from torch.nn.modules.module import (
    register_module_buffer_registration_hook,
    register_module_module_registration_hook,
    register_module_parameter_registration_hook,
)
from torch.nn.utils.fusion import fuse_conv_bn_weights

from .encoder import _PER_VIEW_CLASSES, Encoder, _PerViewStatistics

# Largest difference allowed between the folded copy's embeddings and the encoder's (unit-norm
# vectors): float rounding is ~1e-6; a wrongly paired fold moves them by ~0.1 or more.
_TOLERANCE = 1e-4
# encoder -> {view: (the registration count, its tensors, their versions, the folded copy or None
# where the encoder embeds as it is: never the encoder itself, which would keep its key alive)}
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _plain_class(norm: nn.Module) -> type:
    """The batch norm's own class (the one a per-view batch norm was made from)."""
    if isinstance(norm, _PerViewStatistics):
        return next(base for base, made in _PER_VIEW_CLASSES.items() if made is type(norm))
    return type(norm)


def _after_fold(norm: nn.Module) -> nn.Module | None:
    """What is left of ``norm`` once its scale and shift are in the convolution: nothing for a
    plain batch norm, timm's dropout and activation for its fused kind; None for any other kind
    (whose forward may do more, so it is not folded)."""
    from timm.layers import BatchNormAct2d

    kind = _plain_class(norm)
    if kind is nn.BatchNorm2d:
        return nn.Identity()
    return nn.Sequential(norm.drop, norm.act) if kind is BatchNormAct2d else None


def _statistics(norm: nn.Module, view: str | None) -> tuple[Tensor, Tensor]:
    if isinstance(norm, _PerViewStatistics) and view == "uav":
        return norm.running_mean_uav, norm.running_var_uav
    return norm.running_mean, norm.running_var


def _pairs(model: Encoder, sample: Tensor, view: str | None) -> tuple[list[tuple[str, str]], Tensor]:
    """((convolution, batch norm) module names where, in a forward pass of ``sample``, the batch
    norm's input is the convolution's output itself; that pass's embeddings)."""
    names = {module: name for name, module in model.named_modules()}
    outputs, pairs, hooks = {}, [], []

    def after_conv(module, inputs, output):
        outputs[id(output)] = (names[module], output)  # kept alive: ids stay unique

    def before_norm(module, inputs):
        found = outputs.get(id(inputs[0]))
        if found is not None and found[1] is inputs[0]:
            pairs.append((found[0], names[module]))

    for module in names:
        if isinstance(module, nn.Conv2d):
            hooks.append(module.register_forward_hook(after_conv))
        elif isinstance(module, nn.modules.batchnorm._BatchNorm):
            hooks.append(module.register_forward_pre_hook(before_norm))
    try:
        embedded = model(sample, view=view)
    finally:
        for hook in hooks:
            hook.remove()
    used = [conv for conv, _ in pairs]
    # a convolution whose output feeds two batch norms is not folded into either
    return [(conv, norm) for conv, norm in pairs if used.count(conv) == 1], embedded


def fold_batch_norms(encoder: Encoder, view: str | None = None, *,
                     sample: Tensor | None = None) -> tuple[nn.Module, int]:
    """(an eval-mode copy of ``encoder`` with its batch norms folded for ``view``, the number
    folded). ``sample``: the (B, 3, S, S) batch the pairing is traced and checked on (one
    random 64 px image by default: a fold holds at every size). Returns the encoder itself, 0,
    when nothing folds or the copy does not match it (a convolution that does more than
    weights and a bias)."""
    was_training = encoder.training
    encoder.eval()
    try:
        return _folded_copy(encoder, view, sample)
    finally:
        encoder.train(was_training)


def _folded_copy(encoder: Encoder, view: str | None, sample: Tensor | None) -> tuple[nn.Module, int]:
    if sample is None:
        generator = torch.Generator().manual_seed(0)
        sample = torch.randn(1, 3, 64, 64, generator=generator)
    device = next(encoder.parameters()).device
    sample = sample.to(device)
    with torch.no_grad():
        pairs, expected = _pairs(encoder, sample, view)
        if not pairs:
            return encoder, 0
        copied = copy.deepcopy(encoder)
        modules = dict(copied.named_modules())
        folded = 0
        for conv_name, norm_name in pairs:
            conv, norm = modules[conv_name], modules[norm_name]
            rest = _after_fold(norm)
            if rest is None:
                continue
            mean, var = _statistics(norm, view)
            conv.weight, conv.bias = fuse_conv_bn_weights(conv.weight, conv.bias, mean, var,
                                                          norm.eps, norm.weight, norm.bias)
            parent_name, _, child = norm_name.rpartition(".")
            setattr(modules[parent_name] if parent_name else copied, child, rest)
            folded += 1
        kept = {id(m) for m in copied.modules()}
        copied._per_view = [m for m in copied._per_view if id(m) in kept]
        copied.eval()
        if not folded or (copied(sample, view=view) - expected).abs().max() > _TOLERANCE:
            return encoder, 0
    return copied, folded


def _count_registration(*_) -> None:
    _REGISTRATIONS[0] += 1


# Every parameter, buffer or submodule assigned to any module anywhere (torch's global hooks)
# counts here: a cached copy made before the count last moved may belong to a changed encoder.
_REGISTRATIONS = [0]
for _register in (register_module_parameter_registration_hook, register_module_buffer_registration_hook,
                  register_module_module_registration_hook):
    _register(_count_registration)


def _versions(tensors: list[Tensor]) -> tuple:
    """Changes whenever one of ``tensors`` is changed in place (an optimiser step,
    ``load_state_dict``) or given other data (``.to()``, ``.half()``)."""
    return tuple((t._version, t.data_ptr(), t.dtype, t.device) for t in tensors)


def inference_module(encoder: Encoder, view: str | None) -> nn.Module:
    """The module to embed ``view`` with in eval mode: the folded copy of ``encoder``
    (:func:`fold_batch_norms`), kept until a parameter or buffer of the encoder changes, or any
    module anywhere is given a new parameter, buffer or submodule (cheap to check: no walk over
    the encoder's modules)."""
    if encoder.batch_norm == "per-view" and view is None:
        return encoder  # which statistics to fold is unknown: the encoder says so itself
    cache = _CACHE.setdefault(encoder, {})
    found = cache.get(view)
    if found is None or found[0] != _REGISTRATIONS[0] or found[2] != _versions(found[1]):
        module, folded = fold_batch_norms(encoder, view)
        tensors = list(itertools.chain(encoder.parameters(), encoder.buffers()))
        found = cache[view] = (_REGISTRATIONS[0], tensors, _versions(tensors), module if folded else None)
    return encoder if found[3] is None else found[3]
