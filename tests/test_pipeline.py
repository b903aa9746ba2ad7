"""`vfa animate` end to end on a tiny synthetic clip, an avatar of another topology and a tiny
(untrained) checkpoint: outputs, their frame counts and vertex order, and the bad-input paths."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model
    from vfa.synthetic.avatars import make_avatar
    from vfa.synthetic.clips import synthesize

    root = tmp_path_factory.mktemp("pipeline")
    synthesize(root / "clips", people=1, clips_per_person=1, frames=6, size=128, seed=3,
               test_people=0, n_vertices=2000, progress=False)
    clip = next((root / "clips").glob("train/*/color/*.mp4"))
    avatar = root / "avatar.glb"  # glTF splits vertices along UV seams: exercises the order map
    make_avatar("remeshed", n_vertices=2000, seed=0).export(avatar)
    torch.manual_seed(0)
    ckpt = save_model(RGBDAnimator("tiny-64"), root / "tiny.vfa")
    return {"root": root, "clip": clip, "avatar": avatar, "ckpt": ckpt}


def _vfa(*args, own_process=False):
    """``vfa ARGS`` -> (returncode, stdout, stderr): through the CLI's ``main`` in this process (a
    new process costs seconds of imports and model loading per call), or ``own_process=True`` as
    the installed program (the demo test: the real entry point stays covered)."""
    import contextlib
    import io
    import types

    args = [str(a) for a in args]
    if own_process:
        return subprocess.run([sys.executable, "-m", "vfa.cli", *args], capture_output=True, text=True)
    from vfa.cli import main

    out, err, threads = io.StringIO(), io.StringIO(), torch.get_num_threads()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(args)
        except SystemExit as e:  # argparse's usage errors
            rc = e.code if isinstance(e.code, int) else 1
        finally:
            torch.set_num_threads(threads)  # --threads must not leak into the next test
    return types.SimpleNamespace(returncode=rc, stdout=out.getvalue(), stderr=err.getvalue())


def test_animate_writes_every_output_in_user_order(world, tmp_path):
    from vfa.export.pointcache import read_pc2
    from vfa.geometry.mesh import load_mesh
    from vfa.pipeline import AnimateOptions

    out = tmp_path / "anim"
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", out,
                "--checkpoint", world["ckpt"], "--batch-size", "4")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6 and summary["frames_network"] + summary["frames_without_face"] == 6
    assert summary["options"]["smooth_frames"] == AnimateOptions().smooth_frames == 1.0  # the CLI's default
    mesh = load_mesh(world["avatar"])
    V_src = len(mesh.source_vertices)
    pc2, header = read_pc2(out / "animation.pc2")
    assert pc2.shape == (6, V_src, 3)
    npz = np.load(out / "animation.npz")
    np.testing.assert_array_equal(npz["positions"], pc2)
    assert npz["faces"].max() < V_src and float(npz["fps"]) == pytest.approx(30.0)
    # user order: the avatar file repeats vertices along UV seams; every copy of a vertex
    # carries the same position in every frame
    assert np.isfinite(pc2).all()
    idx = mesh.source_index
    first_copy = np.zeros(idx.max() + 1, dtype=np.int64)
    first_copy[idx[::-1]] = np.arange(len(idx))[::-1]
    assert len(np.unique(idx)) < len(idx)  # the fixture does have repeated vertices
    np.testing.assert_array_equal(pc2, pc2[:, first_copy[idx]])
    import trimesh

    scene = trimesh.load(out / "animation.glb")
    assert sum(len(g.vertices) for g in scene.geometry.values()) == V_src
    import av

    with av.open(str(out / "preview.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 6 and frames[0].shape == (256, 1024, 3)
    assert not list(out.glob(".*")), "scratch files left behind"
    # the page's `vfa view` hint names the folder the user asked for, not the scratch folder
    html = (out / "viewer.html").read_text()
    assert f'"out_dir": {json.dumps(str(out))}' in html and ".partial" not in html


def test_eyes_option(world, tmp_path):
    """--eyes landmarks (default) adds MediaPipe's eyelid motion on the eyelid controllers;
    --eyes network is the flow alone; anything else is a clear error."""
    from vfa.errors import InputError
    from vfa.pipeline import AnimateOptions, animate

    res = {}
    for eyes in ("landmarks", "network"):
        out = tmp_path / eyes
        res[eyes] = animate(world["avatar"], world["clip"], out,
                            AnimateOptions(checkpoint=str(world["ckpt"]), eyes=eyes, preview=False), progress=False)
        res[eyes]["positions"] = np.load(out / "animation.npz")["positions"]
    on, off = res["landmarks"], res["network"]
    assert off["eyes"] is None and off["options"]["eyes"] == "network"
    assert on["eyes"]["eyelid_controllers"] > 0 and on["eyes"]["frames"] == on["frames_network"]
    np.testing.assert_array_equal(on["positions"][0], off["positions"][0])  # the reference frame
    assert np.abs(on["positions"] - off["positions"]).max() > 0  # the lids of later frames differ
    with pytest.raises(InputError, match="--eyes must be"):
        animate(world["avatar"], world["clip"], tmp_path / "bad", AnimateOptions(eyes="closed"))
    assert not (tmp_path / "bad").exists()
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", tmp_path / "cli",
                "--eyes", "both")
    assert proc.returncode == 2 and "--eyes" in proc.stderr and "Traceback" not in proc.stderr


def test_flow_option(world, tmp_path):
    """--flow generator (the ablation) retargets through the generator's own final flow: the same
    clip, other positions than the distilled dense flow's (default); anything else is refused."""
    from vfa.animation.persist import load_model, save_model
    from vfa.errors import InputError
    from vfa.pipeline import AnimateOptions, animate

    model = load_model(world["ckpt"])  # fresh flow heads start at zero: both flows would be identity
    torch.manual_seed(1)
    with torch.no_grad():
        for q in model.parameters():
            q.add_(0.05 * torch.randn_like(q))
    ckpt = save_model(model, tmp_path / "perturbed.vfa")
    pos = {}
    for flow in ("dense", "generator"):
        s = animate(world["avatar"], world["clip"], tmp_path / flow,
                    AnimateOptions(checkpoint=str(ckpt), flow=flow, preview=False), progress=False)
        assert s["options"]["flow"] == flow and s["frames_network"] == 6
        pos[flow] = np.load(tmp_path / flow / "animation.npz")["positions"]
    assert np.abs(pos["dense"] - pos["generator"]).max() > 1e-6
    with pytest.raises(InputError, match="--flow must be"):
        animate(world["avatar"], world["clip"], tmp_path / "bad", AnimateOptions(flow="teacher"), progress=False)
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", tmp_path / "cli",
                "--flow", "teacher")
    assert proc.returncode == 2 and "--flow" in proc.stderr and "Traceback" not in proc.stderr


def test_head_option(world, tmp_path):
    """--head depth (default) moves the avatar rigidly as the driving depth says: over the clip's
    head motion its face centroid follows the ground-truth pose to a few mm, which the untrained
    network alone (--head network) does not; anything else is a clear error."""
    from vfa.synthetic.expressions import pose_matrix
    from vfa.errors import InputError
    from vfa.pipeline import AnimateOptions, animate

    from vfa.synthetic.expressions import EXPRESSIONS
    from vfa.synthetic.identity import sample_identity
    from vfa.synthetic.world import build_head
    from vfa.evaluation.retarget_eval import write_driving_clip

    # the head turns 8 degrees and comes 2 cm towards the camera (+z of the head frame), then holds
    # still (the head pose's temporal filter catches up)
    n = 10
    pose = np.zeros((n, 6))
    pose[:, 0] = np.minimum(np.arange(n) / 4, 1) * 8
    pose[:, 5] = np.minimum(np.arange(n) / 4, 1) * 0.02
    driver = build_head(sample_identity(3, "train", 0), n_vertices=2000)
    clip = write_driving_clip(tmp_path / "drv", driver, np.zeros((n, len(EXPRESSIONS))), pose, 128, "head")
    res = {}
    for head, steady in (("depth", True), ("depth-landmarks", True), ("network", True), ("depth", False)):
        name = head if steady else "depth-unsteadied"
        out = tmp_path / name
        res[name] = animate(world["avatar"], clip, out, AnimateOptions(checkpoint=str(world["ckpt"]), head=head,
                                                                       steady=steady, preview=False), progress=False)
        res[name]["positions"] = np.load(out / "animation.npz")["positions"].astype(np.float64)
    assert res["depth"]["head"]["frames"] == res["depth"]["frames_network"]
    assert res["network"]["head"] is None and res["network"]["options"]["head"] == "network"
    # the network saw the moved frames steadied (not the reference frame, not a still head within the
    # dead band); nothing to steady without the depth's head pose, or with steady off
    assert res["depth"]["steady"]["frames"] == res["depth"]["frames_network"]
    assert 0 < res["depth"]["steady"]["frames_steadied"] < res["depth"]["frames_network"]
    assert res["network"]["steady"] is None and res["depth-unsteadied"]["steady"] is None
    assert res["depth-unsteadied"]["head"] == res["depth"]["head"]  # the same head pose either way
    assert np.abs(res["depth-unsteadied"]["positions"] - res["depth"]["positions"]).max() > 1e-5
    res.pop("depth-unsteadied")
    # the default refines the landmark fit by ICP on the upper face's depth; depth-landmarks does not
    assert res["depth"]["head"]["frames_icp"] == res["depth"]["frames_network"] - 1  # all but the reference
    assert res["depth-landmarks"]["head"]["frames_icp"] == 0
    rest = res["depth"]["positions"][0]
    c = rest.mean(0)
    M0 = pose_matrix(pose[0])
    err = {}
    for head, r in res.items():
        e = []
        for t in range(n - 3, n):  # held still
            M = pose_matrix(pose[t]) @ np.linalg.inv(M0)  # the head's motion since the reference frame
            want = M[:3, :3] @ c + M[:3, 3]
            e.append(np.linalg.norm(r["positions"][t].mean(0) - want))
        err[head] = float(np.mean(e))
    moved = np.linalg.norm(pose[1:, 3:] - pose[0, 3:], axis=1).mean()
    assert err["depth"] < 0.002 and err["depth"] < 0.2 * min(err["network"], moved), (err, moved)
    assert err["depth-landmarks"] < 0.002, err
    with pytest.raises(InputError, match="--head must be"):
        animate(world["avatar"], world["clip"], tmp_path / "bad", AnimateOptions(head="neck"))


def test_smooth_frames_is_a_centred_filter_of_the_unsmoothed_animation(world, tmp_path):
    """--smooth-frames SIGMA: every output (positions and the point cache) is the centred Gaussian
    of the unsmoothed run's, the reference frame unchanged, nothing else about the run changed;
    out-of-range values are one-line errors."""
    from vfa.errors import InputError
    from vfa.export.pointcache import read_pc2
    from vfa.pipeline import AnimateOptions, animate
    from vfa.retarget.filters import CenteredSmoother

    runs = {}
    for sigma in (0.0, 1.0):
        out = tmp_path / f"s{sigma}"
        summary = animate(world["avatar"], world["clip"], out, AnimateOptions(
            checkpoint=str(world["ckpt"]), smooth_frames=sigma, preview=False), progress=False)
        runs[sigma] = (summary, np.load(out / "animation.npz")["positions"].astype(np.float64),
                       read_pc2(out / "animation.pc2")[0])
    (raw_s, raw, raw_pc), (sm_s, sm, sm_pc) = runs[0.0], runs[1.0]
    assert sm.shape == raw.shape and sm_s["frames"] == raw_s["frames"] == len(raw)
    assert sm_s["options"]["smooth_frames"] == 1.0
    f = CenteredSmoother(1.0)
    want = np.stack([o for x in raw for o in f.push(x)] + f.flush())
    np.testing.assert_allclose(sm, want, atol=2e-6)  # float32 files
    np.testing.assert_array_equal(sm[0], raw[0])
    assert np.abs(sm - raw).max() > 1e-5
    f = CenteredSmoother(1.0)
    want_pc = np.stack([o for x in raw_pc.astype(np.float64) for o in f.push(x)] + f.flush())
    np.testing.assert_allclose(sm_pc, want_pc, atol=2e-6)
    with pytest.raises(InputError, match="--smooth-frames must be between 0 and 10"):
        animate(world["avatar"], world["clip"], tmp_path / "bad", AnimateOptions(smooth_frames=-1))
    assert not (tmp_path / "bad").exists()
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", tmp_path / "cli",
                "--smooth-frames", "11")
    assert proc.returncode == 2 and "--smooth-frames" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "cli").exists()


def test_frames_without_face_hold_last_pose(world, tmp_path):
    """Frames 2-3 blacked out: counted, and their output equals the frame before."""
    from vfa.data.layout import ClipWriter, iter_clip, list_clips
    from vfa.export.pointcache import read_pc2

    ref = list_clips(world["root"] / "clips")[0]
    frames = list(iter_clip(ref))
    with ClipWriter(tmp_path / "holes", "train", "p", "c", fps=30, K=frames[0].K) as w:
        for i, f in enumerate(frames):
            black = i in (2, 3)
            w.write(np.zeros_like(f.color) if black else f.color, f.depth)
    clip = tmp_path / "holes" / "train" / "p" / "color" / "c.mp4"
    out = tmp_path / "anim"
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", clip, "--out", out,
                "--checkpoint", world["ckpt"], "--no-preview", "--smooth-frames", "0")  # the raw stream
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_without_face"] == 2
    pc2, _ = read_pc2(out / "animation.pc2")
    np.testing.assert_array_equal(pc2[2], pc2[1])
    np.testing.assert_array_equal(pc2[3], pc2[1])
    assert "2 without a face" in proc.stdout


def test_trainer_checkpoint_drives_animate_like_its_model_file(world, tmp_path):
    """`--checkpoint runs/<run>/checkpoints/step-*.pt` (what `vfa train` leaves) works as is."""
    import torch

    from vfa.animation.persist import load_model

    model = load_model(world["ckpt"])
    pt = tmp_path / "step-00000010.pt"
    torch.save({"format": "vfa-train-checkpoint", "step": 10, "model": model.state_dict(),
                "model_config": model.config.to_dict()}, pt)
    outs = {}
    for name, ck in (("file", world["ckpt"]), ("pt", pt)):
        out = tmp_path / name
        proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", out,
                    "--checkpoint", ck, "--no-preview")
        assert proc.returncode == 0, proc.stderr[-2000:]
        outs[name] = np.load(out / "animation.npz")["positions"]
    np.testing.assert_array_equal(outs["pt"], outs["file"])


@pytest.mark.parametrize("case", ["driving_type", "driving_garbage_video", "driving_missing", "checkpoint_missing",
                                  "checkpoint_garbage", "avatar_no_face", "driving_no_face"])
def test_bad_input_exit_2_and_nothing_written(world, tmp_path, case):
    import trimesh

    avatar, driving, ckpt = world["avatar"], world["clip"], world["ckpt"]
    expect = {"driving_type": "unsupported", "driving_garbage_video": "not a readable video",
              "driving_missing": "no such file",
              "checkpoint_missing": "no such checkpoint", "checkpoint_garbage": "not a readable",
              "avatar_no_face": "found no face", "driving_no_face": "first frame: no face"}[case]
    if case == "driving_type":
        driving = tmp_path / "clip.xyz"
        driving.write_bytes(b"not a video")
    elif case == "driving_garbage_video":  # a video suffix: read as plain RGB video, and refused
        driving = tmp_path / "clip.avi"
        driving.write_bytes(b"RIFF....AVI ")
    elif case == "driving_missing":
        driving = tmp_path / "nope.mkv"
    elif case == "checkpoint_missing":
        ckpt = tmp_path / "nope.safetensors"
    elif case == "checkpoint_garbage":
        ckpt = tmp_path / "bad.safetensors"
        ckpt.write_bytes(b"\x00" * 64)
    elif case == "driving_no_face":  # a performer out of view in the reference frame
        from vfa.data.layout import ClipWriter

        with ClipWriter(tmp_path / "empty", "test", "p", "c", fps=30, K=np.diag([100.0, 100, 1])) as w:
            for _ in range(3):
                w.write(np.zeros((64, 64, 3), np.uint8), np.full((64, 64), 0.6, np.float32))
        driving = tmp_path / "empty" / "test" / "p" / "color" / "c.mp4"
    else:
        avatar = tmp_path / "ball.ply"
        trimesh.creation.icosphere(subdivisions=3, radius=0.1).export(avatar)
    out = tmp_path / "out"
    proc = _vfa("animate", "--avatar", avatar, "--driving", driving, "--out", out, "--checkpoint", ckpt)
    assert proc.returncode == 2, proc.stderr[-2000:]
    err = [l for l in proc.stderr.splitlines() if l.startswith("vfa: error:")]
    assert len(err) == 1 and expect in err[0], proc.stderr[-1000:]
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_stylised_avatar_gets_controllers_from_its_untextured_geometry():
    """MediaPipe finds no face on the stylised head's striped texture; the controllers then come
    from a render of the bare geometry (same surface, so valid points)."""
    from vfa.synthetic.avatars import make_avatar
    from vfa.geometry.camera import frame_mesh
    from vfa.geometry.render import Renderer
    from vfa.retarget.controllers import detect_landmarks, find_controllers

    mesh = make_avatar("stylised", seed=0).head.mesh()
    cam = frame_mesh(mesh.vertices, 256, 256, front=(0, 0, 1))
    assert detect_landmarks(Renderer(mesh).render(cam).color) is None  # the premise
    ctrl = find_controllers(mesh, cam)
    assert len(ctrl) > 100 and (ctrl.landmark >= 0).all()
    # the controllers lie on the surface: barycentric points of their triangles
    pts = np.einsum("kc,kcd->kd", ctrl.bary, mesh.vertices[mesh.faces[ctrl.tri]])
    np.testing.assert_allclose(pts, ctrl.points, atol=1e-9)


def test_demo_runs_on_the_bundled_data_and_checkpoint(tmp_path):
    """`vfa demo` (the README's main command) on the bundled avatar, clip and checkpoint."""
    from vfa.pipeline import bundled_checkpoint

    assert bundled_checkpoint() is not None, "the package ships its default checkpoint"
    out = tmp_path / "demo"
    proc = _vfa("demo", "--out", out, "--max-frames", "6", "--no-preview", "--threads", "1", own_process=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6 and summary["frames_network"] == 6
    assert summary["checkpoint"].endswith("default-small-128")
    assert "animation.glb" in proc.stdout and "preview.mp4" not in proc.stdout


def test_expression_option_with_a_landmark_motion_checkpoint(world, tmp_path):
    """A checkpoint with a landmark motion term (not in the paper): ``--expression landmarks`` (the
    default) runs MediaPipe on the driving crops and reports the frames without a face,
    ``--expression network`` leaves the term out and reports nothing; a checkpoint without one reports
    nothing either way; anything else is a clear error."""
    import dataclasses

    import torch

    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model
    from vfa.errors import InputError
    from vfa.pipeline import AnimateOptions, animate

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64")
    m = RGBDAnimator(dataclasses.replace(base.config, motion_landmarks=8))
    torch.nn.init.normal_(m.landmark_motion.net[-1].weight)
    ckpt = save_model(m, tmp_path / "lm.vfa")
    res = {}
    for expr in ("landmarks", "network"):
        res[expr] = animate(world["avatar"], world["clip"], tmp_path / expr,
                            AnimateOptions(checkpoint=str(ckpt), expression=expr, preview=False, max_frames=4),
                            progress=False)
    on, off = res["landmarks"], res["network"]
    assert off["landmark_motion"] is None and off["options"]["expression"] == "network"
    assert 0 <= on["landmark_motion"]["frames_without_face"] <= on["frames_network"]
    plain = animate(world["avatar"], world["clip"], tmp_path / "plain",
                    AnimateOptions(checkpoint=str(world["ckpt"]), preview=False, max_frames=2), progress=False)
    assert plain["landmark_motion"] is None
    with pytest.raises(InputError, match="--expression must be"):
        animate(world["avatar"], world["clip"], tmp_path / "bad", AnimateOptions(expression="both"))
    proc = _vfa("animate", "--avatar", world["avatar"], "--driving", world["clip"], "--out", tmp_path / "cli",
                "--expression", "both")
    assert proc.returncode == 2 and "--expression" in proc.stderr and "Traceback" not in proc.stderr
