"""``viewer.html``: a self-contained web page that plays ``animation.glb`` in sync with
``preview.mp4`` (``vfa view OUT_DIR`` serves it on 127.0.0.1).

The page inlines three.js (r187, MIT, bundled in the package as ``vfa/viewer/three-vfa.min.js``:
three's core with ``GLTFLoader`` and ``OrbitControls``, built by ``scripts/build_viewer_three.sh``)
and ``vfa/viewer/viewer.js``, so it needs no network; it loads ``animation.glb`` and
``preview.mp4`` from its own folder, so any static web server works (a browser does not load
files from ``file://``). It shows frame ``floor(t * fps)`` of the glb exactly (morph weight 1 on
that frame's target, none on the others) with ``t`` the video's clock, and recomputes the normals
of every shown frame on the welded mesh (the glb holds rest normals only). Controls: play/pause
(space), frame scrubber (arrow keys step), orbit camera (drag, wheel), wireframe, and an error
heat map when ``error.json`` + ``error.bin`` are served beside it (``vfa view --truth``).

The opening view is the retarget camera's (the avatar panel of ``preview.mp4``).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from vfa.errors import atomic_path

__all__ = ["viewer_html", "write_viewer", "viewer_camera", "three_revision", "error_maps"]

VIEWER_NAME = "viewer.html"


def _asset(name: str) -> str:
    return (resources.files("vfa") / "viewer" / name).read_text(encoding="utf-8")


def three_revision() -> str:
    """The bundled three.js revision (e.g. ``"187"``)."""
    import re

    m = re.search(r'REVISION\s*=\s*"(\d+[a-z]*)"', _asset("three-vfa.min.js")) or \
        re.search(r'"(\d{3})"', _asset("three-vfa.min.js"))
    return m.group(1) if m else "?"


def viewer_camera(camera, center) -> dict:
    """The viewer's opening camera from a :class:`~vfa.geometry.camera.Camera` (OpenCV
    convention) looking at ``center (3,)``: position, target, up, vertical field of view."""
    R, t, K = np.asarray(camera.R, float), np.asarray(camera.t, float), np.asarray(camera.K, float)
    C = -R.T @ t
    forward, down, right = R.T @ [0.0, 0.0, 1.0], R.T @ [0.0, 1.0, 0.0], R.T @ [1.0, 0.0, 0.0]
    dist = float(max(np.dot(np.asarray(center, float) - C, forward), 1e-9))
    fov = float(np.degrees(2 * np.arctan(camera.height / 2.0 / K[1, 1])))
    light = -forward - 0.6 * down - 0.4 * right  # from above-left of the camera, like the renderer's
    return {
        "position": C.tolist(), "target": (C + dist * forward).tolist(), "up": (-down).tolist(),
        "fov_deg": fov, "width": int(camera.width), "height": int(camera.height),
        "near": dist * 0.02, "far": dist * 50.0, "light": (light / np.linalg.norm(light)).tolist(),
    }


def viewer_html(config: dict, note: str = "") -> str:
    """The page's HTML text for ``config`` (see :func:`write_viewer`)."""
    import html

    js_config = json.dumps(config).replace("</", "<\\/")
    three = _asset("three-vfa.min.js")
    viewer = _asset("viewer.js")
    for name, text in (("three.js", three), ("viewer.js", viewer)):
        if "</script" in text.lower():  # would end the inline script early
            raise RuntimeError(f"bundled {name} contains '</script'")
    page = _asset("template.html")
    for key, value in (("__NOTE__", html.escape(note)), ("__THREE_REVISION__", three_revision()),
                       ("__CONFIG__", js_config), ("__THREE__", three), ("__VIEWER__", viewer)):
        page = page.replace(key, value, 1)
    return page


def write_viewer(out_dir, camera, center, fps: float, frames: int, frames_total: int | None = None,
                 preview: bool = True, glb: str = "animation.glb", note: str = "",
                 shown_dir=None) -> Path:
    """Write ``out_dir/viewer.html`` (atomically) for the ``glb`` (``frames`` morph targets at
    ``fps``) and, if ``preview``, ``preview.mp4`` beside it. ``shown_dir`` is the folder the page
    names in its ``vfa view`` hint (default ``out_dir``; the final folder when ``out_dir`` is a
    scratch folder moved into place later). Returns its path."""
    config = {
        "glb": glb, "preview": "preview.mp4" if preview else None, "fps": float(fps), "frames": int(frames),
        "frames_total": int(frames_total or frames), "camera": viewer_camera(camera, center),
        "out_dir": str(out_dir if shown_dir is None else shown_dir),
    }
    path = Path(out_dir) / VIEWER_NAME
    with atomic_path(path) as tmp:
        tmp.write_text(viewer_html(config, note), encoding="utf-8")
    return path


def write_avatar_viewer(out_dir, setup, fps: float, frames: int, frames_total: int, preview: bool,
                        shown_dir=None) -> Path:
    """:func:`write_viewer` for a ``vfa animate`` folder: ``setup``'s (:class:`vfa.avatar.AvatarSetup`)
    render camera and centre mapped into the file's frame, which the glb is in."""
    import dataclasses

    fr, cam, mesh = setup.frame, setup.camera, setup.mesh
    file_camera = dataclasses.replace(cam, R=cam.R @ fr.R, t=cam.t / fr.scale)
    centre = fr.to_file(0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)))
    return write_viewer(out_dir, file_camera, centre, fps, frames, frames_total, preview=preview, shown_dir=shown_dir)


def error_maps(positions: np.ndarray, truth: np.ndarray, scale_to_mm: float = 1000.0) -> tuple[np.ndarray, dict]:
    """Per-frame, per-vertex distances ``(T, V)`` float32 in mm between ``positions (T, V, 3)``
    and ``truth (T', V, 3)`` over their common frames, and the heat map's header (``vmax_mm``:
    the 95th percentile, ``mean_mm``)."""
    P, G = np.asarray(positions), np.asarray(truth)
    if G.ndim != 3 or G.shape[1:] != P.shape[1:]:
        raise ValueError(f"ground truth should be (T, {P.shape[1]}, 3), got {G.shape}")
    n = min(len(P), len(G))
    if n == 0:
        raise ValueError("ground truth has no frames")
    err = (np.linalg.norm(P[:n].astype(np.float64) - G[:n], axis=-1) * scale_to_mm).astype(np.float32)
    vmax = float(np.percentile(err, 95)) if err.size else 1.0
    header = {"frames": int(n), "vertices": int(err.shape[1]), "vmax_mm": max(vmax, 1e-6),
              "mean_mm": float(err.mean()), "max_mm": float(err.max())}
    return err, header
