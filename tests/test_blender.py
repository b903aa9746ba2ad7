"""The Blender import script (`vfa blender-script`): with `blender -b` when Blender is installed
(slow): scene fps and frame range set, the glb's shape keys and the OBJ + Mesh Cache (.pc2) both
give animation.npz's positions at Blender frame k = animation frame k, the glb textured."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from vfa.commands.blender_script import script_path


def test_blender_script_command_prints_a_shipped_file():
    out = subprocess.run([sys.executable, "-m", "vfa.cli", "blender-script"], capture_output=True, text=True)
    assert out.returncode == 0
    path = out.stdout.strip()
    assert path == str(script_path()) and script_path().is_file()
    src = script_path().read_text()
    compile(src, path, "exec")  # valid Python (Blender's 3.10/3.11)
    assert "numpy.bool = bool" in src and "fps_base" in src


def _to_file_axes(world):
    """Blender world (Z up) -> the file's Y-up axes: both importers turn (x, y, z) into (x, -z, y)."""
    return np.stack([world[:, 0], world[:, 2], -world[:, 1]], axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["glb", "cache"])
def test_blender_loads_the_result_frame_for_frame(tmp_path, mode):
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("Blender is not installed (Debian: apt-get install blender python3-numpy)")
    from test_viewer import DEMO_AVATAR, FPS, _frames

    from vfa.export.gltf import glb_vertex_layout, write_glb
    from vfa.export.npz import write_animation_npz
    from vfa.export.pointcache import write_pc2
    from vfa.geometry.mesh import load_mesh

    fps = 25.0 if mode == "glb" else FPS  # not Blender's default 24 either way
    mesh = load_mesh(DEMO_AVATAR)
    frames = _frames(mesh, T=30)
    out = tmp_path / "out"
    out.mkdir()
    write_glb(out / "animation.glb", mesh, frames, fps=fps)
    write_animation_npz(out / "animation.npz", frames, mesh.faces, fps=fps)
    write_pc2(out / "animation.pc2", frames)
    (out / "summary.json").write_text(json.dumps({"fps": fps, "frames": len(frames), "avatar": str(DEMO_AVATAR)}))
    args = [blender, "-b", "--factory-startup", "--python", str(script_path()), "--", str(out),
            "--check", str(tmp_path / "check.npz"), "--frames", "0,1,12,29"]
    if mode == "cache":
        args[-4:-4] = ["--cache", str(DEMO_AVATAR)]
    # Blender's embedded Python finds its standard library from the `python3` on PATH: keep the
    # test runner's (a pyenv or venv one, without Blender's numpy) out of its way
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYENV", "PYTHON", "VIRTUAL_ENV"))}
    env["PATH"] = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep)
                                  if p and not p.startswith((sys.prefix, sys.base_prefix)) and ".pyenv" not in p)
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0 and (tmp_path / "check.npz").exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    z = np.load(tmp_path / "check.npz")
    scene_fps, fps_base, start, end = z["scene"]
    assert scene_fps / fps_base == pytest.approx(fps) and (start, end) == (0, 29)
    pos = np.load(out / "animation.npz")["positions"]
    vs = glb_vertex_layout(mesh).vertex_source
    for k in (0, 1, 12, 29):
        got = _to_file_axes(z[f"frame_{k}"])
        ref = pos[k][vs] if mode == "glb" else pos[k]  # the glb's vertices, seam copies included
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=1e-6, rtol=0)
        for j in (k - 1, k + 1):  # not a neighbouring frame (no off-by-one, no blending)
            if 0 <= j < len(pos):
                other = pos[j][vs] if mode == "glb" else pos[j]
                assert np.abs(got - other).max() > 1e-3
    if mode == "glb":
        assert [tuple(s) for s in z["image_sizes"]] == [(mesh.texture.shape[1], mesh.texture.shape[0])]
