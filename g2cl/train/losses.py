"""The G2CL losses (paper section 3.3, eqs. (1)-(11)) and the triplet baselines of its Table 4.

A batch is B pairs: ``sat[b]`` and ``uav[b]`` are L2-normalised (B, D) features of one location
and ``location[b]`` is that location's row (0..L-1) in the dataset-wide neighbour tables:
``neighbour_index`` (L, K), the K nearest other locations nearest first, -1 padding a row that has
fewer, and ``neighbour_distance_m`` (L, K), their haversine distances in metres. Features are not
re-normalised here; the model's head does that once. Keep the neighbour tables on the features'
device: they are moved there on every call otherwise.

Distances are the plain Euclidean distances of eq. (2), for mining and loss values alike. On unit
vectors the squared distance 2 - 2 cos is a monotone function of it, so squaring would mine the
same samples; it would only change the scale that ``alpha`` and the triplet margin act on.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .mining import batch_hard, pairwise_distances
from .parts import GEOGRAPHIC_PARTS, PAIR_PART, PARTS, TRIPLET_PARTS


def info_nce(
    sat: Tensor,
    uav: Tensor,
    location: Tensor,
    *,
    tau: float = 0.1,
    symmetric: bool = False,
    label_smoothing: float = 0.0,
) -> Tensor:
    """L_P of eq. (1): each satellite feature against the batch's UAV features, batch mean.

    Another pair of the same location is left out of the denominator (and of the smoothing
    target), neither negative nor extra positive: its tile may be another scale or epoch and its
    view another altitude, so pushing it away would be wrong, and counting it as a positive would
    give anchors of repeated locations a different target from the rest. Pulling same-location
    samples together is the job of L_GS, L_GU and L_GC. With one pair per location this is
    eq. (1) exactly.

    ``symmetric`` averages it with the same loss taken from each UAV feature against the
    satellite features (Sample4Geo). ``label_smoothing`` moves that share of the target from the
    pair onto all of the anchor's candidates uniformly, the pair included, as
    ``torch.nn.functional.cross_entropy`` does.
    """
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    if not 0.0 <= label_smoothing < 1.0:
        raise ValueError(f"label_smoothing must be in [0, 1), got {label_smoothing}")
    logits = sat @ uav.T / tau
    candidate = location[:, None] != location[None, :]
    candidate.fill_diagonal_(True)
    loss = _cross_entropy_over(logits, candidate, label_smoothing)
    if symmetric:
        # The same-location relation is symmetric, so the mask serves both directions.
        loss = 0.5 * (loss + _cross_entropy_over(logits.T, candidate, label_smoothing))
    return loss


def _cross_entropy_over(logits: Tensor, candidate: Tensor, label_smoothing: float) -> Tensor:
    """Cross-entropy with target on the diagonal, each row's softmax restricted to ``candidate``."""
    log_prob = logits.masked_fill(~candidate, -torch.inf).log_softmax(dim=1)
    pair_term = log_prob.diagonal()
    uniform_term = torch.where(candidate, log_prob, 0.0).sum(dim=1) / candidate.sum(dim=1)
    return -((1.0 - label_smoothing) * pair_term + label_smoothing * uniform_term).mean()


def adaptive_weight(anchor_location: Tensor, negative_location: Tensor, neighbour_index: Tensor,
                    neighbour_distance_m: Tensor, *, alpha: float = 3.0) -> tuple[Tensor, Tensor]:
    """phi of eqs. (6)-(7) for each (anchor, hardest negative), and whether it is a neighbour.

    Implemented as printed: phi = alpha when the negative's location is outside the anchor's
    neighbour set Phi_i, else alpha / ||h_i|| with ||h_i|| = h(i, negative) / min_{j in Phi_i}
    h(i, j). The denominator is the minimum over a set that holds the negative, so ||h_i|| >= 1
    and a neighbour's phi lies in (0, alpha]: alpha for the nearest neighbour, less for farther
    ones. The text says the weight of neighbours is "further increased"; the equations agree
    with it only in this sense: a smaller phi softens the soft margin, so a neighbour that is
    already farther than the positive keeps a larger loss (softplus(phi x) falls with phi when
    x < 0) and, while phi |x| stays above 1.28, a larger gradient. We keep the equations because
    they are the only precise statement.

    Degenerate distances: a zero distance (two locations at one point) is skipped in the minimum,
    as it would make ||h_i|| 0/0 or infinite; a negative at zero distance gives ||h_i|| = 0, which
    is raised to 1 so it is weighted as the nearest neighbour it effectively is. The clamp at 1
    is what keeps phi <= alpha whatever the table holds. A row with no positive distance at all
    gives phi = alpha.
    """
    rows = neighbour_index[anchor_location]
    distances = neighbour_distance_m[anchor_location]
    present = rows >= 0
    is_negative = present & (rows == negative_location[:, None])
    in_neighbours = is_negative.any(dim=1)
    negative_distance = torch.where(is_negative, distances, 0.0).amax(dim=1)
    nearest = torch.where(present & (distances > 0), distances, torch.inf).amin(dim=1)
    normalised = (negative_distance / nearest).clamp_min(1.0)
    phi = torch.where(in_neighbours, alpha / normalised, alpha)
    return phi, in_neighbours


def geographic_soft_margin(features: Tensor, location: Tensor, neighbour_index: Tensor,
                           neighbour_distance_m: Tensor, *,
                           alpha: float = 3.0) -> tuple[Tensor, Tensor]:
    """One part of L_G (eq. 4, 8 or 9): mean of log(1 + exp(phi (d+ - d-))) over the anchors.

    Every row of ``features`` is an anchor and the batch's other rows are its candidates: pass
    the satellite features for L_GS, the UAV features for L_GU and their concatenation (eq. 10)
    for L_GC. d+ and d- come from batch-hard mining (eq. 5) and phi from the hardest negative
    (eqs. 6-7, see ``adaptive_weight``).

    The anchor is its own positive (distance 0), as eq. (5) does not exclude j = i. In the usual
    batch, one pair per location, no other same-perspective sample of the location exists; the
    part then reduces to log(1 + exp(-phi d-)), which still pushes the nearest other location
    away with the geographic weight, instead of vanishing. When the batch holds other samples of
    the location, the farthest of them is the positive as eq. (5) says. An anchor without a
    negative (every row one location) is left out of the mean; if none has one the loss is 0.

    Also returns the share of anchors whose hardest negative lies in their neighbour set,
    detached, NaN when no anchor had a negative.
    """
    hardest = batch_hard(pairwise_distances(features), location, self_is_positive=True)
    phi, in_neighbours = adaptive_weight(
        location,
        location[hardest.negative_index],
        neighbour_index,
        neighbour_distance_m,
        alpha=alpha,
    )
    phi = phi.to(features.dtype)
    per_anchor = F.softplus(phi * (hardest.positive_distance - hardest.negative_distance))
    share = (in_neighbours & hardest.valid).sum() / hardest.valid.sum()
    return _mean_over(per_anchor, hardest.valid), share.detach()


def triplet_margin(features: Tensor, labels: Tensor, *, margin: float = 0.3) -> Tensor:
    """Table 4's triplet loss: mean of max(0, d(a, p) - d(a, n) + margin) over all triplets.

    A triplet is any anchor a, other sample p of its label and sample n of another label. Every
    triplet is used (no random subset) so the loss is deterministic; enumerating (anchor,
    positive) pairs keeps it cheap, since a location appears only a few times a batch.
    """
    distances = pairwise_distances(features)
    same_label = labels[:, None] == labels[None, :]
    positive_mask = same_label.clone().fill_diagonal_(False)
    anchor, positive = positive_mask.nonzero(as_tuple=True)
    hinge = (distances[anchor, positive, None] - distances[anchor] + margin).relu()
    return _mean_over(hinge, ~same_label[anchor])


def batch_hard_triplet(features: Tensor, labels: Tensor, *, margin: float = 0.3) -> Tensor:
    """Table 4's hard-mining triplet loss (Hermans et al.): per anchor, max(0, d+ - d- + margin).

    d+ is the farthest other sample of the anchor's label and d- the nearest sample of another
    label; anchors without either are left out of the mean.
    """
    hardest = batch_hard(pairwise_distances(features), labels, self_is_positive=False)
    hinge = (hardest.positive_distance - hardest.negative_distance + margin).relu()
    return _mean_over(hinge, hardest.valid)


def _mean_over(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask``; 0, still attached to the graph, where it is empty."""
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp_min(1)


def g2cl_loss(
    sat: Tensor,
    uav: Tensor,
    location: Tensor,
    neighbour_index: Tensor | None = None,
    neighbour_distance_m: Tensor | None = None,
    *,
    tau: float = 0.1,
    alpha: float = 3.0,
    parts: Sequence[str] = ("P", "GS", "GU", "GC"),
    symmetric: bool = False,
    label_smoothing: float = 0.0,
    margin: float = 0.3,
) -> dict[str, Tensor]:
    """L_ALL = L_P + L_G of eq. (11), or any subset of its parts, or L_P with a Table-4 baseline.

    ``parts`` picks from "P" (L_P, eq. 1), "GS", "GU", "GC" (L_G's parts, eqs. 4, 8, 9) and the
    baselines "triplet" and "hard_triplet". The baselines see the satellite and UAV features as
    one set of 2B samples labelled by location, so each anchor's counterpart in the other view is
    its positive even when every location appears once. ``margin`` is theirs; the paper gives
    none, 0.3 is a common choice for unit-length features.

    Returns each selected part under its name, their sum under "total", and for each geographic
    part "<part>_neighbour_share", the share of its anchors whose hardest negative lies in their
    neighbour set (a detached diagnostic, NaN when no anchor had a negative).
    """
    _check_batch(sat, uav, location)
    unknown = [part for part in parts if part not in PARTS]
    if unknown or not parts:
        raise ValueError(f"parts must be a non-empty selection of {PARTS}, got {tuple(parts)}")
    if any(part in parts for part in GEOGRAPHIC_PARTS):
        neighbour_index, neighbour_distance_m = _check_neighbours(
            neighbour_index, neighbour_distance_m, location, sat.device
        )

    result: dict[str, Tensor] = {}
    if PAIR_PART in parts:
        result[PAIR_PART] = info_nce(
            sat, uav, location, tau=tau, symmetric=symmetric, label_smoothing=label_smoothing
        )
    cross_view = torch.cat([sat, uav], dim=1) if "GC" in parts else None  # eq. (10)
    for part, features in (("GS", sat), ("GU", uav), ("GC", cross_view)):
        if part in parts:
            result[part], result[f"{part}_neighbour_share"] = geographic_soft_margin(
                features, location, neighbour_index, neighbour_distance_m, alpha=alpha
            )
    if any(part in parts for part in TRIPLET_PARTS):
        both_views = torch.cat([sat, uav])
        both_locations = torch.cat([location, location])
        if "triplet" in parts:
            result["triplet"] = triplet_margin(both_views, both_locations, margin=margin)
        if "hard_triplet" in parts:
            result["hard_triplet"] = batch_hard_triplet(both_views, both_locations, margin=margin)
    result["total"] = sum(result[part] for part in PARTS if part in result)
    return result


def _check_batch(sat: Tensor, uav: Tensor, location: Tensor) -> None:
    if sat.ndim != 2 or sat.shape != uav.shape:
        raise ValueError(
            f"sat and uav must be (B, D) features of one shape, got {tuple(sat.shape)} "
            f"and {tuple(uav.shape)}"
        )
    if not sat.is_floating_point() or sat.dtype != uav.dtype:
        raise ValueError(f"sat and uav must share one float dtype, got {sat.dtype}, {uav.dtype}")
    if location.shape != sat.shape[:1] or location.dtype.is_floating_point:
        raise ValueError(
            f"location must be a ({sat.shape[0]},) integer tensor, got {tuple(location.shape)} "
            f"{location.dtype}"
        )


def _check_neighbours(
    neighbour_index: Tensor | None,
    neighbour_distance_m: Tensor | None,
    location: Tensor,
    device: torch.device,
) -> tuple[Tensor, Tensor]:
    if neighbour_index is None or neighbour_distance_m is None:
        raise ValueError("the GS, GU and GC parts need neighbour_index and neighbour_distance_m")
    if neighbour_index.ndim != 2 or neighbour_index.shape != neighbour_distance_m.shape:
        raise ValueError(
            "neighbour_index and neighbour_distance_m must be (L, K) of one shape, got "
            f"{tuple(neighbour_index.shape)} and {tuple(neighbour_distance_m.shape)}"
        )
    if neighbour_index.dtype.is_floating_point or not neighbour_distance_m.is_floating_point():
        raise ValueError("neighbour_index must be integer and neighbour_distance_m float")
    # Checked here because an out-of-range index on a GPU is an opaque device-side assert.
    low, high = int(location.min()), int(location.max())
    if low < 0 or high >= neighbour_index.shape[0]:
        raise ValueError(
            f"location values must lie in 0..{neighbour_index.shape[0] - 1} (rows of the "
            f"neighbour tables), got {low}..{high}"
        )
    return neighbour_index.to(device), neighbour_distance_m.to(device)
