"""The scenes' interactions leave different tactile signatures.

The real toy is irregular: its left and right grasps touch different surfaces. In the
simulation the hard body is therefore not rotationally symmetric (conf/scene/hardness.yaml:
``flat_x``, ``lean_x``), so the left and right grasps, which are 180 deg apart about the
vertical axis, must be told apart from the final fingertip forces alone, while the forces still
vary within an interaction with where the grasp lands.
"""
import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from sim.demonstrator import demonstrate

PER_INTERACTION = 4


def _demos(world, label, n):
    out, seed = [], 1000 * label
    while len(out) < n:
        demo, failure, _ = demonstrate(world, label, seed, "zero")
        seed += 1
        if demo is not None:
            out.append(demo)
        assert seed < 1000 * label + 3 * n + 5, f"interaction {label} fails too often: {failure}"
    return out


def _finals(scene_world, scene: str, n_interactions: int, per: int):
    """(final tactile states (N, 15) [mN], labels (N,)) of ``per`` demos per interaction."""
    with scene_world(scene) as world:
        demos = [d for label in range(n_interactions) for d in _demos(world, label, per)]
    return (np.array([d.arrays["tactile"][-1] for d in demos]),
            np.array([d.label for d in demos]))


@pytest.fixture(scope="module")
def finals(scene_world):
    """hardness: (final tactile states (N, 15) [mN], labels (N,))."""
    return _finals(scene_world, "hardness", 3, PER_INTERACTION)


def _loo_nearest_centroid(X, y) -> float:
    Z = (X - X.mean(0)) / (X.std(0) + 1e-9)       # every channel standardised
    classes = np.unique(y)
    hits = 0
    for i in range(len(y)):
        rest = np.arange(len(y)) != i
        cents = np.array([Z[rest & (y == c)].mean(0) for c in classes])
        hits += classes[np.argmin(((cents - Z[i]) ** 2).sum(1))] == y[i]
    return hits / len(y)


def test_three_interactions_are_separable_by_touch(finals):
    X, y = finals
    acc = _loo_nearest_centroid(X, y)
    print("LOO nearest-centroid accuracy, three interactions:", acc)
    assert acc >= 0.9


def test_left_and_right_grasps_feel_different(finals):
    X, y = finals
    m = y < 2
    acc = _loo_nearest_centroid(X[m], y[m])
    print("LOO nearest-centroid accuracy, left_hard vs right_hard:", acc)
    assert acc >= 0.9


def test_forces_still_vary_within_an_interaction(finals):
    X, y = finals
    F = np.linalg.norm(X.reshape(len(X), 5, 3), axis=2) / 1000.0       # N per fingertip
    for label in (0, 1):
        assert F[y == label].std(0).max() > 0.3, F[y == label]
    hard = F[y < 2].mean()
    soft = F[y == 2][:, :3].mean()
    assert hard > 1.5 * soft, (hard, soft)


# ---- multi_object: eight grasps of four objects of different shape, size and compliance ------
MULTI_PER_INTERACTION = 6


@pytest.fixture(scope="module")
def multi_finals(scene_world):
    """multi_object: (final tactile states (N, 15) [mN], labels (N,)), zero sensor noise."""
    return _finals(scene_world, "multi_object", 8, MULTI_PER_INTERACTION)


@pytest.mark.slow
def test_multi_object_grasps_are_separable_by_touch(multi_finals):
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.model_selection import LeaveOneOut, cross_val_score
    X, y = multi_finals
    nc = _loo_nearest_centroid(X, y)
    lda = cross_val_score(LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto"), X, y,
                          cv=LeaveOneOut()).mean()
    print("LOO accuracy, eight multi_object grasps: nearest centroid", nc, "LDA", lda)
    assert lda >= 0.85 and nc >= 0.75
    F = np.linalg.norm(X.reshape(len(X), 5, 3), axis=2) / 1000.0       # N per fingertip
    three = np.isin(y, [1, 3, 5, 7])
    assert (F[three][:, 3:] < 0.05).all(), F[three]
    assert (F[~three] > 0.15).all(), F[~three]
    assert F.max() < 40.0, F.max()      # no contact spikes (penetration)
