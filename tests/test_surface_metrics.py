"""Surface-quality measures (vfa.evaluation.surface) against slow per-vertex references."""

import numpy as np
import trimesh

from vfa.evaluation.surface import frame_errors, jitter, roughness, surface_report, umbrella_operator


def _slow_umbrella(V, F):
    nb = [set() for _ in range(len(V))]
    for a, b, c in F:
        for i, j in ((a, b), (b, c), (c, a)):
            nb[i].add(j)
            nb[j].add(i)
    return np.array([V[i] - V[list(n)].mean(0) if n else np.zeros(3) for i, n in enumerate(nb)])


def test_umbrella_roughness_and_jitter_against_loops():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    V = np.concatenate([V, [[1.0, 1.0, 1.0]]])  # an isolated vertex: zero row
    L = umbrella_operator(F, len(V))
    assert np.allclose(L @ V, _slow_umbrella(V, F))
    rng = np.random.default_rng(0)
    T = np.stack([V * (1 + 0.1 * k) for k in range(5)])
    P = T + rng.normal(size=T.shape) * 1e-3
    r = roughness(P, T, L)
    slow = [np.linalg.norm(_slow_umbrella(P[t], F) - _slow_umbrella(T[t], F), axis=1).mean() for t in range(5)]
    assert np.allclose(r, slow)
    # a translation of the whole frame adds no roughness (L of a constant is zero)
    assert np.allclose(roughness(T + 0.05, T, L), 0)
    j = jitter(P)
    assert np.isnan(j[0]) and np.isnan(j[-1])
    assert np.isclose(j[2], np.linalg.norm(P[3] - 2 * P[2] + P[1], axis=1).mean())
    assert np.allclose(jitter(T)[1:-1], 0, atol=1e-15)  # linear in time
    assert np.allclose(frame_errors(P, T), np.linalg.norm(P - T, axis=-1).mean(1))
    rep = surface_report(P, T, F, np.arange(10), window=2)
    assert np.isclose(rep["error"]["first"], 1e3 * frame_errors(P[:2], T[:2], np.arange(10)).mean())


def test_aligned_errors_ignore_rigid_motion():
    from scipy.spatial.transform import Rotation

    from vfa.evaluation.surface import aligned_errors

    rng = np.random.default_rng(1)
    T = rng.normal(size=(3, 50, 3)) * 0.05
    R = Rotation.from_rotvec([0.1, 0.2, 0.0]).as_matrix()
    assert np.allclose(aligned_errors(T @ R.T + 0.01, T), 0, atol=1e-12)
    bumped = T.copy()
    bumped[:, 0] += 0.01
    assert (aligned_errors(bumped, T) > 0).all()
