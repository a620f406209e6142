"""G2CL losses against hand-worked values, slow loops written from the equations, and gradcheck."""

import math

import pytest
import torch
import torch.nn.functional as F

from g2cl.train.losses import (
    adaptive_weight,
    batch_hard_triplet,
    g2cl_loss,
    geographic_soft_margin,
    info_nce,
    triplet_margin,
)
from g2cl.train.mining import batch_hard, pairwise_distances

torch.set_num_threads(1)


def unit(degrees):
    return [math.cos(math.radians(degrees)), math.sin(math.radians(degrees))]


def softplus(x):
    return math.log1p(math.exp(x))


# Three locations on a line at 0, 20 and 50 m; K = 2 neighbours each, nearest first.
LINE_INDEX = torch.tensor([[1, 2], [0, 2], [1, 0]])
LINE_DISTANCE = torch.tensor([[20.0, 50.0], [20.0, 30.0], [30.0, 50.0]])


def random_tables(generator, locations, k):
    """Neighbour tables of random points on a plane, built by brute force."""
    points = torch.rand(locations, 2, generator=generator, dtype=torch.float64) * 1000
    distance = torch.cdist(points, points)
    distance.fill_diagonal_(torch.inf)
    neighbour_distance, neighbour_index = distance.topk(k, dim=1, largest=False)
    return neighbour_index, neighbour_distance


def slow_phi(anchor, negative, neighbour_index, neighbour_distance, alpha):
    """Eqs. (6)-(7) read off python lists, with the documented zero-distance rules."""
    row = [(int(j), float(h)) for j, h in zip(neighbour_index[anchor], neighbour_distance[anchor])]
    row = [(j, h) for j, h in row if j >= 0]
    if negative not in [j for j, _ in row]:
        return alpha, False
    nearest = min([h for _, h in row if h > 0], default=math.inf)
    normalised = max(dict(row)[negative] / nearest, 1.0)
    return alpha / normalised, True


def slow_geographic(features, location, neighbour_index, neighbour_distance, alpha):
    rows = features.tolist()
    labels = location.tolist()
    losses, in_set = [], []
    for i, anchor in enumerate(rows):
        distance = [math.dist(anchor, other) for other in rows]
        positives = [distance[j] for j in range(len(rows)) if labels[j] == labels[i]]
        negatives = [j for j in range(len(rows)) if labels[j] != labels[i]]
        if not negatives:
            continue
        nearest = min(negatives, key=lambda j: distance[j])
        phi, is_neighbour = slow_phi(
            labels[i], labels[nearest], neighbour_index, neighbour_distance, alpha
        )
        losses.append(softplus(phi * (max(positives) - distance[nearest])))
        in_set.append(is_neighbour)
    return sum(losses) / len(losses), sum(in_set) / len(in_set)


# --- mining -----------------------------------------------------------------------------------


def test_pairwise_distances_match_a_loop_and_stay_finite_on_duplicates():
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(6, 4, generator=generator, dtype=torch.float64)
    features[4] = features[1]
    features.requires_grad_(True)
    distances = pairwise_distances(features)
    expected = torch.tensor(
        [[float(torch.linalg.norm(a - b)) for b in features.detach()] for a in features.detach()],
        dtype=torch.float64,
    )
    torch.testing.assert_close(distances, expected, atol=1e-7, rtol=1e-7)
    assert distances[1, 4] == 0 and distances.diagonal().eq(0).all()
    distances.sum().backward()
    assert torch.isfinite(features.grad).all()


def test_batch_hard_picks_farthest_positive_and_nearest_negative():
    points = torch.tensor([[0.0], [2.0], [2.5], [-1.0], [7.0]])
    labels = torch.tensor([0, 0, 1, 1, 2])
    distances = pairwise_distances(points)
    with_self = batch_hard(distances, labels, self_is_positive=True)
    without_self = batch_hard(distances, labels, self_is_positive=False)
    # By hand: anchor 0's positive is 1 (2 away), its nearest other label is 3 (1 away); ...
    assert with_self.positive_distance.tolist() == [2.0, 2.0, 3.5, 3.5, 0.0]
    assert with_self.negative_distance.tolist() == [1.0, 0.5, 0.5, 1.0, 4.5]
    assert with_self.negative_index.tolist() == [3, 2, 1, 0, 2]
    assert with_self.valid.tolist() == [True] * 5
    # ... and location 2, alone in the batch, has a positive only when the anchor counts.
    assert without_self.valid.tolist() == [True, True, True, True, False]
    assert without_self.positive_distance[4] == 0 and without_self.negative_distance[4] == 0


def test_batch_hard_without_negatives_is_invalid():
    hardest = batch_hard(
        pairwise_distances(torch.eye(3)), torch.zeros(3, dtype=torch.long), self_is_positive=True
    )
    assert not hardest.valid.any()


# --- L_P --------------------------------------------------------------------------------------


def test_info_nce_hand_value():
    sat = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    # logits / tau = [[2, 0], [0, 2]]: each row is -log(e^2 / (e^2 + 1)).
    loss = info_nce(sat, sat.clone(), torch.tensor([0, 1]), tau=0.5)
    assert loss.item() == pytest.approx(math.log1p(math.exp(-2.0)))
    # Same location: the other pair leaves the denominator, which then holds only the pair.
    assert info_nce(sat, sat.clone(), torch.tensor([4, 4]), tau=0.5).item() == pytest.approx(0.0)


@pytest.mark.parametrize("symmetric", [False, True])
@pytest.mark.parametrize("label_smoothing", [0.0, 0.1])
def test_info_nce_equals_torch_cross_entropy_for_distinct_locations(symmetric, label_smoothing):
    generator = torch.Generator().manual_seed(1)
    sat = F.normalize(torch.randn(8, 5, generator=generator), dim=1)
    uav = F.normalize(torch.randn(8, 5, generator=generator), dim=1)
    logits = sat @ uav.T / 0.1
    target = torch.arange(8)
    expected = F.cross_entropy(logits, target, label_smoothing=label_smoothing)
    if symmetric:  # Sample4Geo's symmetric loss
        reverse = F.cross_entropy(logits.T, target, label_smoothing=label_smoothing)
        expected = 0.5 * (expected + reverse)
    loss = info_nce(
        sat, uav, torch.arange(8) + 10, symmetric=symmetric, label_smoothing=label_smoothing
    )
    torch.testing.assert_close(loss, expected)


@pytest.mark.parametrize("symmetric", [False, True])
@pytest.mark.parametrize("label_smoothing", [0.0, 0.2])
def test_info_nce_repeated_locations_match_a_loop(symmetric, label_smoothing):
    generator = torch.Generator().manual_seed(2)
    sat = F.normalize(torch.randn(7, 4, generator=generator, dtype=torch.float64), dim=1)
    uav = F.normalize(torch.randn(7, 4, generator=generator, dtype=torch.float64), dim=1)
    location = [3, 1, 3, 0, 1, 3, 2]
    tau = 0.2

    def one_direction(anchors, candidates):
        total = 0.0
        for i, anchor in enumerate(anchors.tolist()):
            kept = [b for b in range(7) if b == i or location[b] != location[i]]
            dot = {b: sum(x * y for x, y in zip(anchor, candidates[b].tolist())) for b in kept}
            logit = {b: dot[b] / tau for b in kept}
            log_normaliser = math.log(sum(math.exp(value) for value in logit.values()))
            log_prob = {b: logit[b] - log_normaliser for b in kept}
            uniform = sum(log_prob.values()) / len(kept)
            total -= (1 - label_smoothing) * log_prob[i] + label_smoothing * uniform
        return total / 7

    expected = one_direction(sat, uav)
    if symmetric:
        expected = 0.5 * (expected + one_direction(uav, sat))
    loss = info_nce(
        sat,
        uav,
        torch.tensor(location),
        tau=tau,
        symmetric=symmetric,
        label_smoothing=label_smoothing,
    )
    assert loss.item() == pytest.approx(expected, rel=1e-12)


def test_info_nce_rejects_bad_hyperparameters():
    features = torch.eye(2)
    with pytest.raises(ValueError, match="tau"):
        info_nce(features, features, torch.arange(2), tau=0.0)
    with pytest.raises(ValueError, match="label_smoothing"):
        info_nce(features, features, torch.arange(2), label_smoothing=1.0)


# --- phi --------------------------------------------------------------------------------------


def test_adaptive_weight_hand_values():
    anchor = torch.tensor([0, 0, 1, 2, 2])
    negative = torch.tensor([1, 2, 2, 0, 1])
    phi, in_set = adaptive_weight(anchor, negative, LINE_INDEX, LINE_DISTANCE, alpha=3.0)
    # 20/20 -> 3; 50/20 -> 3/2.5; 30/20 -> 3/1.5; 50/30 -> 3/(5/3); 30/30 -> 3.
    torch.testing.assert_close(phi, torch.tensor([3.0, 1.2, 2.0, 1.8, 3.0]))
    assert in_set.all()
    phi, in_set = adaptive_weight(anchor, negative, LINE_INDEX[:, :1], LINE_DISTANCE[:, :1])
    torch.testing.assert_close(phi, torch.tensor([3.0, 3.0, 3.0, 3.0, 3.0]))
    assert in_set.tolist() == [True, False, False, False, True]


def test_adaptive_weight_zero_distances_and_padding():
    # Location 0 has a duplicate (location 1, 0 m away); location 3 has one neighbour, and -1
    # pads its row, whatever the padded distances hold.
    index = torch.tensor([[1, 2, 3], [0, 2, 3], [1, 0, 3], [0, -1, -1]])
    distance = torch.tensor(
        [[0.0, 20.0, 50.0], [0.0, 20.0, 50.0], [20.0, 20.0, 30.0], [50.0, 1.0, torch.nan]]
    )
    anchor = torch.tensor([0, 0, 0, 3, 3])
    negative = torch.tensor([1, 2, 3, 0, 2])
    phi, in_set = adaptive_weight(anchor, negative, index, distance, alpha=2.0)
    # The duplicate counts as a nearest neighbour (alpha); the 0 m entry is skipped in the
    # minimum, so 20 m normalises; padding neither matches nor enters the minimum.
    torch.testing.assert_close(phi, torch.tensor([2.0, 2.0, 2.0 / 2.5, 2.0, 2.0]))
    assert in_set.tolist() == [True, True, True, True, False]
    # A row whose only neighbour is a duplicate has no positive distance to normalise by.
    phi, _ = adaptive_weight(
        torch.tensor([0]), torch.tensor([1]), torch.tensor([[1]]), torch.tensor([[0.0]])
    )
    assert phi.item() == 3.0


def test_adaptive_weight_matches_equations_and_never_exceeds_alpha():
    generator = torch.Generator().manual_seed(3)
    index, distance = random_tables(generator, locations=30, k=5)
    anchor = torch.randint(0, 30, (200,), generator=generator)
    negative = (anchor + torch.randint(1, 30, (200,), generator=generator)) % 30
    negative[::3] = index[anchor[::3], torch.randint(0, 5, (67,), generator=generator)]
    phi, in_set = adaptive_weight(anchor, negative, index, distance, alpha=3.0)
    expected = [slow_phi(int(a), int(n), index, distance, 3.0) for a, n in zip(anchor, negative)]
    torch.testing.assert_close(phi, torch.tensor([p for p, _ in expected], dtype=torch.float64))
    assert in_set.tolist() == [member for _, member in expected]
    assert 0 < in_set.float().mean() < 1
    assert (phi <= 3.0).all() and (phi[~in_set] == 3.0).all()


# --- L_GS / L_GU / L_GC -----------------------------------------------------------------------


def test_geographic_soft_margin_hand_value():
    # Unit vectors at 0, 180 and 60 degrees: d(0,2) = 1, d(1,2) = sqrt(3), d(0,1) = 2.
    features = torch.tensor([unit(0), unit(180), unit(60)])
    location = torch.tensor([0, 1, 2])
    # float64 distances, as geotiles.neighbours.neighbour_tensors gives them, on float32 features.
    loss, share = geographic_soft_margin(features, location, LINE_INDEX, LINE_DISTANCE.double())
    assert loss.dtype == torch.float32
    # One sample per location: each anchor is its own positive (0), so each term is
    # softplus(-phi d-); hardest negatives 2, 2, 0 give phi 3/2.5, 3/1.5, 3/(50/30).
    expected = (softplus(-1.2 * 1.0) + softplus(-2.0 * math.sqrt(3)) + softplus(-1.8 * 1.0)) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert share.item() == 1.0
    # With K = 1 no hardest negative is a neighbour: phi = alpha everywhere.
    loss, share = geographic_soft_margin(
        features, location, LINE_INDEX[:, :1], LINE_DISTANCE[:, :1]
    )
    expected = (softplus(-3.0) + softplus(-3.0 * math.sqrt(3)) + softplus(-3.0)) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert share.item() == 0.0


def test_geographic_soft_margin_uses_the_farthest_same_location_sample():
    # A second sample of location 0 at -90 degrees: sqrt(2) from anchor 0.
    features = torch.tensor([unit(0), unit(180), unit(60), unit(-90)])
    location = torch.tensor([0, 1, 2, 0])
    loss, _ = geographic_soft_margin(features, location, LINE_INDEX, LINE_DISTANCE, alpha=1.0)
    d_3_to_1 = math.dist(unit(-90), unit(180))  # sqrt(2), nearer than 60 deg (2 sin 75)
    expected = (
        softplus(1 / 2.5 * (math.sqrt(2) - 1.0))  # anchor 0: positive 3, negative 2
        + softplus(1 / 1.0 * (0 - math.sqrt(2)))  # anchor 1: negative 3 (location 0, 20 m)
        + softplus(1 / (50 / 30) * (0 - 1.0))  # anchor 2: negative 0
        + softplus(1 / 1.0 * (math.sqrt(2) - d_3_to_1))  # anchor 3: positive 0, negative 1
    ) / 4
    assert loss.item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("repeats", [False, True])
def test_geographic_soft_margin_matches_a_loop(repeats):
    generator = torch.Generator().manual_seed(4)
    index, distance = random_tables(generator, locations=12, k=3)
    if repeats:
        location = torch.randint(0, 12, (16,), generator=generator)
    else:
        location = torch.randperm(12, generator=generator)
    features = torch.randn(len(location), 6, generator=generator, dtype=torch.float64)
    features = F.normalize(features, dim=1)
    loss, share = geographic_soft_margin(features, location, index, distance, alpha=3.0)
    expected_loss, expected_share = slow_geographic(features, location, index, distance, 3.0)
    assert loss.item() == pytest.approx(expected_loss, rel=1e-9)
    assert share.item() == pytest.approx(expected_share)
    assert not share.requires_grad


def test_geographic_soft_margin_without_negatives_is_zero_and_differentiable():
    features = torch.randn(3, 4, requires_grad=True)
    loss, share = geographic_soft_margin(
        features, torch.tensor([1, 1, 1]), LINE_INDEX, LINE_DISTANCE
    )
    loss.backward()
    assert loss.item() == 0.0 and math.isnan(share.item())
    assert features.grad.eq(0).all()


# --- triplet baselines ------------------------------------------------------------------------

TRIPLET_POINTS = torch.tensor([[0.0], [2.0], [2.5], [-1.0]])
TRIPLET_LABELS = torch.tensor([0, 0, 1, 1])


def test_triplet_margin_hand_value():
    # The eight (a, p, n) hinges with margin 1: .5, 2, 2.5, 0, 2, 4, 3.5, 1.5.
    loss = triplet_margin(TRIPLET_POINTS, TRIPLET_LABELS, margin=1.0)
    assert loss.item() == pytest.approx(16 / 8)


def test_batch_hard_triplet_hand_value():
    # Per anchor d+ - d- + 1: 2 - 1 + 1, 2 - .5 + 1, 3.5 - .5 + 1, 3.5 - 1 + 1.
    loss = batch_hard_triplet(TRIPLET_POINTS, TRIPLET_LABELS, margin=1.0)
    assert loss.item() == pytest.approx(12 / 4)


def test_triplet_losses_match_loops():
    generator = torch.Generator().manual_seed(5)
    features = F.normalize(torch.randn(14, 5, generator=generator, dtype=torch.float64), dim=1)
    labels = torch.randint(0, 5, (14,), generator=generator)
    labels[13] = 9  # a label with no positive: contributes no triplet and no hard anchor
    rows, label = features.tolist(), labels.tolist()
    hinges, hard = [], []
    for a in range(14):
        positives = [p for p in range(14) if p != a and label[p] == label[a]]
        negatives = [n for n in range(14) if label[n] != label[a]]
        for p in positives:
            for n in negatives:
                gap = math.dist(rows[a], rows[p]) - math.dist(rows[a], rows[n])
                hinges.append(max(0.0, gap + 0.3))
        if positives and negatives:
            farthest = max(math.dist(rows[a], rows[p]) for p in positives)
            nearest = min(math.dist(rows[a], rows[n]) for n in negatives)
            hard.append(max(0.0, farthest - nearest + 0.3))
    expected_triplet, expected_hard = sum(hinges) / len(hinges), sum(hard) / len(hard)
    assert triplet_margin(features, labels).item() == pytest.approx(expected_triplet, rel=1e-9)
    assert batch_hard_triplet(features, labels).item() == pytest.approx(expected_hard, rel=1e-9)


# --- gradients --------------------------------------------------------------------------------


def gradcheck_inputs(seed):
    generator = torch.Generator().manual_seed(seed)
    sat = torch.randn(6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    uav = torch.randn(6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    location = torch.tensor([0, 2, 0, 1, 3, 2])
    index, distance = random_tables(generator, locations=4, k=2)
    return sat, uav, location, index, distance


def test_gradcheck_each_loss():
    sat, uav, location, index, distance = gradcheck_inputs(6)
    labels = torch.cat([location, location])
    checks = {
        "info_nce": lambda s, u: info_nce(s, u, location, symmetric=True, label_smoothing=0.1),
        "geographic": lambda s, u: geographic_soft_margin(
            torch.cat([s, u], 1), location, index, distance
        )[0],
        "triplet": lambda s, u: triplet_margin(torch.cat([s, u]), labels),
        "hard_triplet": lambda s, u: batch_hard_triplet(torch.cat([s, u]), labels),
    }
    for name, function in checks.items():
        assert torch.autograd.gradcheck(function, (sat, uav)), name


def test_gradcheck_g2cl_loss_total():
    sat, uav, location, index, distance = gradcheck_inputs(7)

    def total(s, u):
        parts = ("P", "GS", "GU", "GC", "hard_triplet")
        return g2cl_loss(s, u, location, index, distance, parts=parts)["total"]

    assert torch.autograd.gradcheck(total, (sat, uav))


# --- entry point ------------------------------------------------------------------------------


def test_g2cl_loss_parts_and_total():
    sat, uav, location, index, distance = gradcheck_inputs(8)
    sat, uav = F.normalize(sat.detach(), dim=1), F.normalize(uav.detach(), dim=1)
    parts = ("P", "GS", "GU", "GC", "triplet", "hard_triplet")
    result = g2cl_loss(sat, uav, location, index, distance, parts=parts)
    both, labels = torch.cat([sat, uav]), torch.cat([location, location])
    expected = {
        "P": info_nce(sat, uav, location),
        "GS": geographic_soft_margin(sat, location, index, distance)[0],
        "GU": geographic_soft_margin(uav, location, index, distance)[0],
        "GC": torch.tensor(
            slow_geographic(torch.cat([sat, uav], 1), location, index, distance, 3.0)[0],
            dtype=torch.float64,
        ),
        "triplet": triplet_margin(both, labels),
        "hard_triplet": batch_hard_triplet(both, labels),
    }
    for part, value in expected.items():
        torch.testing.assert_close(result[part], value, msg=part)
    torch.testing.assert_close(result["total"], sum(expected.values()))
    assert {"GS_neighbour_share", "GU_neighbour_share", "GC_neighbour_share"} <= result.keys()


def test_g2cl_loss_default_is_eq_11():
    sat, uav, location, index, distance = gradcheck_inputs(9)
    result = g2cl_loss(sat, uav, location, index, distance)
    shares = {"GS_neighbour_share", "GU_neighbour_share", "GC_neighbour_share"}
    assert set(result) == {"P", "GS", "GU", "GC", "total"} | shares
    eq_11 = result["P"] + result["GS"] + result["GU"] + result["GC"]
    torch.testing.assert_close(result["total"], eq_11)
    alone = g2cl_loss(sat, uav, location, parts=("P",))
    assert set(alone) == {"P", "total"}
    torch.testing.assert_close(alone["total"], result["P"])


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(parts=("P", "LG")), "parts"),
        (dict(parts=()), "parts"),
        (dict(neighbour_index=None), "need neighbour_index"),
        (dict(location=torch.tensor([0, 1, 4])), "0..3"),
        (dict(location=torch.tensor([0.0, 1.0, 2.0])), "integer"),
        (dict(uav=torch.zeros(3, 5)), "one shape"),
        (dict(neighbour_distance_m=torch.zeros(4, 3)), "one shape"),
    ],
)
def test_g2cl_loss_rejects_bad_arguments(change, message):
    arguments = dict(
        sat=torch.eye(3, 4),
        uav=torch.eye(3, 4),
        location=torch.tensor([0, 1, 2]),
        neighbour_index=torch.tensor([[1, 2], [0, 2], [1, 0], [2, 1]]),
        neighbour_distance_m=torch.ones(4, 2),
    )
    arguments.update(change)
    with pytest.raises(ValueError, match=message):
        g2cl_loss(**arguments)
