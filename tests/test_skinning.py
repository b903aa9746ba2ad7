"""Weights and blending against per-vertex loops written out the obvious way."""

import numpy as np
import pytest

from vfa.geometry.skinning import SkinWeights, blend, inverse_square_weights, kabsch_rotations


def random_rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def setup(V=200, K=30, k=6, seed=0):
    rng = np.random.default_rng(seed)
    rest = rng.standard_normal((V, 3))
    index = np.stack([rng.choice(K, k, replace=False) for _ in range(V)])
    dist = rng.random((V, k)) + 0.01
    return rng, rest, index, dist


def test_inverse_square_weights_formula():
    d = np.array([[1.0, 2.0, np.inf], [np.inf, np.inf, np.inf]])
    w = inverse_square_weights(d, eps=0.5)
    raw = np.array([1 / 1.5, 1 / 4.5])
    assert np.allclose(w[0, :2], raw / raw.sum()) and w[0, 2] == 0
    assert np.all(w[1] == 0)
    with pytest.raises(ValueError):
        inverse_square_weights(d, eps=0)


def test_blend_translation_matches_loop_with_dropped_controllers():
    rng, rest, index, dist = setup()
    K = 30
    sw = SkinWeights.from_knn(index, dist, K, eps=1e-4)
    t = rng.standard_normal((K, 3))
    valid = rng.random(K) > 0.3
    out, n_bad = blend(rest, sw, t, valid)
    ref = rest.copy()
    bad = 0
    for v in range(len(rest)):
        w = np.array([1 / (dist[v, j] ** 2 + 1e-4) if valid[index[v, j]] else 0.0 for j in range(index.shape[1])])
        if w.sum() == 0:
            ref[v] += t[valid].mean(0)
            bad += 1
            continue
        ref[v] += (w[:, None] * t[index[v]]).sum(0) / w.sum()
    assert np.allclose(out, ref, rtol=0, atol=1e-12)  # float64 throughout
    assert n_bad == bad
    # a rigid transform of the result, in the same pass
    from scipy.spatial.transform import Rotation

    Rg, tg = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix(), np.array([0.5, -1.0, 2.0])
    moved, n_bad2 = blend(rest, sw, t, valid, transform=(Rg, tg))
    assert np.allclose(moved, ref @ Rg.T + tg, rtol=0, atol=1e-12) and n_bad2 == bad
    # all controllers valid takes the no-renormalisation path: same as the loop with all valid
    out_all, _ = blend(rest, sw, t)
    ref_all = rest + np.stack([(inverse_square_weights(dist[v:v + 1], 1e-4)[0][:, None] * t[index[v]]).sum(0)
                               for v in range(len(rest))])
    assert np.allclose(out_all, ref_all, rtol=0, atol=1e-12)


def test_vertex_with_all_controllers_dropped_is_counted():
    rest = np.zeros((2, 3))
    sw = SkinWeights(np.array([[0, 1], [1, 2]]), np.array([[0.5, 0.5], [0.5, 0.5]]), 3)
    t = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    out, n_bad = blend(rest, sw, t, np.array([False, False, True]))
    assert n_bad == 1
    assert np.allclose(out[0], [3, 0, 0])  # mean of the valid ones
    assert np.allclose(out[1], [3, 0, 0])  # renormalised onto controller 2
    out, n_bad = blend(rest, sw, t, np.zeros(3, bool))
    assert np.allclose(out, rest) and n_bad == 2


def test_blend_rigid_matches_loop_and_reproduces_a_rigid_motion():
    rng, rest, index, dist = setup(seed=1)
    K = 30
    sw = SkinWeights.from_knn(index, dist, K, eps=1e-4)
    c = rng.standard_normal((K, 3))
    R = np.stack([random_rotation(rng) for _ in range(K)])
    t = rng.standard_normal((K, 3))
    valid = rng.random(K) > 0.2
    out, _ = blend(rest, sw, t, valid, rotations=R, centers=c)
    ref = np.empty_like(rest)
    for v in range(len(rest)):
        acc, ws = np.zeros(3), 0.0
        for j, d in zip(index[v], dist[v]):
            if valid[j]:
                w = 1 / (d**2 + 1e-4)
                acc += w * (R[j] @ (rest[v] - c[j]) + c[j] + t[j])
                ws += w
        ref[v] = acc / ws if ws > 0 else rest[v] + t[valid].mean(0)
    # float32 blend of unit-size data under arbitrary rotations: ~1e-6
    assert np.abs(out - ref).max() < 1e-5
    # one global rigid motion applied to every controller moves the vertices rigidly
    Rg, tg = random_rotation(rng), rng.standard_normal(3)
    moved_c = c @ Rg.T + tg
    out, _ = blend(rest, sw, moved_c - c, None, rotations=np.repeat(Rg[None], K, 0), centers=c)
    assert np.abs(out - (rest @ Rg.T + tg)).max() < 1e-5


def test_kabsch_recovers_rotations():
    rng = np.random.default_rng(2)
    K = 40
    rest = rng.standard_normal((K, 3))
    Rg = random_rotation(rng)
    moved = rest @ Rg.T + [0.3, -0.1, 2.0]
    nbr = np.stack([np.argsort(np.linalg.norm(rest - rest[i], axis=1))[:6] for i in range(K)])
    valid = np.ones(K, bool)
    R = kabsch_rotations(rest, moved, nbr, valid)
    assert np.allclose(R, Rg, atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1)
    valid[:] = False
    assert np.allclose(kabsch_rotations(rest, moved, nbr, valid), np.eye(3))


def test_skinweights_validation():
    with pytest.raises(ValueError, match="out of range"):
        SkinWeights(np.array([[0, 5]]), np.array([[0.5, 0.5]]), 3)
    with pytest.raises(ValueError, match="shapes"):
        SkinWeights(np.array([[0, 1]]), np.array([[1.0]]), 3)
    sw = SkinWeights(np.array([[0, 1]]), np.array([[0.5, 0.5]]), 3)
    with pytest.raises(ValueError, match="translations"):
        blend(np.zeros((1, 3)), sw, np.zeros((2, 3)))
