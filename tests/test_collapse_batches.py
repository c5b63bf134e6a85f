"""Collapse's batched paths give the very numbers of the one-at-a-time code they replaced
(the town's collapse layers stayed byte-identical): parent-space tracks of many falls at once,
the hemisphere of quaternion tracks, trimming trailing rest frames, the rotation of many
fragment transforms, and the "nothing under it" test of lying fragments."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ruinkit_collapse import author, core
from ruinkit_collapse import _rotation_quats


def _track(rng, k, turn=0.3):
    """A tumbling fall: positions (k, 3), rotations (k, 4) wxyz, hemisphere left as it comes."""
    rv = np.cumsum(rng.normal(0.0, turn, (k, 3)), axis=0)
    q = Rotation.from_rotvec(rv).as_quat()[:, [3, 0, 1, 2]]
    q[rng.random(k) < 0.5] *= -1.0  # random signs: the hemisphere has work to do
    return np.cumsum(rng.normal(0.0, 0.1, (k, 3)), axis=0), q


def _parent(rng):
    """A parent's world -> parent map: rotation and uniform scale."""
    return Rotation.random(random_state=rng.integers(1 << 30)).as_matrix() * rng.uniform(0.5, 2.0)


def _one_track(parent_inv, pos, quat, origin):
    """The per-track code the batch replaced (kept here as the reference)."""
    disp = (pos - (pos[0] if origin is None else origin)) @ parent_inv.T
    a = np.linalg.inv(parent_inv)
    r = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix()
    local = parent_inv[None] @ r @ a[None]
    u, _, vt = np.linalg.svd(local)
    rq = Rotation.from_matrix(u @ vt).as_quat()[:, [3, 0, 1, 2]]
    for k in range(1, len(rq)):
        if rq[k] @ rq[k - 1] < 0:
            rq[k] = -rq[k]
    return disp, rq


def test_parent_space_of_many_falls_is_bitwise_that_of_each_alone(monkeypatch):
    rng = np.random.default_rng(3)
    parents = [_parent(rng) for _ in range(4)] + [np.eye(3)]
    tracks = []
    for n in range(60):
        pos, quat = _track(rng, int(rng.integers(1, 120)), turn=float(rng.choice([0.05, 0.5, 2.0])))
        origin = None if n % 7 == 0 else rng.normal(size=3)
        tracks.append((parents[n % len(parents)], pos, quat, origin))
    monkeypatch.setattr(author, "BATCH_FRAMES", 500)  # several batches, and tracks split across none
    got = author.to_parent_space_many(tracks)
    assert len(got) == len(tracks)
    for (p, pos, quat, origin), (d, q) in zip(tracks, got):
        d0, q0 = _one_track(p, pos, quat, origin)
        assert d.tobytes() == d0.tobytes()
        assert q.tobytes() == q0.tobytes()
    d, q = author.to_parent_space(*tracks[5])
    assert q.tobytes() == _one_track(*tracks[5])[1].tobytes()


def test_hemisphere_is_the_loop_it_replaced_even_at_right_angles():
    rng = np.random.default_rng(4)

    def loop(q):
        q = np.array(q, float)
        for k in range(1, len(q)):
            if q[k] @ q[k - 1] < 0:
                q[k] = -q[k]
        return q

    cases = [_track(rng, 200, turn)[1] for turn in (0.1, 1.0, 3.0)]
    # exact right angles between samples (dot 0: the loop keeps the sign) and near them
    square = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, -1.0, 0], [-1.0, 0, 0, 0], [0, 0, 0, 1.0]])
    cases += [square, np.vstack([-square, square[::-1]]), square + rng.normal(0.0, 1e-12, square.shape),
              np.zeros((0, 4)), square[:1]]
    for q in cases:
        got = author.hemisphere(q)
        assert got.tobytes() == loop(q).tobytes()
        assert (np.einsum("ij,ij->i", got[1:], got[:-1]) >= 0).all()


def test_trim_keeps_up_to_the_first_trailing_rest_frame():
    def loop(disp, quat, tol):
        k = len(disp)
        last_d, last_q = disp[-1], quat[-1]
        while k > 1 and np.abs(disp[k - 2] - last_d).max() <= tol and np.abs(quat[k - 2] - last_q).max() <= 1e-6:
            k -= 1
        return k

    rng = np.random.default_rng(5)
    for _ in range(200):
        k = int(rng.integers(1, 40))
        disp, quat = _track(rng, k)
        rest = int(rng.integers(0, k))  # the last ``rest`` frames at rest, some within tolerance
        disp[k - rest:] = disp[-1] + rng.choice([0.0, 5e-7, 2e-6], size=(rest, 1))
        quat[k - rest:] = quat[-1] + rng.choice([0.0, 5e-7, 2e-6], size=(rest, 1))
        assert author.trim(disp, quat, 1e-6) == loop(disp, quat, 1e-6)


def test_rotations_of_many_transforms_are_those_of_each_alone():
    rng = np.random.default_rng(6)
    world = np.zeros((50, 4, 4))
    for k in range(50):
        world[k, :3, :3] = (_parent(rng) * (-1.0 if k % 5 == 0 else 1.0)).T  # some mirrored
        world[k, 3] = [*rng.normal(size=3), 1.0]
    got = _rotation_quats(world)
    for k in range(50):
        a = world[k, :3, :3].T
        u, _, vt = np.linalg.svd(a)
        r = u @ vt
        if np.linalg.det(r) < 0:
            r = -r
        q = Rotation.from_matrix(r).as_quat()
        assert got[k].tobytes() == np.array([q[3], q[0], q[1], q[2]]).tobytes()
    assert _rotation_quats(np.zeros((0, 4, 4))).shape == (0, 4)


def test_unsupported_lying_fragments_as_one_at_a_time():
    """A pile of boxes: which lying ones have nothing under them, by the batched test and by
    the per-fragment loop it replaced."""
    rng = np.random.default_rng(7)
    n = 300
    shapes = [np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)])
              for a, b, c in rng.uniform(0.05, 0.4, (n, 3))]
    pos = rng.uniform([0, 0, 0], [6, 6, 4], (n, 3))
    rot = Rotation.random(n, random_state=8).as_matrix()
    radius = np.array([float(np.sqrt((q ** 2).sum(1).max())) for q in shapes])
    up = np.array([0.0, 0.0, 1.0])
    ground = np.zeros(n)
    lying = rng.random(n) < 0.6
    solid = lying | (rng.random(n) < 0.3)

    want = np.zeros(n, bool)
    idx, other = np.nonzero(lying)[0], np.nonzero(solid)[0]
    hits = cKDTree(pos[other]).query_ball_point(pos[idx], radius[idx] + radius.max())
    h_up = pos @ up
    for i, h in zip(idx, hits):
        j = other[np.asarray(h, np.int64)]
        j = j[j != i]
        if len(j) and ((np.linalg.norm(pos[j] - pos[i], axis=1) <= radius[i] + radius[j])
                       & (h_up[j] <= h_up[i] + 0.25 * radius[i])).any():
            continue
        if float(((shapes[i] @ rot[i].T) @ up).min() + h_up[i]) > ground[i] + 0.05:
            want[i] = True
    got = core._unsupported(lying, solid, shapes, pos, rot, radius, up, ground, 0.05)
    assert want.any() and (lying & ~want).any()  # the scene has both answers
    assert (got == want).all()
