"""`vfa animate`'s outputs bit for bit against digests stored in ``tests/data/output_digests.json``.

The digests were made before the pipeline became a stream of frames into writers (issue 12): a
refactor of the call path must leave every output byte where it was. Three runs: the demo (bundled
avatar, clip and checkpoint, with preview), and a synthetic clip driving a remeshed avatar through a
seeded tiny network and through the landmark baseline.

A change that is *meant* to change the outputs (a new filter, another default) regenerates them::

    VFA_UPDATE_DIGESTS=1 python -m pytest -q tests/test_output_digest.py

and says so in its commit. Digests are of one machine's arithmetic: another CPU or BLAS may differ
in the last bit (a new build machine did: the same commit's demo positions differed), so the file
records the torch and numpy versions, the CPU (model and vector extensions) and the cores the
process may use (the same commit's outputs under ``taskset -c 1`` differ from those on two cores),
and the test skips with that reason elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

DIGESTS = Path(__file__).parent / "data" / "output_digests.json"
UPDATE = os.environ.get("VFA_UPDATE_DIGESTS") == "1"
# summary fields that measure time or name this machine's paths
_VOLATILE = {"seconds", "frames_per_second", "timings_s", "avatar", "driving", "checkpoint", "options"}


def _machine() -> dict:
    """What the last bit of the outputs depends on besides the code: library versions, the CPU."""
    import platform

    cpu, flags = platform.processor(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                cpu = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    vector = sorted(f for f in flags if f.startswith(("avx", "amx", "fma", "sse4")))
    try:  # the same commit's outputs on one core differ from those on two (seen; cause not traced:
        # not the weights' k-label runs (1 or 2 threads: equal) nor MediaPipe on a demo frame)
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return {"torch": torch.__version__, "numpy": np.__version__, "cpu": cpu, "cpu_vector": vector,
            "machine": platform.machine(), "cores": cores}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def output_digest(out: Path) -> dict:
    """sha256 of every output of one ``vfa animate`` folder (preview: of its decoded frames,
    so the container's metadata does not count; summary: without timings and paths; the viewer
    page with the folder's name taken out)."""
    d = {}
    with np.load(out / "animation.npz") as z:
        for k in sorted(z.files):
            d[f"npz:{k}"] = _sha(np.ascontiguousarray(z[k]).tobytes())
    for name in ("animation.pc2", "animation.glb"):
        d[name] = _sha((out / name).read_bytes())
    # the page names the output folder, which is a new temporary folder each run
    d["viewer.html"] = _sha((out / "viewer.html").read_text().replace(json.dumps(str(out)), '"OUT"').encode())
    if (out / "preview.mp4").exists():
        import av

        h = hashlib.sha256()
        with av.open(str(out / "preview.mp4")) as c:
            for f in c.decode(video=0):
                h.update(f.to_ndarray(format="rgb24").tobytes())
        d["preview_frames"] = h.hexdigest()
    summary = json.loads((out / "summary.json").read_text())
    d["summary"] = _sha(json.dumps({k: v for k, v in summary.items() if k not in _VOLATILE},
                                   sort_keys=True).encode())
    return d


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model
    from vfa.commands.demo import demo_paths
    from vfa.pipeline import AnimateOptions
    from vfa.synthetic.avatars import make_avatar
    from vfa.synthetic.clips import synthesize

    root = tmp_path_factory.mktemp("digest")
    synthesize(root / "clips", people=1, clips_per_person=1, frames=6, size=128, seed=3,
               test_people=0, n_vertices=2000, progress=False)
    clip = next((root / "clips").glob("train/*/color/*.mp4"))
    avatar = root / "avatar.obj"
    make_avatar("remeshed", n_vertices=2000, seed=0).export(avatar)
    torch.manual_seed(0)
    ckpt = save_model(RGBDAnimator("tiny-64"), root / "tiny.vfa")
    demo_avatar, demo_clip = demo_paths()
    return {
        "demo": (demo_avatar, demo_clip, AnimateOptions(max_frames=6, threads=1)),
        "synthetic-network": (avatar, clip, AnimateOptions(checkpoint=str(ckpt), threads=1, batch_size=4)),
        "synthetic-landmarks": (avatar, clip, AnimateOptions(motion="landmarks", threads=1, preview=False)),
    }


@pytest.mark.parametrize("name", ["demo", "synthetic-network", "synthetic-landmarks"])
def test_outputs_bit_for_bit(cases, name, tmp_path):
    from vfa.pipeline import animate

    avatar, driving, opts = cases[name]
    animate(avatar, driving, tmp_path / name, opts, progress=False)
    got = output_digest(tmp_path / name)
    stored = json.loads(DIGESTS.read_text()) if DIGESTS.exists() else {}
    here = _machine()
    if UPDATE:
        if stored.get("machine") != here:
            stored["cases"] = {}  # digests of another machine are not kept beside this one's
        stored.setdefault("cases", {})[name] = got
        stored["machine"] = here
        stored.pop("torch", None)
        DIGESTS.parent.mkdir(exist_ok=True)
        DIGESTS.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
        return
    if name not in stored.get("cases", {}):
        pytest.fail(f"no stored digest for {name!r}: make them with VFA_UPDATE_DIGESTS=1")
    made = stored.get("machine", {})
    other = {k: (made.get(k), v) for k, v in here.items() if made.get(k) != v}
    if other:
        pytest.skip("digests were made on another machine (" + "; ".join(
            f"{k}: {a} there, {b} here" for k, (a, b) in other.items()) + ")")
    want = stored["cases"][name]
    differ = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
    assert not differ, f"{name}: outputs changed: {differ}"
