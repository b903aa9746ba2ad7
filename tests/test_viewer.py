"""viewer.html and `vfa view`: the page's camera and settings, the local server (range requests,
only the folder's files, the heat map's data), its errors; and, in a real headless Chromium (slow),
that the page plays the glb: morph targets, the frame at t = 1 s against animation.npz, seeking
preview.mp4, the heat map."""

import io
import json
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from vfa.errors import InputError
from vfa.export.gltf import glb_vertex_layout, write_glb
from vfa.export.npz import write_animation_npz
from vfa.export.serve import ViewerServer, load_truth, read_npz_frames
from vfa.export.viewer import error_maps, three_revision, viewer_camera, write_viewer
from vfa.geometry.camera import estimate_front, frame_mesh
from vfa.geometry.mesh import load_mesh

DEMO_AVATAR = Path(__file__).resolve().parents[1] / "src" / "vfa" / "assets" / "demo" / "avatar.obj"
FPS, T = 30.0, 40


def _frames(mesh, T=T):
    """A clip with large, distinct per-frame motion: the head turns 1.5 degrees a frame about
    its vertical axis and the jaw region drops, so every frame has its own silhouette."""
    V = mesh.source_vertices
    c = 0.5 * (V.min(0) + V.max(0))
    h = V[:, 1].max() - V[:, 1].min()
    out = []
    for t in range(T):
        a = np.radians(1.5 * t)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        P = (V - c) @ R.T + c
        low = np.clip((c[1] - V[:, 1]) / h, 0, None)
        P[:, 1] -= 0.15 * h * low * (t / T)
        out.append(P)
    return np.asarray(out, dtype=np.float32)


def _camera(mesh):
    return frame_mesh(mesh.vertices, 256, 256, front=estimate_front(mesh.vertices, mesh.faces),
                      up=np.array([0.0, 1.0, 0.0]), faces=mesh.faces)


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    """An output folder as `vfa animate` writes it (glb, npz, preview, viewer.html)."""
    from vfa.export.video import write_preview

    out = tmp_path_factory.mktemp("viewer")
    mesh = load_mesh(DEMO_AVATAR)
    frames = _frames(mesh)
    cam = _camera(mesh)
    write_glb(out / "animation.glb", mesh, frames, fps=FPS)
    write_animation_npz(out / "animation.npz", frames, mesh.faces, fps=FPS)
    write_preview(out / "preview.mp4", mesh, frames, cam, fps=FPS)
    write_viewer(out, cam, 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)), FPS, T)
    return out


def _config(html: str) -> dict:
    start = html.index('<script type="application/json" id="vfa-config">') + len(
        '<script type="application/json" id="vfa-config">')
    return json.loads(html[start:html.index("</script>", start)])


def test_page_is_self_contained_with_its_settings(out_dir):
    html = (out_dir / "viewer.html").read_text()
    cfg = _config(html)
    assert cfg["fps"] == FPS and cfg["frames"] == T and cfg["glb"] == "animation.glb"
    assert cfg["preview"] == "preview.mp4"
    assert three_revision() == "187"
    assert "VFA_THREE" in html and "OrbitControls" in html
    # nothing is fetched from the network: no external script or style
    assert "<script src" not in html and "<link" not in html
    lic = (Path(__file__).resolve().parents[1] / "src" / "vfa" / "viewer" / "THREE_LICENSE.txt").read_text()
    assert lic.startswith("The MIT License")


def test_viewer_camera_matches_the_opencv_camera():
    """three.js's lookAt camera (position, target, up, vertical fov) projects like ``Camera``."""
    mesh = load_mesh(DEMO_AVATAR)
    cam = _camera(mesh)
    v = viewer_camera(cam, 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)))
    # three.js: camera looks down its -z, y up; build its view matrix from lookAt
    pos, tgt, up = (np.array(v[k]) for k in ("position", "target", "up"))
    z = pos - tgt
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    X = mesh.vertices[::50]
    pc = (X - pos) @ np.stack([x, y, z]).T  # camera coordinates (three.js)
    f = (v["height"] / 2) / np.tan(np.radians(v["fov_deg"]) / 2)
    u3 = (v["width"] - 1) / 2 + f * pc[:, 0] / -pc[:, 2]
    v3 = (v["height"] - 1) / 2 - f * pc[:, 1] / -pc[:, 2]
    np.testing.assert_allclose(np.stack([u3, v3], 1), cam.project(X)[:, :2], atol=1e-6)


def _get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as err:
        return err.code, dict(err.headers), b""


def test_server_serves_the_folder_with_ranges_and_nothing_else(out_dir, tmp_path):
    mp4 = (out_dir / "preview.mp4").read_bytes()
    (out_dir / ".hidden").write_text("x")
    with ViewerServer(out_dir) as s:
        base = f"http://127.0.0.1:{s.port}"
        assert s.url == base + "/viewer.html" and not s.generated
        st, h, body = _get(s.url)
        assert st == 200 and body == (out_dir / "viewer.html").read_bytes() and h["Content-Type"].startswith("text/html")
        st, h, body = _get(base + "/preview.mp4", {"Range": "bytes=100-199"})
        assert st == 206 and body == mp4[100:200] and h["Content-Range"] == f"bytes 100-199/{len(mp4)}"
        st, _, body = _get(base + "/preview.mp4", {"Range": "bytes=-10"})
        assert st == 206 and body == mp4[-10:]
        st, _, body = _get(base + "/preview.mp4", {"Range": f"bytes={len(mp4) - 5}-"})
        assert st == 206 and body == mp4[-5:]
        st, h, _ = _get(base + "/preview.mp4", {"Range": f"bytes={len(mp4)}-"})
        assert st == 416 and h["Content-Range"] == f"bytes */{len(mp4)}"
        st, h, body = _get(base + "/animation.glb")
        assert st == 200 and h["Content-Type"] == "model/gltf-binary" and body[:4] == b"glTF"
        for bad in ("/../" + out_dir.name + "/animation.glb", "/%2e%2e/etc/passwd", "/.hidden", "/nope.bin",
                    "/error.json"):
            assert _get(base + bad)[0] == 404, bad
        st, h, _ = _get(base + "/")
        assert st == 200  # urllib follows the redirect to the page
    (out_dir / ".hidden").unlink()


def test_heat_map_data_from_a_ground_truth(out_dir, tmp_path):
    pos = np.load(out_dir / "animation.npz")["positions"]
    truth = pos.copy()
    truth[:, :100, 0] += 0.004  # 4 mm on the first 100 vertices
    np.savez(tmp_path / "gt.npz", positions=truth[:25])
    with ViewerServer(out_dir) as s:
        header = s.set_truth(load_truth(tmp_path / "gt.npz"))
        base = f"http://127.0.0.1:{s.port}"
        meta = json.loads(_get(base + "/error.json")[2])
        err = np.frombuffer(_get(base + "/error.bin")[2], dtype="<f4").reshape(meta["frames"], meta["vertices"])
    assert meta == header and meta["frames"] == 25 and meta["vertices"] == pos.shape[1]
    np.testing.assert_allclose(err[:, :100], 4.0, atol=1e-3)
    np.testing.assert_allclose(err[:, 100:], 0.0, atol=1e-6)
    e, h = error_maps(pos[:3], pos[:3] + np.array([0.0, 0.003, 0.0]))
    np.testing.assert_allclose(e, 3.0, rtol=1e-5)
    assert h["mean_mm"] == pytest.approx(3.0, rel=1e-5) and h["frames"] == 3
    with pytest.raises(ValueError, match="should be"):
        error_maps(pos, truth[:, :-1])


def test_read_npz_frames_reads_only_the_head(tmp_path):
    x = np.random.default_rng(0).normal(size=(50, 7, 3)).astype(np.float32)
    np.savez(tmp_path / "a.npz", positions=x)
    np.testing.assert_array_equal(read_npz_frames(tmp_path / "a.npz", stop=4), x[:4])
    np.savez_compressed(tmp_path / "b.npz", positions=x)
    np.testing.assert_array_equal(read_npz_frames(tmp_path / "b.npz"), x)


def test_server_makes_a_page_for_an_older_output(out_dir, tmp_path):
    import shutil

    old = tmp_path / "old"
    old.mkdir()
    shutil.copy(out_dir / "animation.glb", old / "animation.glb")
    with ViewerServer(old) as s:
        assert s.generated
        st, _, body = _get(s.url)
        cfg = _config(body.decode())
        assert st == 200 and cfg["fps"] == FPS and cfg["frames"] == T and cfg["preview"] is None


def _vfa(*args):
    return subprocess.run([sys.executable, "-m", "vfa.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_view_errors_are_one_line(out_dir, tmp_path):
    for args, msg in (((tmp_path / "missing",), "not a folder"),
                      ((tmp_path,), "has no animation.glb"),
                      ((out_dir, "--truth", tmp_path / "none.npz"), "no such file")):
        proc = _vfa("view", *args, "--seconds", "0")
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("vfa: error: ") and msg in proc.stderr and "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    np.savez(tmp_path / "bad.npz", positions=np.zeros((3, 5, 3)))
    proc = _vfa("view", out_dir, "--truth", tmp_path / "bad.npz", "--seconds", "0")
    assert proc.returncode == 2 and "vertices" in proc.stderr
    with pytest.raises(InputError, match="has no animation.glb"):
        ViewerServer(tmp_path)


def test_view_prints_the_url_and_stops(out_dir):
    proc = _vfa("view", out_dir, "--seconds", "0.5")
    assert proc.returncode == 0, proc.stderr
    assert "http://127.0.0.1:" in proc.stdout and "/viewer.html" in proc.stdout


# ---------------------------------------------------------------------- in a real browser
def _browser_or_skip():
    from vfa.export.headless import find_chromium

    if find_chromium() is None:
        pytest.skip("no chromium (Debian: apt-get install chromium)")


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@pytest.mark.slow
def test_browser_plays_the_glb_frame_exactly(out_dir, tmp_path):
    """In Chromium: the page loads, the mesh has T morph targets, and the still frame at t = 1 s
    matches a reference render of animation.npz's frame 30 (and not of its neighbours)."""
    _browser_or_skip()
    from vfa.export.headless import HeadlessBrowser
    from vfa.geometry.render import render
    from vfa.export.video import from_source_order

    mesh = load_mesh(DEMO_AVATAR)
    cam = _camera(mesh)
    pos = np.load(out_dir / "animation.npz")["positions"]
    with ViewerServer(out_dir) as s, HeadlessBrowser() as b:
        b.open(s.url + "?t=1&unlit=1", cam.width, cam.height)
        assert b.wait_title() == "vfa-ready"
        st = json.loads(b.evaluate("document.getElementById('status').textContent"))
        shot = _png(b.screenshot())
    assert st["morphTargets"] == T and st["frame"] == 30 and st["textured"]
    assert st["vertices"] == len(glb_vertex_layout(mesh).vertex_source)
    assert st["extras"]["fps"] == FPS and st["extras"]["frames"] == T

    def ref(t):
        return render(mesh.with_vertices(from_source_order(mesh, pos[t]).astype(np.float64)), cam, shading="none")

    r = ref(30)
    got_mask = shot.max(axis=2) > 8
    iou = (got_mask & r.mask).sum() / (got_mask | r.mask).sum()
    assert iou > 0.995, iou  # measured 0.9996 (13 pixels differ on the outline)
    both = got_mask & r.mask
    diff = np.abs(shot.astype(float) - r.color.astype(float))[both].mean()
    assert diff < 2.5, diff  # 0-255, measured 0.73; texture filtering differs (mipmaps vs bilinear)
    for t in (29, 31):
        other = ref(t).mask
        assert (got_mask ^ other).sum() > 5 * (got_mask ^ r.mask).sum(), t  # measured 254-264 vs 13
    from PIL import Image

    Image.fromarray(np.concatenate([shot, r.color], axis=1)).save(tmp_path / "browser_vs_reference.png")


@pytest.mark.slow
def test_browser_seeks_the_video_and_shows_the_heat_map(out_dir, tmp_path):
    _browser_or_skip()
    from vfa.export.headless import HeadlessBrowser

    pos = np.load(out_dir / "animation.npz")["positions"]
    truth = pos.copy()
    right = pos[0, :, 0] > np.median(pos[0, :, 0])
    truth[:, right, 2] += 0.01  # 10 mm on one half (the user's x > median), none on the other
    with ViewerServer(out_dir) as s, HeadlessBrowser() as b:
        s.set_truth(truth)
        b.open(s.url, 1200, 700)
        assert b.wait_title() == "vfa-ready"
        st = json.loads(b.evaluate("document.getElementById('status').textContent"))
        assert st["heatmap"] and st["morphTargets"] == T
        # seeking the video (range requests + moov first) moves the mesh to its frame
        b.evaluate("""new Promise((ok) => { const v = document.getElementById('video');
            const go = () => { v.addEventListener('seeked', () => setTimeout(ok, 200), {once: true});
                               v.currentTime = 1.0 + 0.5 / 30; };
            if (v.readyState >= 1) go(); else v.addEventListener('loadedmetadata', go, {once: true}); })""",
                   await_promise=True)
        st = json.loads(b.evaluate("document.getElementById('status').textContent"))
        assert st["frame"] == 30
        assert b.evaluate("document.getElementById('video').duration") == pytest.approx(T / FPS, abs=0.05)
        b.open(s.url + "?frame=5&heat=1&unlit=1", 256, 256)
        assert b.wait_title() == "vfa-ready"
        heat = _png(b.screenshot())
    mask = heat.max(axis=2) > 8
    red = mask & (heat[..., 0] > 150) & (heat[..., 2] < 100)
    blue = mask & (heat[..., 2] > 150) & (heat[..., 0] < 100)
    assert red.sum() > 0.25 * mask.sum() and blue.sum() > 0.25 * mask.sum(), (red.sum(), blue.sum(), mask.sum())
    # the two halves lie on either side of the image (the avatar faces the camera)
    cols = np.nonzero(mask)[1]
    mid = np.median(cols)
    assert (np.nonzero(red)[1] > mid).mean() > 0.9 or (np.nonzero(red)[1] < mid).mean() > 0.9


@pytest.mark.slow
def test_browser_vertex_colours_heat_toggle_and_play_without_video(tmp_path):
    """A vertex-coloured avatar without preview.mp4: the heat map replaces and then restores its
    colours, and play runs the page's own clock to the last frame."""
    _browser_or_skip()
    import time

    import trimesh
    from PIL import Image

    from vfa.export.headless import HeadlessBrowser
    from vfa.geometry.mesh import Mesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    vc = (np.clip(s.vertices * 5 + 0.5, 0, 1) * 255).astype(np.uint8)
    mesh = Mesh.from_arrays(s.vertices, s.faces, vertex_colors=vc)
    frames = np.stack([s.vertices * (1 + 0.02 * t) for t in range(10)]).astype(np.float32)
    write_glb(tmp_path / "animation.glb", mesh, frames, fps=10)
    write_animation_npz(tmp_path / "animation.npz", frames, mesh.faces, fps=10)
    cam = frame_mesh(mesh.vertices, 128, 128, front=np.array([0, 0, 1.0]), up=np.array([0, 1.0, 0]))
    write_viewer(tmp_path, cam, np.zeros(3), 10, 10, preview=False)
    truth = frames.copy()
    truth[:, s.vertices[:, 0] > 0] += 0.003

    def shot(b):
        return np.asarray(Image.open(io.BytesIO(b.screenshot())).convert("RGB")).astype(int)

    with ViewerServer(tmp_path) as srv, HeadlessBrowser() as b:
        srv.set_truth(truth)
        b.open(srv.url + "?frame=5&unlit=1", 128, 128)
        b.wait_title()
        plain = shot(b)
        b.open(srv.url + "?frame=5&unlit=1&heat=1", 128, 128)
        b.wait_title()
        heat = shot(b)
        b.evaluate("document.getElementById('heat').click()")
        time.sleep(0.3)
        back = shot(b)
        b.open(srv.url, 900, 500)
        b.wait_title()
        b.evaluate("document.getElementById('play').click()")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            st = json.loads(b.evaluate("document.getElementById('status').textContent"))
            if st["frame"] == 9:
                break
            time.sleep(0.2)
    assert st["frame"] == 9
    mask = plain.max(axis=2) > 8
    assert np.abs(back - plain)[mask].mean() < 1.0  # colours restored
    assert np.abs(heat - plain)[mask].mean() > 40  # the heat map did show
    # unlit vertex colours: the centre pixel shows the centre vertex's colour (front of the sphere)
    front = np.argmax(s.vertices[:, 2])
    assert np.abs(plain[64, 64] - vc[front]).max() < 20
