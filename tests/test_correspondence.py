"""Ground-truth flows (vfa.data.correspondence), the supervised flow term and its training path."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vfa.data.correspondence import correspondence_flow, downsample_flow, expression_motion, flip_flow
from vfa.geometry.camera import Camera, grid_to_pixel, look_at, pixel_to_grid
from vfa.training.losses import flow_loss


def _camera(size=24, fov=40.0, eye=(0.0, 0.0, 1.0)):
    R, t = look_at(eye, (0.0, 0.0, 0.0))
    return Camera.from_fov(fov, size, size, R=R, t=t)


def _sphere(radius=0.25, subdivisions=2):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _reference_flow(Vs, Vd, faces, cam, tol):
    """Pixel by pixel with trimesh's own ray caster: the obviously-right version."""
    import trimesh

    md = trimesh.Trimesh(Vd, faces, process=False)
    ms = trimesh.Trimesh(Vs, faces, process=False)
    origins, dirs = cam.rays()
    H, W = cam.height, cam.width
    flow = np.zeros((H, W, 2))
    valid = np.zeros((H, W), bool)
    for p in range(H * W):
        v, u = divmod(p, W)
        flow[v, u] = (u, v)
        loc, _, tri = md.ray.intersects_location(origins[p:p + 1], dirs[p:p + 1], multiple_hits=False)
        if len(tri) == 0:
            continue
        b = trimesh.triangles.points_to_barycentric(Vd[faces[tri]], loc)[0]
        X = b @ Vs[faces[tri[0]]]
        u_s, v_s, z = cam.project(X[None])[0]
        ui, vi = int(np.rint(u_s)), int(np.rint(v_s))
        if not (0 <= ui < W and 0 <= vi < H):
            continue
        q = vi * W + ui
        loc2, _, tri2 = ms.ray.intersects_location(origins[q:q + 1], dirs[q:q + 1], multiple_hits=False)
        if len(tri2) == 0:
            continue
        z_seen = cam.world_to_camera(loc2)[0, 2]
        if abs(z_seen - z) <= tol:
            flow[v, u] = (u_s, v_s)
            valid[v, u] = True
    return pixel_to_grid(flow, W, H), valid


def test_flow_matches_pixel_loop_reference():
    V, faces = _sphere()
    Vd = V + np.array([0.03, -0.02, 0.0])  # the driving frame: moved right and down
    Vd[:, 0] += 0.1 * V[:, 1]  # and sheared, so the flow is not constant
    cam = _camera()
    flow, valid = correspondence_flow(V, Vd, faces, cam, depth_tol_m=0.01)
    ref, ref_valid = _reference_flow(V, Vd, faces, cam, tol=0.01)
    agree = valid == ref_valid
    assert agree.mean() > 0.98  # a pixel or two on the silhouette may round differently
    both = valid & ref_valid
    assert both.sum() > 100
    np.testing.assert_allclose(flow[both], ref[both], atol=1e-4)
    identity = pixel_to_grid(np.stack(np.meshgrid(np.arange(24), np.arange(24)), -1).astype(float), 24, 24)
    np.testing.assert_allclose(flow[~valid], identity[~valid], atol=1e-6)  # samples itself


def test_flow_of_a_translated_plane_is_the_projected_shift():
    import trimesh

    plane = trimesh.creation.box(extents=(0.5, 0.5, 0.01))
    V, faces = np.asarray(plane.vertices, float), np.asarray(plane.faces, np.int64)
    cam = _camera(size=32)
    dx = 0.02
    flow, valid = correspondence_flow(V, V + [dx, 0, 0], faces, cam)
    px = grid_to_pixel(flow, 32, 32)
    v, u = np.mgrid[0:32, 0:32]
    z = 1.0 - 0.005  # the box's front face
    shift = cam.K[0, 0] * dx / z  # the source point is dx to the left of the driving one
    inner = valid.copy()
    inner[:, :2] = inner[:, -2:] = False
    np.testing.assert_allclose(px[inner][:, 0], u[inner] - shift, atol=1e-6)
    np.testing.assert_allclose(px[inner][:, 1], v[inner], atol=1e-6)


def test_occluded_points_are_not_valid():
    """A small square behind a big one in the source, beside it in the driving frame."""
    import trimesh

    front = trimesh.creation.box(extents=(0.4, 0.4, 0.01))
    back = trimesh.creation.box(extents=(0.16, 0.16, 0.01))
    back.apply_translation((0, 0, -0.2))
    nf = len(front.vertices)
    V = np.concatenate([front.vertices, back.vertices])
    faces = np.concatenate([front.faces, back.faces + nf]).astype(np.int64)
    Vd = V.copy()
    Vd[nf:, 0] += 0.35  # the back square slides out from behind
    cam = _camera(size=48, fov=50)
    flow, valid = correspondence_flow(V, Vd, faces, cam)
    from vfa.geometry.render import Renderer
    from vfa.geometry.mesh import Mesh

    r = Renderer(Mesh(vertices=Vd, faces=faces)).render(cam, shading="none")
    on_back = np.isin(r.tri_id, np.arange(len(front.faces), len(faces)))
    on_front = np.isin(r.tri_id, np.arange(len(front.faces)))
    assert on_back.sum() > 20 and not valid[on_back].any()  # hidden in the source
    assert valid[on_front].mean() > 0.95  # the front square is seen in both


def test_flip_flow_commutes_with_warping():
    g = torch.Generator().manual_seed(0)
    src = torch.rand(2, 3, 16, 20, generator=g)
    flow = torch.rand(2, 16, 20, 2, generator=g) * 1.6 - 0.8
    valid = torch.rand(2, 16, 20, generator=g) > 0.5
    warped = F.grid_sample(src, flow, align_corners=False)
    ff, fv = flip_flow(flow, valid)
    warped_flipped = F.grid_sample(src.flip(-1), ff, align_corners=False)
    torch.testing.assert_close(warped_flipped, warped.flip(-1), atol=1e-5, rtol=0)
    assert torch.equal(fv, valid.flip(-1))
    nf, nv = flip_flow(flow.numpy(), valid.numpy())  # numpy path agrees
    np.testing.assert_allclose(nf, ff.numpy())
    np.testing.assert_array_equal(nv, fv.numpy())


def test_downsample_flow_matches_block_loop():
    g = torch.Generator().manual_seed(1)
    flow = torch.randn(2, 8, 8, 2, generator=g)
    valid = torch.rand(2, 8, 8, generator=g) > 0.3
    out, ok = downsample_flow(flow, valid, 2, min_valid=0.5)
    for b in range(2):
        for i in range(2):
            for j in range(2):
                blk = (b, slice(4 * i, 4 * i + 4), slice(4 * j, 4 * j + 4))
                m = valid[blk]
                assert bool(ok[b, i, j]) == bool(m.float().mean() >= 0.5)
                if m.any():
                    torch.testing.assert_close(out[b, i, j], flow[blk][m].mean(0))
    with pytest.raises(ValueError, match="block-averaged"):
        downsample_flow(flow, valid, 3)


def test_flow_loss_is_end_point_error_in_full_resolution_pixels():
    H = W = 16
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    gt_px = np.stack([u, v], -1)
    gt = torch.tensor(pixel_to_grid(gt_px, W, H), dtype=torch.float32)[None]
    valid = torch.ones(1, H, W, dtype=torch.bool)
    pred = torch.tensor(pixel_to_grid(gt_px + [3.0, 4.0], W, H), dtype=torch.float32)[None]
    assert flow_loss([pred], gt, valid).item() == pytest.approx(5.0, abs=1e-4)
    assert flow_loss(gt, gt, valid).item() == pytest.approx(0.0, abs=1e-4)
    # a coarse level of a 3,4 px shift is still 5 px of the full image
    coarse = F.avg_pool2d(pred.permute(0, 3, 1, 2), 4).permute(0, 2, 3, 1)
    assert flow_loss([coarse, pred], gt, valid).item() == pytest.approx(5.0, abs=1e-3)
    # only valid pixels count; no valid pixel gives 0
    part = valid.clone()
    part[:, :, 8:] = False
    wrong = pred.clone()
    wrong[:, :, 8:] += 1.0
    assert flow_loss([wrong], gt, part).item() == pytest.approx(5.0, abs=1e-4)
    assert flow_loss([pred], gt, torch.zeros_like(valid)).item() == 0.0
    # reference loop
    g = torch.Generator().manual_seed(2)
    p = torch.randn(2, H, W, 2, generator=g) * 0.1
    m = torch.rand(2, H, W, generator=g) > 0.4
    ref = np.mean([np.hypot(*((p[b, i, j] - gt[0, i, j]).numpy() * W / 2))
                   for b in range(2) for i in range(H) for j in range(W) if m[b, i, j]])
    assert flow_loss(p, gt.expand(2, -1, -1, -1), m).item() == pytest.approx(ref, rel=1e-5)


def test_dataset_flow_targets_warp_source_onto_driving(tiny_world):
    from vfa.data.datasets import PairDataset

    items = {}
    for flip_p in (0.0, 1.0):
        ds = PairDataset(tiny_world, 64, pairs_per_clip=6, flow_targets=True, flip_p=flip_p,
                         jitter=(0, 0, 0, 0), seed=1)
        items[flip_p] = [ds[k] for k in range(len(ds))]
        for item in items[flip_p]:
            m = item["flow_valid"]
            assert item["flow"].shape == (64, 64, 2) and m.dtype == torch.bool
            assert m.float().mean() > 0.2  # the face covers much of the crop

            def err(flow):
                warped = F.grid_sample(item["source"][None], flow[None], align_corners=False)[0]
                return (warped - item["driving"]).abs()[:3, m].mean()

            unflipped, _ = flip_flow(item["flow"], m)  # the flow of the other mirror image
            e_id = (item["source"] - item["driving"]).abs()[:3, m].mean()
            assert err(item["flow"]) < 0.06  # shading and video coding only (RGB in [-1, 1])
            assert err(item["flow"]) < 0.5 * e_id
            assert err(item["flow"]) < err(unflipped)
    for a, b in zip(items[0.0], items[1.0]):  # the same pairs, mirrored
        torch.testing.assert_close(b["source"], a["source"].flip(-1))
        assert torch.equal(b["flow_valid"], a["flow_valid"].flip(-1))


def test_dataset_flow_targets_follow_a_resized_crop(tiny_world):
    """A 64 px clip read at 32 px: the flow is made with the resized camera and still matches."""
    from vfa.data.datasets import PairDataset

    ds = PairDataset(tiny_world, 32, pairs_per_clip=6, flow_targets=True, flip_p=0.0,
                     jitter=(0, 0, 0, 0), seed=1)
    for k in range(len(ds)):
        item = ds[k]
        m = item["flow_valid"]
        assert item["flow"].shape == (32, 32, 2) and m.float().mean() > 0.2
        warped = F.grid_sample(item["source"][None], item["flow"][None], align_corners=False)[0]
        e_flow = (warped - item["driving"]).abs()[:3, m].mean()
        e_id = (item["source"] - item["driving"]).abs()[:3, m].mean()
        assert e_flow < 0.6 * e_id


def test_target_flow_is_the_items_flow_without_augmentation(tiny_world):
    """PairDataset.target_flow (the benchmarks' access to a pair's flow target) gives the flow an
    unaugmented item of the same pair carries."""
    from vfa.data.datasets import PairDataset

    ds = PairDataset(tiny_world, 32, pairs_per_clip=3, flow_targets=True, augment=False)
    for n in range(len(ds)):
        item = ds[n]
        i, j = (int(v) for v in item["frames"])
        flow, valid, expr = ds.target_flow(int(item["clip"]), i, j)
        np.testing.assert_allclose(flow, item["flow"].numpy(), atol=1e-6)
        np.testing.assert_array_equal(valid, item["flow_valid"].numpy())
        np.testing.assert_allclose(expr, item["flow_expression"].numpy(), atol=1e-6)


def test_dataset_without_ground_truth_gives_no_valid_flow(tmp_path, tiny_world):
    import shutil

    from vfa.data.datasets import PairDataset

    root = tmp_path / "nogt"
    shutil.copytree(tiny_world, root)
    for p in root.glob("*/*/gt/*.npz"):
        p.unlink()
    item = PairDataset(root, 64, pairs_per_clip=1, flow_targets=True)[0]
    assert not item["flow_valid"].any()


def test_trainer_flow_term(tmp_path, tiny_world):
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=2, batch_size=2, lambda_flow=2.0,
                      lambda_vgg=0.0, log_every=1, image_every=0, pairs_per_clip=4)
    res = Trainer(cfg, out_dir=tmp_path / "runs").run()
    logged = [l for l in (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines() if "loss/flow" in l]
    assert logged and float(json.loads(logged[-1])["loss/flow"]) > 0
    tr = Trainer(cfg.replace(steady_pairs=0.5, steady_max_turn_deg=5.0, steps=1), out_dir=tmp_path / "runs")
    tr.run()  # steadied pairs train too, with the options handed to the dataset
    assert tr.dataset.steady_pairs == 0.5 and tr.dataset.steady_max_turn == pytest.approx(np.radians(5))
    with pytest.raises(InputError, match="lambda_flow"):
        TrainConfig.of(lambda_flow=-1.0).validate()
    with pytest.raises(InputError, match="rec_depth_weight"):
        TrainConfig.of(rec_depth_weight=-1.0).validate()
    with pytest.raises(InputError, match="flow_motion_weight"):
        TrainConfig.of(flow_motion_weight=-1.0).validate()


def test_trainer_flow_term_needs_ground_truth(tmp_path):
    from vfa.data.datasets import FixedPairDataset
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    x = torch.zeros(4, 64, 64)
    cfg = TrainConfig.of(model="tiny-64", steps=1, batch_size=1, lambda_flow=1.0, lambda_vgg=0.0,
                      image_every=0)
    with pytest.raises(InputError, match="ground-truth flows"):
        Trainer(cfg, out_dir=tmp_path, dataset=FixedPairDataset(x, x, length=1)).run()





def test_flow_loss_motion_weight_matches_weighted_loop():
    from vfa.animation.layers import identity_grid

    H = W = 8
    g = torch.Generator().manual_seed(3)
    gt = identity_grid(H, W) + torch.randn(1, H, W, 2, generator=g) * 0.2
    pred = gt + torch.randn(1, H, W, 2, generator=g) * 0.1
    m = torch.rand(1, H, W, generator=g) > 0.3
    num = den = 0.0
    for i in range(H):
        for j in range(W):
            if m[0, i, j]:
                w = 1 + 3.0 * float(((gt[0, i, j] - identity_grid(H, W)[0, i, j]) * W / 2).norm())
                num += w * float(((pred[0, i, j] - gt[0, i, j]) * W / 2).norm())
                den += w
    assert flow_loss(pred, gt, m, motion_weight=3.0).item() == pytest.approx(num / den, rel=1e-5)
    # moving pixels count more: an error only where nothing moves weighs less than unweighted
    still = gt.clone()
    still[0, :4] = identity_grid(H, W)[0, :4]
    err = still.clone()
    err[0, :4] += 0.1
    full = torch.ones(1, H, W, dtype=torch.bool)
    assert flow_loss(err, still, full, motion_weight=3.0) < flow_loss(err, still, full)


def _reference_expression_motion(Vs, Vd, pose_s, pose_d, faces, cam):
    """Pixel by pixel with trimesh's ray caster and 4x4 pose matrices: the obviously-right version."""
    import trimesh

    from vfa.synthetic.expressions import pose_matrix

    md = trimesh.Trimesh(Vd, faces, process=False)
    origins, dirs = cam.rays()
    moved = pose_matrix(pose_d) @ np.linalg.inv(pose_matrix(pose_s))
    out = np.zeros(cam.height * cam.width)
    for p in range(len(out)):
        loc, _, tri = md.ray.intersects_location(origins[p:p + 1], dirs[p:p + 1], multiple_hits=False)
        if len(tri) == 0:
            continue
        b = trimesh.triangles.points_to_barycentric(Vd[faces[tri]], loc)[0]
        Xs = moved @ np.append(b @ Vs[faces[tri[0]]], 1.0)
        out[p] = np.linalg.norm(cam.project(loc[0])[:2] - cam.project(Xs[:3])[:2])
    return out.reshape(cam.height, cam.width)


def test_expression_motion_matches_pixel_loop_and_ignores_the_head():
    from vfa.synthetic.expressions import apply_pose

    V, faces = _sphere()
    cam = _camera(size=20)
    bump = V.copy()
    bump[:, 2] += 0.04 * np.exp(-((V[:, 0] - 0.1) ** 2 + V[:, 1] ** 2) / 0.01)  # an "expression"
    bump[:, 1] += 0.03 * (V[:, 0] > 0)
    ps, pd = np.array([5.0, -3.0, 2.0, 0.01, 0.0, -0.02]), np.array([-8.0, 4.0, -1.0, -0.02, 0.01, 0.03])
    Vs, Vd = apply_pose(V, ps), apply_pose(bump, pd)
    got = expression_motion(Vs, Vd, ps, pd, faces, cam)
    ref = _reference_expression_motion(Vs, Vd, ps, pd, faces, cam)
    assert got.shape == (20, 20) and got.dtype == np.float32
    hit = ref > 0
    assert hit.sum() > 100 and np.array_equal(got > 0, hit)
    np.testing.assert_allclose(got[hit], ref[hit], atol=1e-4)
    assert got.max() > 1.0  # the bump moves points by pixels
    # head motion alone is no expression motion, though the flow moves by pixels
    still = expression_motion(Vs, apply_pose(V, pd), ps, pd, faces, cam)
    flow, valid = correspondence_flow(Vs, apply_pose(V, pd), faces, cam)
    shift = np.linalg.norm(grid_to_pixel(flow, 20, 20) - np.stack(np.mgrid[0:20, 0:20][::-1], -1), axis=-1)
    assert shift[valid].mean() > 1.0 and still.max() < 1e-4
    # with one pose throughout, it is the flow's own displacement where the flow is defined
    Vs0, Vd0 = apply_pose(V, ps), apply_pose(bump, ps)
    flow, valid = correspondence_flow(Vs0, Vd0, faces, cam)
    shift = np.linalg.norm(grid_to_pixel(flow, 20, 20) - np.stack(np.mgrid[0:20, 0:20][::-1], -1), axis=-1)
    np.testing.assert_allclose(expression_motion(Vs0, Vd0, ps, ps, faces, cam)[valid], shift[valid], atol=1e-3)


def test_flow_loss_expression_weight_matches_weighted_loop():
    from vfa.animation.layers import identity_grid

    H = W = 8
    g = torch.Generator().manual_seed(4)
    gt = identity_grid(H, W) + torch.randn(1, H, W, 2, generator=g) * 0.2
    pred = gt + torch.randn(1, H, W, 2, generator=g) * 0.1
    expr = torch.rand(1, H, W, generator=g) * 5
    m = torch.ones(1, H, W, dtype=torch.bool)
    num = den = 0.0
    for i in range(H):
        for j in range(W):
            w = 1 + 2.0 * float(expr[0, i, j])
            num += w * float(((pred[0, i, j] - gt[0, i, j]) * W / 2).norm())
            den += w
    assert flow_loss(pred, gt, m, expression=expr, expression_weight=2.0).item() == pytest.approx(num / den, rel=1e-5)
    # at a coarse level the motion is block-averaged like the flow
    coarse_gt, _ = downsample_flow(gt, m, 4)
    coarse = coarse_gt + 0.05
    e4 = F.avg_pool2d(expr[:, None], 2)[:, 0]
    epe = ((coarse - coarse_gt) * W / 2).norm(dim=-1)
    want = ((epe * (1 + 2.0 * e4)).sum() / (1 + 2.0 * e4).sum()).item()
    assert flow_loss([coarse], gt, m, expression=expr, expression_weight=2.0).item() == pytest.approx(want, rel=1e-5)
    # both weights add; the weight needs the motion
    both = flow_loss(pred, gt, m, motion_weight=1.0, expression=expr, expression_weight=2.0)
    assert both.item() != pytest.approx(flow_loss(pred, gt, m, expression=expr, expression_weight=2.0).item())
    with pytest.raises(ValueError, match="expression motion"):
        flow_loss(pred, gt, m, expression_weight=1.0)


def test_dataset_expression_motion_targets(tiny_world, tmp_path):
    """Each pair's expression motion: where the face is, below the full motion, mirrored with a flip."""
    import shutil

    from vfa.data.correspondence import ClipFlows
    from vfa.data.datasets import PairDataset

    items = {}
    for flip_p in (0.0, 1.0):
        ds = PairDataset(tiny_world, 64, pairs_per_clip=6, flow_targets=True, flip_p=flip_p,
                         jitter=(0, 0, 0, 0), seed=1)
        items[flip_p] = [ds[k] for k in range(len(ds))]
    for a, b in zip(items[0.0], items[1.0]):
        e = a["flow_expression"]
        assert e.shape == (64, 64) and e.dtype == torch.float32
        assert torch.equal(b["flow_expression"], e.flip(-1))
        assert (e[~a["flow_valid"]] >= 0).all()
    moving = [it for it in items[0.0] if it["flow_expression"].max() > 0.2]
    assert moving  # the talking clip's mouth moves
    # the face's expression motion is a part of its motion: the head turns and moves in this clip
    gt = next(tiny_world.glob("*/*/gt/*.npz"))
    flows = ClipFlows(gt, (64, 64), 64)
    flow, valid = flows(0, 7)
    shift = np.linalg.norm(grid_to_pixel(flow, 64, 64) - np.stack(np.mgrid[0:64, 0:64][::-1], -1), axis=-1)
    assert flows.expression(0, 7)[valid].mean() < 0.5 * shift[valid].mean()
    # without a pose in the ground truth: zeros, no error
    root = tmp_path / "nopose"
    shutil.copytree(tiny_world, root)
    for p in root.glob("*/*/gt/*.npz"):
        with np.load(p) as g:
            kept = {k: g[k] for k in g.files if k != "pose"}
        np.savez(p, **kept)
    item = PairDataset(root, 64, pairs_per_clip=1, flow_targets=True)[0]
    assert item["flow_valid"].any() and not item["flow_expression"].any()


def test_trainer_flow_expression_weight(tmp_path, tiny_world):
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    for stage in ("generator",):
        cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=1, batch_size=2, lambda_flow=2.0,
                             flow_expression_weight=3.0, lambda_vgg=0.0, log_every=1, image_every=0,
                             pairs_per_clip=4, stage=stage)
        res = Trainer(cfg, out_dir=tmp_path / "runs").run()
        logged = [l for l in (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines() if "loss/flow" in l]
        assert logged and float(json.loads(logged[-1])["loss/flow"]) > 0
    with pytest.raises(InputError, match="flow_expression_weight"):
        TrainConfig.of(flow_expression_weight=-1.0).validate()


def _face_landmarks_px(size: int) -> np.ndarray:
    """A real face's MediaPipe mesh ``(468, 3)`` placed in a ``size`` px frame (z scaled alike)."""
    from vfa.synthetic.template import photo_landmarks

    lm = np.array(photo_landmarks("astronaut")[:468], np.float64)
    lo, hi = lm[:, :2].min(0), lm[:, :2].max(0)
    s = 0.7 * size / float((hi - lo).max())
    return np.concatenate([(lm[:, :2] - (lo + hi) / 2) * s + size / 2, lm[:, 2:] * s], axis=1)


def test_landmark_flows_of_a_moved_face_are_its_motion(tmp_path):
    """Driving = source shifted by (3, -2) px: every valid pixel's flow points 3 px left, 2 down;
    a jaw drop moves the chin's pixels, not the forehead's."""
    from vfa.data.correspondence import LandmarkFlows
    from vfa.data.layout import nominal_K

    S = 64
    src = _face_landmarks_px(S)
    drv = src + np.array([3.0, -2.0, 0.0])
    path = tmp_path / "lm.npz"
    np.savez(path, landmarks=np.stack([src, drv]).astype(np.float32))
    K = nominal_K(S, S)
    flows = LandmarkFlows(path, K, (S, S), S)
    flow, valid = flows(0, 1)
    assert flow.shape == (S, S, 2) and valid.mean() > 0.2
    v, u = np.nonzero(valid)
    got = grid_to_pixel(flow[v, u].astype(np.float64), S, S)
    np.testing.assert_allclose(got, np.stack([u - 3.0, v + 2.0], axis=1), atol=2e-3)
    assert np.abs(flows.expression(0, 1)).max() == 0
    # the same at half the resolution: the camera is resized with the frames
    flow2, valid2 = LandmarkFlows(path, K, (S, S), S // 2)(0, 1)
    v, u = np.nonzero(valid2)
    np.testing.assert_allclose(grid_to_pixel(flow2[v, u].astype(np.float64), S // 2, S // 2),
                               np.stack([u - 1.5, v + 1.0], axis=1), atol=2e-3)
    # a jaw drop: points below the mouth move, the forehead does not
    jaw = src.copy()
    chin = src[:, 1] > src[13, 1] + 2  # below the upper lip (landmark 13)
    jaw[chin, 1] += 4.0
    np.savez(path, landmarks=np.stack([src, jaw]).astype(np.float32))
    flow, valid = LandmarkFlows(path, K, (S, S), S)(0, 1)
    v, u = np.nonzero(valid)
    motion = np.linalg.norm(grid_to_pixel(flow[v, u].astype(np.float64), S, S) - np.stack([u, v], 1), axis=1)
    assert np.median(motion[v > src[152, 1] - 4]) > 3.5  # near the chin (landmark 152)
    assert np.median(motion[v < src[6, 1]]) < 1e-3  # above the nose bridge (landmark 6)


def test_landmark_flows_refuse_a_bad_file(tmp_path):
    from vfa.data.correspondence import LandmarkFlows

    np.savez(tmp_path / "bad.npz", landmarks=np.zeros((2, 100, 3), np.float32))
    with pytest.raises(ValueError, match=r"bad.npz: landmarks should be \(T, 468, 3\)"):
        LandmarkFlows(tmp_path / "bad.npz", np.eye(3), (64, 64), 64)
    np.savez(tmp_path / "other.npz", points=np.zeros((2, 468, 3), np.float32))
    with pytest.raises(ValueError, match="other.npz: no 'landmarks' array"):
        LandmarkFlows(tmp_path / "other.npz", np.eye(3), (64, 64), 64)
