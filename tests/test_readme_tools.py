"""The README's measuring tools: scripts/retarget_table.py, benchmarks/demo_roughness.py, the read-outs of
benchmarks/motion_latent.py,
scripts/pretrain_encoder.py."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script, *args):
    return subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], capture_output=True, text=True)


def _benchmark(name):
    """``benchmarks/<name>.py`` as a module."""
    import importlib

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def _benchmark_script(name):
    """``scripts/<name>.py`` as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _method(mean, p95, lip=None, blink=(1.5, 0.3), depth=None, ratio=None):
    m = {"all": {"mean_mm": mean, "p95_mm": p95}, "eyelids_blink": {"mean_mm": blink[0], "transfer": blink[1]}}
    if lip is not None:
        m["upper_lip_open"] = {"mean_mm": lip}
    if depth is not None:
        m["peak_depth_motion_mm"] = {"pred": depth[0], "truth": depth[1]}
    if ratio is not None:
        m["head_size_ratio"] = ratio
        m["peak_depth_motion_mm"]["truth_size_scaled"] = depth[1] * ratio
    return m


def test_retarget_table_prints_each_avatars_still_and_moving_rows(tmp_path):
    report = {"avatars": {"remeshed": {
        "network": _method(1.976, 4.414, lip=3.71, blink=(1.57, 0.304)),
        "rest": _method(2.64, 8.0, lip=2.68, blink=(2.24, 0.0)),
        "with_pose": {"network": _method(5.19, 10.2, blink=(0, 0.33), depth=(34.21, 34.4), ratio=1.031),
                      "rest": _method(29.8, 39.2, blink=(0, 0.0), depth=(0.0, 34.4))},
    }}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(report))
    r = _run("scripts/retarget_table.py", path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[1] == ("remeshed STILL | network: 1.98/4.41 lip 3.71 blink 1.57(0.30) | "
                        "rest: 2.64/8.00 lip 2.68 blink 2.24(0.00)")
    assert lines[2] == ("remeshed POSE  | network: 5.19/10.20 depth 34.2/34.4 (x1.031: 35.5) blink(0.33) | "
                        "rest: 29.80/39.20 depth 0.0/34.4 blink(0.00)")


def test_retarget_table_refuses_a_file_that_is_not_a_report(tmp_path):
    bad = tmp_path / "notes.json"
    bad.write_text('{"something": 1}')
    r = _run("scripts/retarget_table.py", bad)
    assert r.returncode != 0
    assert r.stderr.strip().splitlines() == [f"{bad}: not a retarget_eval report ('avatars')"]


def test_demo_roughness_normals_turn_with_the_head_and_not_once_it_is_removed(tmp_path):
    """A mesh turned rigidly by 30 degrees about y: each normal n is off by the angle between R n
    and n (a loop over the faces gives the area-weighted normals), 0 once the head's motion is
    removed; its roughness and non-rigid motion are 0."""
    import trimesh

    rest = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    v, f = np.asarray(rest.vertices), np.asarray(rest.faces)
    avatar = tmp_path / "avatar.obj"
    rest.export(avatar)
    a = np.radians(30.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    out = tmp_path / "out"
    out.mkdir()
    np.savez(out / "animation.npz", positions=np.stack([v, v @ R.T]).astype(np.float32), faces=f,
             fps=10.0, rest=v.astype(np.float32))
    (out / "summary.json").write_text(json.dumps({"avatar": str(avatar), "avatar_frame": {"metres_per_unit": 1.0}}))
    m = _benchmark("demo_roughness").measure(out)
    assert m["normal_deg"].shape == (2, len(v))
    np.testing.assert_allclose(m["normal_deg"][0], 0, atol=1e-3)
    n0 = np.zeros_like(v)
    for tri in f:  # area-weighted: the cross product's length is twice the area
        n0[tri] += np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    expected = np.degrees(np.arccos(np.clip(((n0 @ R.T) * n0).sum(1), -1, 1)))
    assert expected.max() > 29.9 and expected.min() < 1.0  # the equator turns by 30, the poles not
    np.testing.assert_allclose(m["normal_deg"][1], expected, atol=1e-3)
    np.testing.assert_allclose(m["normal_aligned_deg"], 0, atol=1e-3)
    np.testing.assert_allclose(m["roughness_mm"], 0, atol=1e-3)
    np.testing.assert_allclose(m["nonrigid_mm"], 0, atol=1e-3)


def test_expression_visibility_correlations_match_numpy_and_flag_constant_codes():
    ev = _benchmark("expression_visibility")
    rng = np.random.default_rng(0)
    pred, truth = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    truth[:, 2] = 0.5  # an expression that never changes: no correlation to speak of
    c = ev.correlations(pred, truth)
    for i in range(2):
        assert np.isclose(c[i], np.corrcoef(pred[:, i], truth[:, i])[0, 1])
    assert np.isnan(c[2])
    import torch
    assert ev.reader(128, 9)(torch.zeros(2, 3, 128, 128)).shape == (2, 9)


def test_expression_visibility_refuses_a_folder_without_clips(tmp_path):
    r = _run("benchmarks/expression_visibility.py", "--data", tmp_path, "--steps", 1)
    assert r.returncode != 0
    assert r.stderr.strip().splitlines() == [f"expression_visibility: no clips with ground truth under {tmp_path}/train"]


def test_ridge_readout_against_least_squares():
    """motion_latent's ridge read-out: with a tiny penalty it is ordinary least squares (its
    predictions correlate with numpy's lstsq fit's at 1), a code that is a linear function of the
    features reads at ~1 on held-out rows, one independent of them at ~0."""
    ridge = _benchmark("motion_latent").ridge_correlations
    rng = np.random.default_rng(0)
    X = rng.standard_normal((600, 8)) * [1, 2, 3, 4, 5, 6, 7, 8] + 3
    Y = np.c_[X @ rng.standard_normal(8) + 0.01 * rng.standard_normal(600), rng.standard_normal(600)]
    tr, te = ridge(X[:400], Y[:400], X[400:], Y[400:], lam=1e-9)
    assert te[0] > 0.999 and abs(te[1]) < 0.2 and tr[0] > 0.999
    # the training correlation of the second column is that of the least-squares fit
    A = np.c_[X[:400], np.ones(400)]
    fit = A @ np.linalg.lstsq(A, Y[:400, 1], rcond=None)[0]
    assert np.isclose(tr[1], np.corrcoef(fit, Y[:400, 1])[0, 1], atol=1e-6)
    # a constant column has no correlation
    assert np.isnan(ridge(X[:400], np.ones((400, 1)), X[400:], np.ones((200, 1)), 1.0)[1][0])


def test_pretrain_encoder_trains_the_encoder_only(tmp_path, tiny_world):
    """scripts/pretrain_encoder.py: a few steps change the encoder, leave every other weight as it
    was, and write a model `vfa train --init` loads; a world without motion codes and an output
    that is not .safetensors are refused with one line."""
    import torch

    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import load_pretrained, save_model

    init = save_model(RGBDAnimator("tiny-64"), tmp_path / "init.safetensors")
    out = tmp_path / "enc.safetensors"
    script = _benchmark_script("pretrain_encoder")
    assert script.main(["--init", str(init), "--data", str(tiny_world), "--out", str(out), "--steps", "3",
                        "--batch", "2"]) == 0
    a, b = load_pretrained(init).state_dict(), load_pretrained(out).state_dict()
    moved = {k for k in a if not torch.equal(a[k], b[k])}
    assert moved and all(k.startswith("encoder.") for k in moved)
    assert any(k.startswith("encoder.net_app") for k in moved) and any(k.startswith("encoder.fc") for k in moved)
    # --reader: a motion reader is added and trained alone; every other weight is the init's
    out_r = tmp_path / "reader.safetensors"
    assert script.main(["--init", str(init), "--data", str(tiny_world), "--out", str(out_r), "--steps", "3",
                        "--batch", "4", "--reader", "8,8,16"]) == 0
    r = load_pretrained(out_r)
    assert r.config.motion_reader == (8, 8, 16)
    c = r.state_dict()
    assert all(torch.equal(a[k], c[k]) for k in a)
    assert any(k.startswith("encoder.reader.") and not torch.equal(c[k], torch.zeros_like(c[k])) for k in c
               if k.startswith("encoder.reader.out"))
    assert script.main(["--init", str(init), "--data", str(tiny_world), "--out", str(out_r), "--reader", "8,x"]) == 2
    # refusals
    r = _run("scripts/pretrain_encoder.py", "--init", init, "--data", tiny_world, "--out", tmp_path / "x.pt")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"pretrain_encoder: {tmp_path / 'x.pt'}: the output should be a .safetensors file"]
    assert not (tmp_path / "x.pt").exists()
    import shutil

    bare = tmp_path / "no_codes"
    shutil.copytree(tiny_world, bare)
    for gt in bare.rglob("gt"):
        shutil.rmtree(gt)
    r = _run("scripts/pretrain_encoder.py", "--init", init, "--data", bare, "--out", tmp_path / "y.safetensors")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"pretrain_encoder: {bare}: no ground-truth motion codes (gt/<clip>.npz): not a synthetic world"]
    assert not (tmp_path / "y.safetensors").exists()


def test_motion_latent_refuses_a_missing_model_in_one_line(tmp_path):
    missing = tmp_path / "none.safetensors"
    r = _run("benchmarks/motion_latent.py", missing)
    assert r.returncode != 0
    assert r.stderr.strip().splitlines() == [f"motion_latent: {missing}: model checkpoint not found"]


FACE_PHOTOS = ROOT.parent / "shared" / "data" / "faces" / "images"


@pytest.mark.skipif(not FACE_PHOTOS.is_dir(), reason="../shared/data/faces is not here")
def test_train_gpu_dry_run_takes_extra_options(tmp_path):
    """scripts/train_gpu.sh with DRY_RUN=1 (tiny world and model on CPU, about 25 s) builds its
    world, trains both stages with TRAIN_SET (both) and GEN_SET (generator only) and writes a
    model vfa animate loads: here round 11's motion reader and the motion-code term."""
    import json
    import os

    from vfa.animation.persist import load_pretrained

    env = dict(os.environ, DRY_RUN="1", TRAIN_SET='overrides={"motion_reader":[8,8,16]}', GEN_SET="lambda_motion=5")
    r = subprocess.run(["bash", str(ROOT / "scripts" / "train_gpu.sh"), str(tmp_path / "out"), str(FACE_PHOTOS)],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_pretrained(tmp_path / "out" / "model").config.motion_reader == (8, 8, 16)
    gen = next((tmp_path / "out" / "runs").glob("*gpu-generator"))
    rows = [json.loads(line) for line in (gen / "log.jsonl").read_text().splitlines()]
    assert any("loss/motion" in row for row in rows)
    summary = (tmp_path / "out" / "summary.txt").read_text()
    assert "world:" in summary and "generator:" in summary and "flow:" in summary and "model:" in summary


def test_fitted_motion_epe_and_fit_recover_a_flow_the_generator_drew():
    """benchmarks/fitted_motion.py: the masked end-point error against a pixel-by-pixel loop, and
    the fit of the magnitudes A finds a flow the generator drew from other magnitudes (its error
    falls to a small part of where it started)."""
    import torch

    fm = _benchmark("fitted_motion")
    g = torch.Generator().manual_seed(0)
    f, gt = torch.rand(2, 4, 4, 2, generator=g), torch.rand(2, 4, 4, 2, generator=g)
    mask = torch.rand(2, 4, 4, generator=g) > 0.4
    e = fm.epe_on(f, gt, mask)
    for b in range(2):
        errs = [float(((f[b, i, j] - gt[b, i, j]) * 2).norm()) for i in range(4) for j in range(4) if mask[b, i, j]]
        assert e[b].item() == pytest.approx(np.mean(errs), rel=1e-5)

    from vfa.animation.model import RGBDAnimator

    torch.manual_seed(0)
    model = RGBDAnimator("tiny-64").eval()
    for p in model.parameters():  # an untrained flow head draws the identity: make it draw something
        p.requires_grad_(False)
        p.add_(0.05 * torch.randn_like(p))
    src = torch.rand(2, 4, 64, 64) * 2 - 1
    with torch.no_grad():
        z, feats, a0 = model.encode(src)
        a_true = a0 + torch.randn_like(a0)
        gt = model.generator(z + model.motion(a_true), feats)["flows"][-1]
        start = model.generator(z + model.motion(a0), feats)["flows"][-1]
    valid = torch.ones(gt.shape[:3], dtype=torch.bool)
    fitted = fm.fit(model, feats, z, a0, gt, valid.float(), 150, False)
    before, after = fm.epe_on(start, gt, valid), fm.epe_on(fitted, gt, valid)
    assert (before > 0.05).all() and (after < 0.05 * before).all(), (before, after)


def test_fitted_motion_refuses_a_missing_photos_json(tmp_path):
    r = _run("benchmarks/fitted_motion.py", "src/vfa/assets/checkpoints/default-small-128", "--photos-json",
             tmp_path / "none.json")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"fitted_motion: {tmp_path / 'none.json'}: no such file"]


def test_reader_rigid_subspace_rigid_share_and_projection():
    """benchmarks/reader_rigid_subspace.py: an affine field is all rigid, a field orthogonal to
    the affine ones none (against a least-squares fit by hand); the generalised eigenvectors find
    the rigid direction of two mixed ones; the projection removes it, is a projector, and folded
    into the reader's last layer multiplies the reading by it."""
    import dataclasses

    import torch

    rs = _benchmark("reader_rigid_subspace")
    H = W = 12
    fg = torch.zeros(H, W, dtype=torch.bool)
    fg[2:10, 1:11] = True
    y, x = torch.meshgrid(torch.linspace(-1, 1, H, dtype=torch.float64),
                          torch.linspace(-1, 1, W, dtype=torch.float64), indexing="ij")
    affine = torch.stack([0.3 + 2 * x - y, -1 + 0.5 * y, 0.2 * x], -1)
    g = torch.Generator().manual_seed(0)
    bumpy = torch.randn(H, W, 3, generator=g, dtype=torch.float64)
    # by hand: the residual of a per-channel least-squares fit by 1, x, y on the foreground
    B = torch.stack([torch.ones_like(x), x, y], -1)[fg]
    coef = torch.linalg.lstsq(B, bumpy[fg]).solution
    resid = bumpy.clone()
    resid[fg] = bumpy[fg] - B @ coef
    J = torch.stack([affine, resid, affine + resid])[:, None]  # (K=3, B=1, H, W, 3)
    M_all, M_rig = rs.accumulate(J, fg[None])
    share = (torch.diag(M_rig) / torch.diag(M_all)).numpy()
    np.testing.assert_allclose(share[:2], [1.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(share[2], float((affine[fg] ** 2).sum() / (affine[fg] ** 2 + resid[fg] ** 2).sum()),
                               rtol=1e-10)
    # two directions, one mixing rigid and non-rigid: the eigenvectors separate them
    J2 = torch.stack([affine + resid, resid])[:, None]
    M_all, M_rig = rs.accumulate(J2, fg[None])
    lam, E = rs.rigid_directions(M_all.numpy(), M_rig.numpy())
    np.testing.assert_allclose(lam, [0.0, 1.0], atol=1e-10)
    P = rs.projection(lam, E, 0.5)
    np.testing.assert_allclose(P @ P, P, atol=1e-10)
    # magnitudes (1, 0) draw affine + resid; P keeps the part that draws resid alone: (1, -1) -> (0, 1)
    np.testing.assert_allclose(P @ np.array([1.0, 0.0]), [0.0, 1.0], atol=1e-10)
    np.testing.assert_allclose(P @ np.array([0.0, 1.0]), [0.0, 1.0], atol=1e-10)

    from vfa.animation.model import RGBDAnimator

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64")
    m = RGBDAnimator(dataclasses.replace(base.config, motion_reader=(8, 8, 16))).eval()
    torch.nn.init.normal_(m.encoder.reader.out.weight, std=0.1)
    torch.nn.init.normal_(m.encoder.reader.out.bias, std=0.1)
    K = m.config.motion_dim
    Pk = torch.linalg.qr(torch.randn(K, 3))[0]
    Pk = Pk @ Pk.T  # a projector of rank 3
    folded = rs.fold_projection(m, Pk)
    x = torch.rand(2, 4, 64, 64) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(folded.encoder.reader(x), m.encoder.reader(x) @ Pk.T, atol=1e-5, rtol=1e-5)


def test_reader_rigid_subspace_refuses_a_model_without_reader(tmp_path):
    r = _run("benchmarks/reader_rigid_subspace.py", "src/vfa/assets/checkpoints/default-small-128", "--data",
             tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "reader_rigid_subspace: src/vfa/assets/checkpoints/default-small-128: the model has no motion reader"]


def _pose(p, s=1.3, deg=10.0, t=(5.0, -3.0, 2.0)):
    """A similarity in the image plane (MediaPipe's z scaled with it)."""
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return s * p @ R.T + np.asarray(t)


def test_real_video_motion_scores_against_a_hand_made_lip_motion():
    """benchmarks/real_video_motion.py: the performer's lower lip drops by ``delta`` along the
    outer lips' span, the network's frame by half of it; both frames with another head pose. The
    jaw gain is 0.5, the other measures 0, and explained 1 - (1/2)^2 = 0.75; a frame without a
    face is left out, one missing two skull landmarks is not."""
    rv = _benchmark("real_video_motion")
    ref = np.load(ROOT / "src/vfa/assets/face_landmarks.npz")["grace_hopper"].astype(np.float64)
    gap = ref[17, :2] - ref[0, :2]
    step = np.r_[gap / np.linalg.norm(gap), 0.0]
    from vfa.retarget.rigid import STABLE_LANDMARKS

    sk = list(STABLE_LANDMARKS)
    spread = np.sqrt(((ref[sk, :2] - ref[sk, :2].mean(0)) ** 2).sum(1).mean())
    drv, net = [], []
    for k in (1, 2, 3):
        delta = 0.05 * k * spread
        d, n = ref.copy(), ref.copy()
        d[17] += delta * step
        n[17] += 0.5 * delta * step
        drv.append(_pose(d))
        net.append(_pose(n, s=0.8, deg=-5.0, t=(1.0, 2.0, 0.0)))
    net[1][sk[:2]] = np.nan  # two skull landmarks the flow did not carry: fitted on the others
    net.append(np.full_like(ref, np.nan))
    drv.append(ref)
    ex, dm, nm = rv.score(ref, np.stack(drv), np.stack(net), min_motion=0.0)
    assert len(dm) == 3
    np.testing.assert_allclose(dm[:, 0], [0.05, 0.10, 0.15], atol=1e-9)
    np.testing.assert_allclose(rv.gains(dm, nm), [0.5, np.nan, np.nan, np.nan], atol=1e-9)
    assert abs(ex - 0.75) < 1e-9


def test_real_video_motion_carries_landmarks_through_a_translating_flow():
    """A backward flow that samples every animated pixel 3 px to its left carries each source
    landmark 3 px to the right (pixel centres at integers, grid_sample coordinates); one that
    lands where a flow target's mask is False is NaN."""
    rv = _benchmark("real_video_motion")
    import torch

    from vfa.animation.layers import identity_grid

    S = 64
    grid = identity_grid(S, S, torch.device("cpu"), torch.float64)[0].numpy()  # (H,W,2)
    flow = grid.copy()
    flow[..., 0] -= 3 * 2 / S
    q = np.array([[20.0, 30.0, 0.0], [40.5, 12.25, 0.0]])
    np.testing.assert_allclose(rv.carried(q, flow), q[:, :2] + [3.0, 0.0], atol=1e-6)
    valid = np.ones((S, S), bool)
    valid[30, 23] = False  # where the first landmark lands: a flow target not measured there
    out = rv.carried(q, flow, valid)
    assert np.isnan(out[0]).all() and np.allclose(out[1], q[1, :2] + [3.0, 0.0], atol=1e-6)


def test_real_video_motion_steadies_frames_as_vfa_animate_does():
    """``--steady``: each frame undone by the tracker's motion (held where it measures none), the
    reference frame and a still head untouched; the same warp as the session's steadier."""
    import torch
    from scipy.spatial.transform import Rotation

    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import to_tensor
    from vfa.data.steady import DrivingSteadier

    rv = _benchmark("real_video_motion")
    S = 32
    K = np.array([[60.0, 0, 15.5], [0, 60.0, 15.5], [0, 0, 1]])
    v, u = np.mgrid[0:S, 0:S]
    color = np.stack([127 + 100 * np.sin(0.3 * u + 0.2 * v + p) for p in (0, 1, 2)], -1).round().astype(np.uint8)
    depth = np.full((S, S), 0.5, np.float32)
    norm = DepthNorm(z0_m=0.5)
    x = torch.stack([to_tensor(color, depth, norm)] * 4)
    pts = np.array([[0.0, 0.0, 0.5], [0.03, 0.0, 0.5], [0.0, 0.03, 0.5]])
    R = Rotation.from_euler("y", 5, degrees=True).as_matrix()
    t = pts.mean(0) + np.array([0.004, 0, -0.01]) - R @ pts.mean(0)

    class Tracker:  # the reference, a still frame, a moved one, then a miss (the last motion holds)
        def __init__(self):
            self.reference_points = None
            self.motions = [(np.eye(3), np.zeros(3)), (np.eye(3), np.zeros(3)), (R, t), None]

        def observe(self, c, d, K_):
            self.reference_points = pts
            return self.motions.pop(0)

    got = rv.steadied(x, K, norm, tracker=Tracker())
    assert torch.equal(got[0], x[0]) and torch.equal(got[1], x[1])
    session = DrivingSteadier()  # what vfa animate's session does with the same frames and motions
    for m in [(np.eye(3), np.zeros(3))] * 2 + [(R, t)]:
        c_want, d_want = session(color, depth, K, m, pts)
    want = to_tensor(c_want, d_want, norm)
    assert torch.allclose(got[2], want) and torch.allclose(got[3], want)
    assert not torch.allclose(got[2], x[2])


def test_real_video_motion_refuses_a_folder_without_clips(tmp_path):
    r = _run("benchmarks/real_video_motion.py", "src/vfa/assets/checkpoints/default-small-128", "--data", tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("real_video_motion: ") and str(tmp_path) in lines[0], lines
